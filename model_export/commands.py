"""Shared wiring of the pipeline's ``suction-grasp`` subcommands.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``; these two
helpers turn that pair into the entry-point hook (``register``) and into a standalone
``python -m`` main, so every command is built the same way.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from typing import Any

AddArguments = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def register_command(subparsers: Any, name: str, help_text: str, doc: str | None,
                     add_arguments: AddArguments, run: Run) -> argparse.ArgumentParser:
    """Add subcommand ``name`` to ``subparsers`` with ``run`` as its handler."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        name, help=help_text, description=doc,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def standalone_main(prog: str, doc: str | None, add_arguments: AddArguments, run: Run,
                    argv: list[str] | None = None, *, configure_logging: bool = True) -> int:
    """Parse ``argv`` for one command outside the ``suction-grasp`` dispatcher and run it."""
    if configure_logging:
        logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    parser = argparse.ArgumentParser(prog=prog, description=doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))
