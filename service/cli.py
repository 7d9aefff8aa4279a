"""``parco serve``: run the inference service with uvicorn on the bundled (or a given) model.

Every ``Settings`` field is a flag (``max_sessions`` -> ``--max-sessions``), made by pydantic-settings'
CLI source on the ``serve`` subparser; flags beat ``PARCO_*`` environment variables, which beat the
defaults. A value of the wrong type or out of range is refused as "invalid settings" when ``Settings``
is built, and a keys file that cannot be used (``parco.service.keys``) by its line, before anything
starts. The service is one process: sessions live in its memory, and
``--workers`` sets its inference threads. uvicorn runs with the connection deadlines of
``parco.service.server`` (header, idle and body timeouts, from the same settings).
"""

from __future__ import annotations

import argparse
import logging
import sys
import typing
from typing import Any, Literal

from pydantic import ValidationError
from pydantic_settings import CliSettingsSource

from parco.service.engine import BACKENDS
from parco.service.settings import Settings


def _add_argument(parser: argparse.ArgumentParser, *names: str, **kwargs: Any) -> argparse.Action:
    """``add_argument`` with argparse's own check of a closed set of values: pydantic-settings lists a
    ``Literal``'s values in the metavar but checks them only when ``Settings`` is built, and ``backend`` is
    a ``str`` checked against ``BACKENDS``; so ``--log-level loud`` stays a usage error at parse time."""
    dest = kwargs.get("dest", "")
    annotation = getattr(Settings.model_fields.get(dest), "annotation", None)
    if typing.get_origin(annotation) is Literal:
        kwargs["choices"] = typing.get_args(annotation)
    elif dest == "backend":
        kwargs["choices"] = BACKENDS
        kwargs["metavar"] = "{" + ",".join(BACKENDS) + "}"
    return parser.add_argument(*names, **kwargs)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco serve`` on a ``parco`` subparsers object."""
    p = subparsers.add_parser(
        "serve",
        help="run the HTTP inference service (uvicorn) on the bundled model",
        description="Run the ParCo-SDF inference service (uvicorn, one process) on the bundled model or "
        "--model-dir. Flags beat PARCO_* environment variables, which beat the defaults. The API is "
        "documented at /docs on the running server.",
        epilog="Each flag also reads from the environment variable shown, e.g. PARCO_PORT=9000.",
    )
    source = CliSettingsSource(
        Settings,
        root_parser=p,
        add_argument_method=_add_argument,
        cli_kebab_case=True,
        cli_show_env_vars=True,
        cli_hide_none_type=True,
    )
    p.set_defaults(func=main, settings_source=source)
    return p


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the flags given on the command line."""
    given = {k: v for k, v in vars(args).items() if k in Settings.model_fields}
    return Settings(_cli_settings_source=args.settings_source(parsed_args=given))


def main(args: argparse.Namespace) -> None:
    """Validate the settings and the bundle, then serve until interrupted."""
    import uvicorn

    from parco.service.app import create_app
    from parco.service.engine import BundleError, load_bundle
    from parco.service.keys import KeyFileError
    from parco.service.server import uvicorn_options

    try:
        settings = settings_from_args(args)
    except ValidationError as e:
        sys.exit(f"parco serve: invalid settings:\n{e}")
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        load_bundle(settings.model_dir)  # refuse to start on a missing or tampered bundle (sha256 checked)
        if settings.companion_model is not None:
            load_bundle(settings.companion_model)
    except BundleError as e:
        sys.exit(f"parco serve: {e}")
    try:
        app = create_app(settings)  # reads the API keys
    except KeyFileError as e:
        sys.exit(f"parco serve: invalid API keys: {e}")
    uvicorn.run(app, workers=None, **uvicorn_options(settings))


def _standalone(argv: list[str] | None = None) -> None:
    """``python -m parco.service.cli serve ...`` (what ``parco serve`` runs, without the others)."""
    parser = argparse.ArgumentParser(prog="python -m parco.service.cli")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    _standalone(sys.argv[1:])


__all__ = ["add_parser", "main", "settings_from_args"]
