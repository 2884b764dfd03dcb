"""Alembic environment of the feedback database.

Run by ``service.feedback.database.migrate`` with the caller's connection in
``config.attributes["connection"]`` (the service never reads an ``alembic.ini``), or
by the ``alembic`` command line with ``-x url=...`` for a hand-run upgrade.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import Connection, create_engine

from service.feedback.tables import metadata

config = context.config


def _run(connection: Connection) -> None:
    context.configure(connection=connection, target_metadata=metadata,
                      render_as_batch=True, compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


connection = config.attributes.get("connection")
if connection is not None:
    _run(connection)
else:
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
        "sqlalchemy.url")
    if not url:
        raise RuntimeError("give the database as: alembic -x url=<SQLAlchemy URL> upgrade head")
    engine = create_engine(url)
    with engine.connect() as conn:
        _run(conn)
    engine.dispose()
