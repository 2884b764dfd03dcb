"""Engines and migrations of the feedback database.

``make_engine(url)`` builds the SQLAlchemy engine for SQLite (the embedded default) or
PostgreSQL (``postgresql+psycopg://...``). SQLite runs in WAL mode with
``synchronous=FULL``, so a committed transaction survives ``kill -9`` of the process
and a power cut, and readers never block the writer; every connection waits at most
``timeout_s`` for a lock (``busy_timeout``). PostgreSQL connections are checked before
use (``pool_pre_ping``), so a restarted database server costs one failed call, not a
broken pool.

``migrate(engine)`` brings the schema to the newest Alembic revision shipped in
``service/feedback/migrations``. On PostgreSQL it holds an advisory lock meanwhile, so
replicas starting together do not race each other through the same upgrade.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url

logger = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).with_name("migrations")
#: Key of the PostgreSQL advisory lock held while migrating (any fixed 64-bit number).
MIGRATION_LOCK_KEY = 0x5347_4642  # "SGFB"
_MS_PER_S = 1000


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def sqlite_path(url: str) -> Path | None:
    """The database file of a SQLite URL (``None`` for an in-memory database)."""
    database = make_url(url).database
    if not database or database == ":memory:":
        return None
    return Path(database)


def _sqlite_pragmas(timeout_s: float) -> Any:
    def on_connect(dbapi_connection: Any, _record: Any) -> None:
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute(f"PRAGMA busy_timeout = {int(timeout_s * _MS_PER_S)}")
            cursor.execute("PRAGMA journal_mode = WAL")
            cursor.execute("PRAGMA synchronous = FULL")
            cursor.execute("PRAGMA foreign_keys = ON")
        finally:
            cursor.close()

    return on_connect


def make_engine(url: str, *, timeout_s: float = 5.0) -> Engine:
    """An engine for ``url``; creates the parent directory of a SQLite file."""
    if is_sqlite(url):
        path = sqlite_path(url)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"timeout": timeout_s, "check_same_thread": False},
            pool_timeout=timeout_s,
        )
        event.listen(engine, "connect", _sqlite_pragmas(timeout_s))
        return engine
    connect_args: dict[str, Any] = {}
    if make_url(url).get_backend_name() == "postgresql":
        connect_args = {
            "connect_timeout": max(1, int(round(timeout_s))),
            # A statement stuck on a lock fails (503) instead of holding a worker.
            "options": f"-c statement_timeout={int(timeout_s * _MS_PER_S)}",
        }
    return create_engine(url, pool_pre_ping=True, pool_timeout=timeout_s,
                         connect_args=connect_args)


def alembic_config() -> Config:
    """The Alembic configuration of the shipped migrations (no ini file)."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


def head_revision() -> str | None:
    """The newest revision shipped with this code."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (``None``: never migrated)."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def migrate(engine: Engine) -> str | None:
    """Upgrade the database to the newest revision; returns it."""
    config = alembic_config()
    with engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"),
                               {"key": MIGRATION_LOCK_KEY})
        config.attributes["connection"] = connection
        command.upgrade(config, "head")
    revision = current_revision(engine)
    logger.info("feedback database at revision %s", revision)
    return revision
