"""The committed gRPC stubs are what ``proto/generate.py`` makes of the committed ``.proto`` (issue 12):
editing the proto without regenerating fails here, and so does editing a generated file by hand."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROTO = ROOT / "proto"


def test_committed_stubs_are_fresh(tmp_path):
    pytest.importorskip("grpc_tools", reason="regenerating the stubs needs grpcio-tools (the dev extra)")
    subprocess.run([sys.executable, str(PROTO / "generate.py"), "--out", str(tmp_path)], check=True)
    made = sorted(p.name for p in (tmp_path / "parco" / "v1").glob("*_pb2*"))
    committed = sorted(p.name for p in (PROTO / "parco" / "v1").glob("*_pb2*"))
    assert (
        made == committed == ["reconstruction_pb2.py", "reconstruction_pb2.pyi", "reconstruction_pb2_grpc.py"]
    )
    stale = [
        name
        for name in made
        if (tmp_path / "parco" / "v1" / name).read_bytes() != (PROTO / "parco" / "v1" / name).read_bytes()
    ]
    assert not stale, f"stale stubs {stale}: run `make proto` (python proto/generate.py) and commit them"


def test_the_messages_are_the_protos():
    """The imported package is the generated one, and its descriptor is the committed proto's."""
    from google.protobuf import descriptor_pb2

    from parco.v1 import reconstruction_pb2 as pb

    fd = descriptor_pb2.FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(fd)
    assert fd.package == "parco.v1" and fd.name == "parco/v1/reconstruction.proto"
    methods = [m.name for m in fd.service[0].method]
    assert methods == [
        "CreateSession",
        "GetSession",
        "DeleteSession",
        "ListSessions",
        "PushFrame",
        "StreamFrames",
        "GetMesh",
        "GetSdfGrid",
        "QuerySdf",
        "Reconstruct",
        "GetModel",
    ]
    text = (PROTO / "parco" / "v1" / "reconstruction.proto").read_text()
    # every field carries a comment (units and frames are part of the contract)
    lines = text.splitlines()
    for i, line in enumerate(lines):
        s = line.strip()
        is_field = s.endswith(";") and "=" in s and not s.startswith(("//", "syntax", "package", "option"))
        if is_field:
            assert lines[i - 1].strip().startswith("//"), f"line {i + 1} has no comment: {s}"
