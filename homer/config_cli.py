"""Command lines derived from typed configs: a frozen dataclass's fields are a command's options.

A field becomes ``--field-name``, typed by its annotation and documented by the string literal
under it (its attribute docstring); a nested dataclass field adds its own fields as an argument
group, without a prefix, its default instance giving their defaults. A new option is one edit.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import enum
import functools
import inspect
import math
import pathlib
import textwrap
import types
import typing
from collections.abc import Callable, Iterator
from typing import Any, Literal, TypeVar

T = TypeVar("T")

_KEY = "homer.config_cli"


def option(
    *,
    flag: str | None = None,
    parse: Callable[[str], Any] | None = None,
    metavar: str | None = None,
    positional: bool = False,
    repeat: bool = False,
    cli: bool = True,
) -> dict[str, Any]:
    """Field metadata that changes how a field appears on the command line.

    ``flag`` renames it, ``parse`` converts the text (and raises ``ValueError`` or
    ``argparse.ArgumentTypeError`` on bad input), ``positional`` makes it an argument without a
    flag, ``repeat`` makes a ``tuple[X, ...]`` field a flag given once per value (``--x a --x b``),
    ``cli=False`` leaves it off the command line (set by code only).
    """
    return {
        _KEY: {"flag": flag, "parse": parse, "metavar": metavar, "positional": positional, "repeat": repeat, "cli": cli}
    }


class HelpFormatter(argparse.HelpFormatter):
    """One line per option where it fits, so that ``--help`` fits on a screen (a ``--x/--no-x``
    pair is shown as ``--[no-]x``)."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=30, width=100)

    def _format_action_invocation(self, action: argparse.Action) -> str:
        if isinstance(action, argparse.BooleanOptionalAction) and len(action.option_strings) == 2:
            return "--[no-]" + action.option_strings[0].removeprefix("--")
        return super()._format_action_invocation(action)


def whole_number(minimum: int) -> Callable[[str], int]:
    """An ``option(parse=...)`` for a whole number ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {value}")
        return value

    return parse


def finite_number(text: str) -> float:
    """An ``option(parse=...)`` for a finite number (``float`` alone takes ``inf`` and ``nan``)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the attribute docstring under it, for ``cls`` and its dataclass bases (read
    once per class: finding a class's source scans its module)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
        for node, following in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _leaf_fields(cls: type, base: Any = None) -> Iterator[tuple[tuple[str, ...], dataclasses.Field, type, type, Any]]:
    """(path of field names, field, its resolved type, the dataclass declaring it, its default), depth
    first. A nested field's default instance (``field(default_factory=lambda: Server(port=50051))``)
    gives the defaults of its leaves; ``base`` is that instance for ``cls``."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        default = _default(f) if base is None else getattr(base, f.name)
        if dataclasses.is_dataclass(kind):
            nested_base = None if default is dataclasses.MISSING else default
            for path, leaf, leaf_type, owner, leaf_default in _leaf_fields(kind, nested_base):
                yield (f.name, *path), leaf, leaf_type, owner, leaf_default
        else:
            yield (f.name,), f, kind, cls, default


def _unwrap_optional(kind: Any) -> tuple[Any, bool]:
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(members) == 1 and len(typing.get_args(kind)) == 2:
            return members[0], True
    return kind, False


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _enum_parser(kind: type[enum.Enum]) -> Callable[[str], enum.Enum]:
    def parse(text: str) -> enum.Enum:
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected one of {[m.value for m in kind]}, got {text!r}") from None

    return parse


def _sequence_element(kind: Any) -> Any | None:
    """``X`` for ``tuple[X, ...]``, else None."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def _value_kwargs(kind: Any) -> dict[str, Any] | None:
    """``type`` / ``choices`` / ``metavar`` of one value of type ``kind``; None if it has no text form."""
    if typing.get_origin(kind) is Literal:
        choices = list(typing.get_args(kind))
        return {"choices": choices, "type": type(choices[0])}
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        return {"type": _enum_parser(kind), "metavar": "{" + ",".join(str(m.value) for m in kind) + "}"}
    if kind in (int, float, str, pathlib.Path):
        return {"type": kind}
    return None


def _shown(default: Any) -> str:
    if isinstance(default, enum.Enum):
        return str(default.value)
    if isinstance(default, (tuple, list)):
        return " ".join(_shown(v) for v in default)
    return str(default)


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, **defaults: Any) -> None:
    """Add one option per leaf field of the dataclass ``cls``; ``defaults`` override its defaults.

    Types: ``bool`` (``--x`` when the default is false, ``--x/--no-x`` when true or ``None``), ``int``,
    ``float``, ``str``, ``pathlib.Path``, ``Literal[...]`` and ``enum.Enum`` (choices), ``X | None`` (the
    type of ``X``), ``tuple[X, ...]`` (one or more values after the flag, or with ``option(repeat=True)``
    one value per use of the flag). Anything else needs ``option(parse=...)``.
    """
    groups: dict[type, Any] = {}
    seen: dict[str, tuple[str, ...]] = {}
    for path, f, kind, owner, field_default in _leaf_fields(cls):
        meta = f.metadata.get(_KEY, {})
        if not meta.get("cli", True):
            continue
        name = path[-1]
        if name in seen:
            raise TypeError(f"{cls.__name__}: field {'.'.join(path)} has the same name as {'.'.join(seen[name])}")
        seen[name] = path
        if owner is cls:
            target = parser
        else:
            if owner not in groups:
                title = (inspect.getdoc(owner) or owner.__name__).splitlines()[0]
                groups[owner] = parser.add_argument_group(title)
            target = groups[owner]
        help_text = field_docs(owner).get(name, "")
        default = defaults.get(name, field_default)
        kind, optional = _unwrap_optional(kind)
        kwargs: dict[str, Any] = {"help": help_text, "dest": name}
        if meta.get("metavar"):
            kwargs["metavar"] = meta["metavar"]
        element = _sequence_element(kind)
        if meta.get("parse") is not None:
            kwargs["type"] = meta["parse"]
            element = None  # the parser reads the whole value
        elif kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction if default is True or optional else "store_true"
        else:
            value = _value_kwargs(kind if element is None else element)
            if value is None:
                raise TypeError(
                    f"{cls.__name__}.{'.'.join(path)}: no command-line form for {kind!r}; use option(parse=...)"
                )
            kwargs.update({k: v for k, v in value.items() if not (k == "metavar" and "metavar" in kwargs)})
        if meta.get("positional"):
            kwargs.pop("dest")
            if element is not None:
                kwargs["nargs"] = "+" if default is dataclasses.MISSING else "*"
            elif default is not dataclasses.MISSING:
                kwargs["nargs"] = "?"
            if default is not dataclasses.MISSING:
                kwargs["default"] = default
            target.add_argument(name, **kwargs)
            continue
        if element is not None and meta.get("repeat"):
            kwargs["action"] = "append"  # argparse appends to a copy of the default, so it must be a list
            default = list(default) if isinstance(default, tuple) else default
        elif element is not None:
            kwargs["nargs"] = "+"
        if default is dataclasses.MISSING:
            kwargs["required"] = True
        else:
            kwargs["default"] = default
            unset = default is None or isinstance(default, bool) or default in ("", [], ())
            said = "(default" in help_text  # the docstring names its default itself (e.g. "(default 480x640)")
            if not unset and not said and kwargs.get("action") in (None, "append"):
                shown = _shown(default)
                kwargs["help"] = f"{help_text} (default: {shown})" if help_text else f"default: {shown}"
        flag = meta.get("flag") or "--" + name.replace("_", "-")
        target.add_argument(flag, **kwargs)


def config_from_args(cls: type[T], namespace: argparse.Namespace, **overrides: Any) -> T:
    """The ``cls`` config the parsed ``namespace`` describes (fields not on the command line keep
    their defaults); ``overrides`` replace leaf fields by name."""

    def build(klass: type, base: Any) -> Any:
        values: dict[str, Any] = {}
        hints = typing.get_type_hints(klass)
        for f in dataclasses.fields(klass):
            if dataclasses.is_dataclass(hints[f.name]):
                nested_base = _default(f) if base is None else getattr(base, f.name)
                values[f.name] = build(hints[f.name], None if nested_base is dataclasses.MISSING else nested_base)
            elif f.name in overrides:
                values[f.name] = overrides[f.name]
            elif hasattr(namespace, f.name) and f.metadata.get(_KEY, {}).get("cli", True):
                value = getattr(namespace, f.name)
                values[f.name] = tuple(value) if isinstance(value, list) else value  # nargs / append
            elif base is not None:
                values[f.name] = getattr(base, f.name)
        return klass(**values)

    return build(cls, None)


def replace_leaves(config: T, **changes: Any) -> T:
    """``dataclasses.replace`` by leaf field name, through nested configs (a name that more than one
    leaf has is refused: replace the nested config that holds the one meant)."""
    remaining = dict(changes)
    leaves = [path[-1] for path, *_ in _leaf_fields(type(config))]
    ambiguous = sorted(name for name in changes if leaves.count(name) > 1)
    if ambiguous:
        raise TypeError(f"{type(config).__name__}: more than one field is named {ambiguous}")

    def rebuild(node: Any) -> Any:
        updates = {}
        for f in dataclasses.fields(node):
            value = getattr(node, f.name)
            if dataclasses.is_dataclass(value):
                updates[f.name] = rebuild(value)
            elif f.name in remaining:
                updates[f.name] = remaining.pop(f.name)
        return dataclasses.replace(node, **updates)

    result = rebuild(config)
    if remaining:
        raise TypeError(f"{type(config).__name__} has no field {sorted(remaining)}")
    return result


def config_key(config: Any) -> dict[str, Any]:
    """The config as plain JSON values (enums as their values, paths as strings), for cache keys."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, enum.Enum):
            return value.value
        if isinstance(value, pathlib.PurePath):
            return str(value)
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        return value

    return plain(config)
