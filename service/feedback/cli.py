"""``suction-grasp feedback``: the recorded outcomes from the command line.

``feedback stats`` reads the database the service writes (the same
``SUCTION_GRASP_DATABASE_URL`` / ``SUCTION_GRASP_DATA_DIR`` settings, or ``--database``
and ``--data-dir``) and prints the table of ``GET /v1/feedback/stats``. Further
``feedback`` subcommands come from other packages through the entry-point group
``suction_grasp.feedback_commands`` (the training package adds ``export``), the same
way the top-level commands are found.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from pydantic import ValidationError

EXIT_OK = 0
EXIT_UNAVAILABLE = 1
EXIT_USAGE = 2
COMMAND_GROUP = "suction_grasp.feedback_commands"


def iso_time(text: str) -> datetime:
    """argparse type: an ISO 8601 time, UTC when it names no offset."""
    try:
        value = datetime.fromisoformat(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not an ISO 8601 time: {text!r}") from exc
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def add_database_options(parser: argparse.ArgumentParser) -> None:
    """``--database URL`` and ``--data-dir DIR`` (defaults: the service's settings)."""
    parser.add_argument("--database", metavar="URL",
                        help="SQLAlchemy URL (default: SUCTION_GRASP_DATABASE_URL, else "
                        "SQLite in the data directory)")
    parser.add_argument("--data-dir", type=Path, metavar="DIR",
                        help="data directory (default: SUCTION_GRASP_DATA_DIR or "
                        "data/suction-grasp)")


def settings_from_args(args: argparse.Namespace) -> Any:
    """The service settings with ``--database`` / ``--data-dir`` applied."""
    from service.settings import Settings

    overrides: dict[str, Any] = {}
    if getattr(args, "database", None):
        overrides["database_url"] = args.database
    if getattr(args, "data_dir", None) is not None:
        overrides["data_dir"] = args.data_dir
    return Settings(**overrides)


class FeedbackCommandError(Exception):
    """A failure a feedback command reports as one line on stderr."""


def open_store(settings: Any) -> Any:
    """A migrated ``FeedbackStore`` on the settings' database (``FeedbackCommandError``
    when there is none or it cannot be opened)."""
    from service.feedback.database import is_sqlite, make_engine, sqlite_path
    from service.feedback.store import FeedbackStore

    url = settings.resolved_database_url()
    if is_sqlite(url):
        path = sqlite_path(url)
        if path is None or not path.is_file():
            raise FeedbackCommandError(
                f"no feedback database at {path}; set SUCTION_GRASP_DATA_DIR or --data-dir "
                "to where the service keeps its data")
    store = FeedbackStore(make_engine(url, timeout_s=settings.database_timeout_s))
    if not store.migrate():
        raise FeedbackCommandError(f"the feedback database cannot be opened: {store.last_error}")
    return store


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{100.0 * value:5.1f} %"


def format_stats(stats: Any) -> str:
    """The table of a ``service.schemas.FeedbackStats``."""
    lines = [f"tries {stats.total}, successes {stats.successes}, "
             f"success rate {_rate(stats.success_rate).strip()}", ""]
    header = f"{'model':<28} {'version':<14} {'policy':<9} {'tries':>7} {'successes':>9} " \
             f"{'rate':>8}"
    lines += [header, "-" * len(header)]
    for row in stats.by_model:
        lines.append(f"{row.name[:28]:<28} {row.version[:14]:<14} {row.policy:<9} "
                     f"{row.total:>7} {row.successes:>9} {_rate(row.success_rate):>8}")
    lines += ["", f"{'policy':<9} {'tries':>7} {'successes':>9} {'rate':>8}"]
    for row in stats.by_policy:
        lines.append(f"{row.policy:<9} {row.total:>7} {row.successes:>9} "
                     f"{_rate(row.success_rate):>8}")
    lines += ["", f"{'rank':>4} {'tries':>7} {'successes':>9} {'rate':>8}"]
    for row in stats.by_rank:
        lines.append(f"{row.rank:>4} {row.total:>7} {row.successes:>9} "
                     f"{_rate(row.success_rate):>8}")
    return "\n".join(lines)


def run_stats(args: argparse.Namespace) -> int:
    """``func`` of ``feedback stats``."""
    from service.errors import ServiceUnavailableError
    from service.feedback.service import stats_response
    from service.feedback.store import StatsFilter

    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        print(f"suction-grasp feedback stats: invalid settings:\n{exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        store = open_store(settings)
    except FeedbackCommandError as exc:
        print(f"suction-grasp feedback stats: {exc}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    try:
        stats = stats_response(store.stats(StatsFilter(
            since=args.since, until=args.until, model=args.model, version=args.version,
            policy=args.policy)))
    except ServiceUnavailableError as exc:
        print(f"suction-grasp feedback stats: {exc.message}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    finally:
        store.close()
    print(stats.model_dump_json(indent=2) if args.json else format_stats(stats))
    return EXIT_OK


def _load_plugins(subparsers: Any) -> None:
    for entry_point in metadata.entry_points(group=COMMAND_GROUP):
        try:
            register: Callable[[Any], None] = entry_point.load()
            register(subparsers)
        except Exception as exc:  # e.g. the training extra is not installed here
            print(f"suction-grasp feedback: note: {entry_point.name!r} not available: {exc}",
                  file=sys.stderr)


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``feedback`` and its subcommands (the entry-point hook)."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "feedback", help="recorded pick outcomes: stats, export",
        description="Read the pick outcomes the service recorded.")
    commands = parser.add_subparsers(dest="feedback_command", metavar="SUBCOMMAND",
                                     required=True)
    stats = commands.add_parser("stats", help="success rates by model, policy and rank",
                                description="Success rates of the reported tries, from the "
                                "service's database.")
    add_database_options(stats)
    stats.add_argument("--since", type=iso_time, help="ISO 8601; tries at or after")
    stats.add_argument("--until", type=iso_time, help="ISO 8601; tries before")
    stats.add_argument("--model", help="model name")
    stats.add_argument("--version", help="model version")
    stats.add_argument("--policy", choices=["learned", "analytic"])
    stats.add_argument("--json", action="store_true", help="print the stats as JSON")
    stats.set_defaults(func=run_stats)
    _load_plugins(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m service.feedback.cli feedback stats [...]``."""
    parser = argparse.ArgumentParser(prog="suction-grasp")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
