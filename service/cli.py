"""``suction-grasp serve``: run the service under uvicorn.

Registered with the client's command line through the entry-point group
``suction_grasp.commands`` (``serve = "service.cli:register"``), and runnable on its
own as ``python -m service.cli serve``. Settings come from ``SUCTION_GRASP_*``
environment variables; the options here override them. On SIGTERM/SIGINT uvicorn stops
accepting connections and gives in-flight requests ``graceful_shutdown_s`` seconds to
finish before the lifespan closes the inference workers.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

EXIT_OK = 0
EXIT_SERVER_FAILED = 1
EXIT_BAD_SETTINGS = 2

logger = logging.getLogger(__name__)


def _add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000)")
    parser.add_argument("--model", type=Path, metavar="PATH",
                        help="model directory (or a directory of them) to serve; default: "
                        "SUCTION_GRASP_MODEL_DIR, else the bundled default model if installed")
    parser.add_argument("--no-bundled-model", action="store_true",
                        help="without --model or SUCTION_GRASP_MODEL_DIR, serve the analytic "
                        "policy only instead of the bundled model")
    parser.add_argument("--log-format", choices=["json", "text"], help="default json")
    parser.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    parser.set_defaults(func=run_serve)


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to ``subparsers`` (the entry-point hook)."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "serve", help="run the grasp service (HTTP)",
        description="Serve the grasp API with uvicorn. Settings: SUCTION_GRASP_* "
        "environment variables, overridden by these options.",
    )
    _add_serve_arguments(parser)
    return parser


def settings_from_args(args: argparse.Namespace) -> Any:
    """``Settings`` from the environment with the command-line options applied.

    When neither ``--model`` nor ``SUCTION_GRASP_MODEL_DIR`` names a model, the bundled
    default model (``service/models/default``) is served if this installation has one
    (API.md: ``make serve`` serves the bundled default model).
    """
    from service.models import bundled_model_dir
    from service.settings import Settings

    overrides: dict[str, Any] = {}
    for option, name in (("host", "host"), ("port", "port"), ("model", "model_dir"),
                         ("log_format", "log_format"), ("log_level", "log_level")):
        value = getattr(args, option, None)
        if value is not None:
            overrides[name] = value
    settings = Settings(**overrides)
    bundled = bundled_model_dir()
    if settings.model_dir is None and bundled is not None and not args.no_bundled_model:
        settings = settings.model_copy(update={"model_dir": bundled})
        logger.info("serving the bundled default model from %s", bundled)
    return settings


def serve(settings: Any) -> int:
    """Run the service until a shutdown signal; returns the exit code."""
    import uvicorn

    from service.api.app import create_app
    from service.logging_config import configure_logging

    configure_logging(settings.log_format, settings.log_level)
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        lifespan="on",
        log_config=None,  # configure_logging already routes uvicorn's loggers
        access_log=False,  # the service logs one structured line per request itself
        server_header=False,
        timeout_graceful_shutdown=int(round(settings.graceful_shutdown_s)),
    )
    server = uvicorn.Server(config)
    server.run()
    return EXIT_OK if server.started else EXIT_SERVER_FAILED


def run_serve(args: argparse.Namespace) -> int:
    """``func`` of the ``serve`` subcommand."""
    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        print(f"suction-grasp serve: invalid settings:\n{exc}", file=sys.stderr)
        return EXIT_BAD_SETTINGS
    return serve(settings)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m service.cli serve [...]``."""
    parser = argparse.ArgumentParser(prog="suction-grasp")
    subparsers = parser.add_subparsers(dest="command", required=True)
    register(subparsers)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
