"""The generated code in homer_client.v1 is what protos/generate.py makes from the .proto files."""

from __future__ import annotations

import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
GENERATED = REPO / "packages" / "homer-client" / "src" / "homer_client" / "v1"


def test_generated_code_is_up_to_date(tmp_path: pathlib.Path) -> None:
    subprocess.run(
        [sys.executable, str(REPO / "protos" / "generate.py"), "--out", str(tmp_path)],
        check=True,
        capture_output=True,
        cwd=REPO,
    )
    fresh = {p.name: p.read_bytes() for p in tmp_path.glob("*_pb2*.py*")}
    committed = {p.name: p.read_bytes() for p in GENERATED.glob("*_pb2*.py*")}
    assert fresh, "protoc produced nothing"
    assert sorted(fresh) == sorted(committed), "homer_client/v1 files differ from the .proto set; run `make protos`"
    stale = [name for name in fresh if fresh[name] != committed[name]]
    assert not stale, f"stale generated files {stale}; run `make protos`"
    # every proto file has its generated modules
    protos = sorted((REPO / "protos" / "homer" / "v1").glob("*.proto"))
    for proto in protos:
        for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
            assert proto.stem + suffix in committed
