"""Regenerate the Python gRPC code in ``homer/v1`` from ``protos/homer/v1/*.proto``.

Usage: ``python protos/generate.py`` (or ``--out DIR`` to write elsewhere, as the staleness
test does). The output is deterministic for a given grpcio-tools version.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

PROTO_ROOT = pathlib.Path(__file__).resolve().parent
REPO_ROOT = PROTO_ROOT.parent
PROTO_FILES = sorted((PROTO_ROOT / "homer" / "v1").glob("*.proto"))


def generate(out_root: pathlib.Path) -> list[pathlib.Path]:
    """Run protoc for every proto file; returns the files written under ``out_root``."""
    import importlib.resources

    from grpc_tools import protoc  # imported here: only needed when regenerating

    include = str(importlib.resources.files("grpc_tools") / "_proto")
    out_root.mkdir(parents=True, exist_ok=True)
    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--grpc_python_out={out_root}",
        *[str(p.relative_to(PROTO_ROOT)) for p in PROTO_FILES],
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed: " + " ".join(args))
    return sorted((out_root / "homer" / "v1").glob("*_pb2*.py*"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=pathlib.Path, default=REPO_ROOT, help="output root (default: the repo)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
