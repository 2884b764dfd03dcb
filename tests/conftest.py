"""Suite-wide set-up: a private data directory for every app the tests build.

Apps built with default settings record their answers in ``SUCTION_GRASP_DATA_DIR``
(an embedded SQLite database); without this the suite would write one into the
working directory. Tests that need their own directory pass ``Settings(data_dir=...)``.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

DATA_DIR_ENV = "SUCTION_GRASP_DATA_DIR"
_created: list[str] = []


def pytest_configure(config: object) -> None:
    if DATA_DIR_ENV not in os.environ:
        path = tempfile.mkdtemp(prefix="suction-grasp-test-data-")
        _created.append(path)
        os.environ[DATA_DIR_ENV] = path


def pytest_unconfigure(config: object) -> None:
    for path in _created:
        os.environ.pop(DATA_DIR_ENV, None)
        shutil.rmtree(path, ignore_errors=True)


# --------------------------------------------------------------------------- PostgreSQL


def _postgres_module():
    import importlib.util
    import sys
    from pathlib import Path

    name = "tests_postgres_helper"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(
            "_postgres.py"))
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def _start_postgres():
    helper = _postgres_module()
    try:
        server = helper.PostgresServer()
        server.start()
    except helper.PostgresUnavailableError as exc:
        pytest.skip(f"PostgreSQL tests skipped: {exc}")
    return server


@pytest.fixture(scope="session")
def postgres_server():
    """A PostgreSQL server for the whole session (skips, saying why, when none can run)."""
    server = _start_postgres()
    yield server
    server.cleanup()


@pytest.fixture
def postgres_url(postgres_server) -> str:
    """The URL of a fresh, empty database on the session's PostgreSQL server."""
    return postgres_server.create_database()


@pytest.fixture
def private_postgres():
    """A PostgreSQL server of this test's own, which it may stop and start."""
    server = _start_postgres()
    yield server
    server.cleanup()


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    """Each test twice: on embedded SQLite and on a real PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{(tmp_path / 'feedback.sqlite3').as_posix()}"
    return request.getfixturevalue("postgres_url")
