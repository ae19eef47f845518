"""Regenerate the gRPC code of ``homer_client.v1`` from ``protos/homer/v1/*.proto``.

Usage: ``python protos/generate.py`` (or ``--out DIR``, as the staleness test does). The proto
package stays ``homer.v1`` (the wire contract); only the generated Python imports are rewritten
from ``homer.v1`` to ``homer_client.v1``, the module path the client distribution installs.
"""

from __future__ import annotations

import argparse
import importlib.resources
import pathlib
import re
import sys
import tempfile

PROTO_ROOT = pathlib.Path(__file__).resolve().parent
REPO_ROOT = PROTO_ROOT.parent
PROTO_FILES = sorted((PROTO_ROOT / "homer" / "v1").glob("*.proto"))
GENERATED_DIR = REPO_ROOT / "packages" / "homer-client" / "src" / "homer_client" / "v1"
_IMPORT = re.compile(r"^from homer\.v1 import ", flags=re.M)


def generate(out_dir: pathlib.Path) -> list[pathlib.Path]:
    """Run protoc for every proto file into ``out_dir``; returns the files written."""
    from grpc_tools import protoc  # only needed when regenerating

    include = str(importlib.resources.files("grpc_tools") / "_proto")
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        args = [
            "protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={scratch}",
            f"--pyi_out={scratch}",
            f"--grpc_python_out={scratch}",
            *[str(p.relative_to(PROTO_ROOT)) for p in PROTO_FILES],
        ]
        if protoc.main(args) != 0:
            raise RuntimeError("protoc failed: " + " ".join(args))
        written = []
        for path in sorted((pathlib.Path(scratch) / "homer" / "v1").glob("*_pb2*.py*")):
            target = out_dir / path.name
            target.write_text(_IMPORT.sub("from homer_client.v1 import ", path.read_text()))
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=pathlib.Path, default=GENERATED_DIR, help="output folder")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
