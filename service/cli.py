"""``parco serve``: run the inference service with uvicorn on the bundled (or a given) model.

Every ``Settings`` field is a flag (``max_sessions`` -> ``--max-sessions``); flags beat ``PARCO_*``
environment variables, which beat the defaults. The service is one process: sessions live in its memory,
and ``--workers`` sets its inference threads.
"""

from __future__ import annotations

import argparse
import logging
import sys
import types
import typing
from pathlib import Path
from typing import Any

from parco.service.engine import BACKENDS
from parco.service.settings import Settings
from pydantic import ValidationError


def _flag_type(annotation: Any) -> tuple[Any, list[str] | None]:
    """argparse type and choices for a settings field's annotation."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        annotation = args[0]
    if typing.get_origin(annotation) is typing.Literal:
        return str, [str(a) for a in typing.get_args(annotation)]
    if annotation in (int, float, Path):
        return annotation, None
    return str, None


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco serve`` on a ``parco`` subparsers object."""
    p = subparsers.add_parser(
        "serve",
        help="run the HTTP inference service (uvicorn) on the bundled model",
        description="Run the ParCo-SDF inference service (uvicorn, one process) on the bundled model or "
        "--model-dir. Flags beat PARCO_* environment variables, which beat the defaults. The API is "
        "documented at /docs on the running server.",
        epilog="Each flag also reads from the environment variable shown, e.g. PARCO_PORT=9000.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    for name, field in Settings.model_fields.items():
        kind, choices = _flag_type(field.annotation)
        if name == "backend":
            choices = list(BACKENDS)
        default = field.default
        if name == "api_key":
            default = None
        p.add_argument(
            "--" + name.replace("_", "-"),
            dest=name,
            type=kind,
            choices=choices,
            default=argparse.SUPPRESS,
            help=f"{field.description} [PARCO_{name.upper()}; default: {default}]",
        )
    p.set_defaults(func=main)
    return p


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the flags given on the command line."""
    given = {k: v for k, v in vars(args).items() if k in Settings.model_fields}
    return Settings(**given)


def main(args: argparse.Namespace) -> None:
    """Validate the settings and the bundle, then serve until interrupted."""
    import uvicorn
    from parco.service.app import create_app
    from parco.service.engine import BundleError, load_bundle

    try:
        settings = settings_from_args(args)
    except ValidationError as e:
        sys.exit(f"parco serve: invalid settings:\n{e}")
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        load_bundle(settings.model_dir)  # refuse to start on a missing or tampered bundle (sha256 checked)
    except BundleError as e:
        sys.exit(f"parco serve: {e}")
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        workers=None,
        timeout_graceful_shutdown=10,
    )


def _standalone(argv: list[str] | None = None) -> None:
    """``python -m parco.service.cli serve ...`` (what ``parco serve`` runs, without the others)."""
    parser = argparse.ArgumentParser(prog="python -m parco.service.cli")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    _standalone(sys.argv[1:])


__all__ = ["add_parser", "main", "settings_from_args"]
