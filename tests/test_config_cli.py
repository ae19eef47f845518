"""The command line derived from typed configs (homer.config_cli)."""

from __future__ import annotations

import argparse
import dataclasses
import enum
import pathlib
from typing import Literal

import pytest

from homer.config_cli import (
    HelpFormatter,
    add_config_arguments,
    config_from_args,
    config_key,
    finite_number,
    option,
    replace_leaves,
    whole_number,
)


class Colour(enum.Enum):
    RED = "red"
    GREEN = "green"


def _degrees(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 180:
        raise argparse.ArgumentTypeError(f"expected degrees in [0, 180], got {text!r}")
    return value


@dataclasses.dataclass(frozen=True)
class Inner:
    """Inner options"""

    retries: int = 2
    """how many retries"""
    turn_deg: float = dataclasses.field(default=90.0, metadata=option(parse=_degrees))
    """jaw turn per retry"""


@dataclasses.dataclass(frozen=True)
class Outer:
    task: Literal["cube", "cabinet"]
    """which task"""
    out: pathlib.Path | None = None
    """where results go"""
    colour: Colour = Colour.GREEN
    """the cube's colour"""
    video: bool = False
    """record videos"""
    latch: bool = True
    """latch the gripper"""
    inner: Inner = dataclasses.field(default_factory=Inner)
    secret: str = dataclasses.field(default="", metadata=option(cli=False))


def parse(argv: list[str]) -> Outer:
    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_arguments(parser, Outer)
    return config_from_args(Outer, parser.parse_args(argv))


def test_every_field_becomes_a_typed_option_named_after_it() -> None:
    config = parse(["--task", "cabinet", "--out", "x", "--colour", "red", "--video", "--no-latch", "--retries", "5"])
    assert config == Outer(
        task="cabinet", out=pathlib.Path("x"), colour=Colour.RED, video=True, latch=False, inner=Inner(retries=5)
    )


def test_defaults_come_from_the_config_and_a_required_field_is_required() -> None:
    assert parse(["--task", "cube"]) == Outer(task="cube")
    with pytest.raises(SystemExit):
        parse([])


def test_bad_values_are_refused_by_the_field_parser() -> None:
    for argv in (["--task", "sofa"], ["--task", "cube", "--colour", "blue"], ["--task", "cube", "--turn-deg", "400"]):
        with pytest.raises(SystemExit):
            parse(argv)


def test_help_comes_from_the_attribute_docstrings_and_code_only_fields_stay_off() -> None:
    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_arguments(parser, Outer)
    text = parser.format_help()
    assert "jaw turn per retry (default: 90.0)" in text
    assert "Inner options" in text
    assert "--secret" not in text


def test_nested_fields_are_replaced_and_keyed_by_leaf_name() -> None:
    config = replace_leaves(Outer(task="cube"), retries=0, colour=Colour.RED)
    assert config.inner.retries == 0 and config.colour is Colour.RED
    assert config_key(config)["inner"] == {"retries": 0, "turn_deg": 90.0}
    assert config_key(config)["colour"] == "red"
    with pytest.raises(TypeError, match="no field"):
        replace_leaves(config, nonsense=1)


@dataclasses.dataclass(frozen=True)
class Service:
    inner: Inner = dataclasses.field(default_factory=lambda: Inner(retries=7))
    name: str = "wbc"
    """the service's name"""


def test_a_nested_fields_default_instance_gives_its_leaves_defaults() -> None:
    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_arguments(parser, Service)
    assert "how many retries (default: 7)" in parser.format_help()
    assert config_from_args(Service, parser.parse_args([])) == Service()
    assert config_from_args(Service, parser.parse_args(["--retries", "3"])).inner == Inner(retries=3)
    assert config_from_args(Service, argparse.Namespace()).inner.retries == 7  # off the command line: the instance's


@dataclasses.dataclass(frozen=True)
class Lists:
    files: tuple[pathlib.Path, ...] = dataclasses.field(metadata=option(positional=True))
    """input files"""
    presets: tuple[Literal["cpu", "paper"], ...] = ("cpu", "paper")
    """presets to measure"""
    variant: tuple[str, ...] = dataclasses.field(default=(), metadata=option(repeat=True, metavar="KEY=VALUE"))
    """a task option (repeatable)"""
    preload: bool | None = None
    """read everything first (default: the preset's)"""
    cores: int = 1
    """cores to pin"""
    size: tuple[int, int] = dataclasses.field(
        default=(480, 640), metadata=option(parse=lambda text: tuple(map(int, text.split("x"))), metavar="HxW")
    )
    """frame size (default 480x640)"""


def test_tuples_take_several_values_or_a_repeated_flag_and_optional_bools_both_forms() -> None:
    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_arguments(parser, Lists)
    config = config_from_args(Lists, parser.parse_args(["a", "b", "--presets", "cpu", "--variant", "x=1"]))
    assert config == Lists(files=(pathlib.Path("a"), pathlib.Path("b")), presets=("cpu",), variant=("x=1",))
    both = config_from_args(Lists, parser.parse_args(["a", "--variant", "x=1", "--variant", "y=2", "--no-preload"]))
    assert both.variant == ("x=1", "y=2") and both.preload is False and both.presets == ("cpu", "paper")
    assert config_from_args(Lists, parser.parse_args(["a", "--preload"])).preload is True
    assert config_from_args(Lists, parser.parse_args(["a"])).variant == ()  # the default list is not appended to
    text = parser.format_help()
    assert "presets to measure (default: cpu paper)" in text and "cores to pin (default: 1)" in text
    assert "frame size (default 480x640)\n" in text  # a docstring that names its default gets no second one
    assert config_from_args(Lists, parser.parse_args(["a", "--size", "4x8"])).size == (4, 8)
    for argv in ([], ["a", "--presets", "gpu"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)


@dataclasses.dataclass(frozen=True)
class Agent:
    """agent options"""

    retries: int = dataclasses.field(default=1, metadata=option(parse=whole_number(0)))
    """retries per episode"""
    turn_deg: float = dataclasses.field(default=90.0, metadata=option(parse=finite_number))
    """jaw turn"""
    latch: bool = True
    """latch the gripper"""
    steps: int = dataclasses.field(default=8, metadata=option(cli=False))


@dataclasses.dataclass(frozen=True)
class Run:
    steps: int | None = None
    """steps override"""
    agent: Agent = dataclasses.field(default_factory=Agent)


def test_number_parsers_say_what_they_expect_and_pairs_show_as_no_prefix(capsys) -> None:
    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    add_config_arguments(parser, Run)
    assert config_from_args(Run, parser.parse_args(["--retries", "3", "--turn-deg", "-45"])).agent == Agent(3, -45.0)
    for argv, message in (
        (["--retries", "-1"], "expected a whole number >= 0, got -1"),
        (["--retries", "1.5"], "expected a whole number >= 0, got '1.5'"),
        (["--turn-deg", "inf"], "expected a finite number, got 'inf'"),
        (["--turn-deg", "nan"], "expected a finite number, got 'nan'"),
    ):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert message in capsys.readouterr().err
    assert "  --[no-]latch " in parser.format_help()


def test_a_name_two_leaves_share_is_not_replaced_by_leaf_name() -> None:
    with pytest.raises(TypeError, match=r"more than one field is named \['steps'\]"):
        replace_leaves(Run(), steps=3)
    assert replace_leaves(Run(), retries=2).agent.retries == 2
