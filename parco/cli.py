"""The ``parco`` command line. Each subcommand is registered by the package that owns it, and only the
package of the command being run is imported: ``parco serve`` imports nothing from training, export or
the benchmarks, so it runs on the torch-free runtime install (``parco --help`` imports every command's
parser module; those are torch-free too)."""

from __future__ import annotations

import argparse
import importlib
import sys

from parco import __version__

COMMANDS: dict[str, str] = {
    "data": "parco.model.cli",
    "train": "parco.model.cli",
    "average": "parco.model.cli",
    "evaluate": "parco.bench.cli",
    "export": "parco.export.cli",
    "bench": "parco.bench.run",
    "serve": "parco.service.cli",
    "keygen": "parco.service.keys",
    "demo": "parco.demo",
}
"""Subcommand -> the module whose ``add_parser(subparsers)`` registers it."""


def _command(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not an option), if known."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: just the named command's, or every command's when none is named."""
    p = argparse.ArgumentParser(prog="parco", description="ParCo-SDF: data, training, export and serving.")
    p.add_argument("--version", action="version", version=f"parco {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    named = _command(list(argv or []))
    modules = [COMMANDS[named]] if named else list(dict.fromkeys(COMMANDS.values()))
    for module in modules:
        importlib.import_module(module).add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError) as e:  # bad input: a one-line message, not a traceback
        raise SystemExit(f"parco {args.command}: error: {e}") from e


if __name__ == "__main__":
    main()
