"""What both benchmarks share around their stages: :class:`BenchmarkError` (input the user has to
change, exit code 2), the --reuse/--retrain flags, the held-out seed check, each stage timed
(:class:`Stages`), the results document, read checked and written atomically, and the cells a
run may reuse (:class:`CellCache`: its own and those of other folders, ``--cells-from``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from homer.clients.sim.tasks import EVALUATION_SEED_START

_LOGGER = logging.getLogger(__name__)


class BenchmarkError(Exception):
    """Input or on-disk state the user has to change (exit code 2)."""


def add_reuse_flags(parser: argparse.ArgumentParser, retrain_help: str) -> None:
    """The --reuse/--retrain pair on a config's ``reuse`` field (config_cli has no form for a pair)."""
    reuse = parser.add_mutually_exclusive_group()
    reuse.add_argument(
        "--reuse",
        dest="reuse",
        action="store_true",
        default=True,
        help="reuse runs and cells of equal settings (default)",
    )
    reuse.add_argument("--retrain", dest="reuse", action="store_false", help=retrain_help)


def check_seed_start(seed_start: int | None) -> None:
    """``--seed-start`` must lie in the held-out evaluation range (lower seeds are the training scenes)."""
    if seed_start is not None and seed_start < EVALUATION_SEED_START:
        raise BenchmarkError(
            f"--seed-start {seed_start} is below the held-out evaluation seeds (>= {EVALUATION_SEED_START}); "
            "lower seeds are the training scenes"
        )


@dataclass
class Stage:
    name: str
    outcome: str = "done"
    seconds: float = 0.0


class Stages:
    """Each stage's name, outcome and wall time: logged as it ends, summarised at the end."""

    def __init__(self, command: str) -> None:
        self.command = command  # "homer benchmark paper"
        self.done: list[Stage] = []

    @contextmanager
    def stage(self, name: str) -> Iterator[Stage]:
        stage, start = Stage(name), time.monotonic()
        yield stage
        stage.seconds = time.monotonic() - start
        self.done.append(stage)
        _LOGGER.info("%s: %s: %s in %.1f s", self.command, name, stage.outcome, stage.seconds)

    def summary(self) -> str:
        total = sum(s.seconds for s in self.done)
        lines = [f"{self.command}: {len(self.done)} stage(s) in {total:.1f} s"]
        return "\n".join(lines + [f"  {s.name}: {s.outcome}, {s.seconds:.1f} s" for s in self.done])


def json_equal(a: Any, b: Any) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


def load_results(path: Path, benchmark: str) -> dict[str, Any]:
    """The results document of ``benchmark`` at ``path`` ({} if none); ``BenchmarkError`` if it is
    not valid JSON or another benchmark's."""
    if not path.is_file():
        return {}
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BenchmarkError(f"{path} is not valid JSON ({exc}); delete it or pass --retrain") from None
    if document.get("benchmark") != benchmark:
        raise BenchmarkError(f"{path} is not a {benchmark} benchmark result; choose another --out")
    return document


def write_json(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` atomically (a crash never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2) + "\n")
    os.replace(tmp, path)


def parse_folders(text: str) -> tuple[Path, ...]:
    """'out/a,out/b' -> (Path('out/a'), Path('out/b')): the ``--cells-from`` folders."""
    folders = tuple(dict.fromkeys(Path(f.strip()) for f in text.split(",") if f.strip()))
    if not folders:
        raise argparse.ArgumentTypeError(f"expected folders like out/a,out/b, got {text!r}")
    return folders


@dataclass
class CellCache:
    """Evaluated cells a run may take instead of evaluating them again: its own results document's
    (``own``), then those of other runs' folders (``others``, in order), each only where its key
    equals the cell's: the same evaluation settings, checkpoints (SHA-256) and thread count."""

    own: dict[str, Any]
    others: list[tuple[Path, dict[str, Any]]] = field(default_factory=list)

    def find(self, name: str, key: dict[str, Any]) -> tuple[dict[str, Any], Path | None] | None:
        """``(cell, folder it came from or None for the run's own)``, or None if no cell matches."""
        sources = [(None, self.own), *self.others]
        for folder, cells in sources:
            cell = cells.get(name)
            if cell is not None and json_equal(cell.get("key"), key):
                return cell, folder
        return None


def load_cell_cache(own: dict[str, Any], folders: tuple[Path, ...], file: str, benchmark: str) -> CellCache:
    """The run's own cells and those of each ``folders``' ``file``; ``BenchmarkError`` if a folder
    has none or holds another benchmark's results."""
    others = []
    for folder in folders:
        path = Path(folder) / file
        if not path.is_file():
            raise BenchmarkError(f"--cells-from {folder}: there is no {file} in it")
        others.append((Path(folder), load_results(path, benchmark).get("cells", {})))
    return CellCache(own, others)
