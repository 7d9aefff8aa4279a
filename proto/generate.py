"""Regenerate the Python stubs of ``proto/parco/v1/*.proto`` (``make proto``).

    python proto/generate.py            # rewrite proto/parco/v1/*_pb2*.py[i] in place
    python proto/generate.py --out DIR  # write them under DIR/parco/v1 instead (the staleness test)

The stubs are committed, so an install needs no code generator; ``grpcio-tools`` (pinned in the ``dev``
extra) makes them, and ``tests/service/test_grpc_stubs.py`` fails when the committed ones differ from
what it makes of the committed ``.proto`` files. The proto package ``parco.v1`` is the Python package
``parco.v1`` (``pyproject.toml`` maps it onto this folder), so the generated imports resolve as they are.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
"""The proto root: ``parco/v1/reconstruction.proto`` lies under it, as its package says."""


def protos() -> list[Path]:
    return sorted((ROOT / "parco" / "v1").glob("*.proto"))


def generate(out: Path) -> list[Path]:
    """Run protoc (grpcio-tools) on every proto; the files it wrote under ``out``."""
    from grpc_tools import protoc

    out.mkdir(parents=True, exist_ok=True)
    files = [str(p.relative_to(ROOT)) for p in protos()]
    args = ["protoc", f"-I{ROOT}", f"--python_out={out}", f"--pyi_out={out}", f"--grpc_python_out={out}"]
    if protoc.main([*args, *files]) != 0:
        raise SystemExit("protoc failed")
    return sorted((out / "parco" / "v1").glob("*_pb2*"))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT, help="root to write parco/v1/ under (default: here)")
    args = p.parse_args(argv)
    for path in generate(args.out):
        print(path)


if __name__ == "__main__":
    main(sys.argv[1:])
