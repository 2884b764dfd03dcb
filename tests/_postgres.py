"""A throw-away PostgreSQL server for the tests: ``initdb`` a temporary cluster, start it.

Uses the server binaries of the system (the Debian ``postgresql`` package that
``make install-dev`` installs as root: ``/usr/lib/postgresql/<major>/bin``, or
``pg_ctl`` on PATH). PostgreSQL refuses to run as root, so as root the cluster
belongs to the ``postgres`` user and every server command runs through ``runuser``.
The server listens on 127.0.0.1 on a free port with ``trust`` authentication; it is
for tests only.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

#: Seconds to wait for the server to start or stop.
START_TIMEOUT_S = 60
SUPERUSER = "suction"
SERVER_USER = "postgres"


class PostgresUnavailableError(RuntimeError):
    """No PostgreSQL server can be started here; the message says why."""


def find_bin_dir() -> Path:
    on_path = shutil.which("pg_ctl")
    candidates = [Path(on_path).resolve().parent] if on_path else []
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for directory in candidates:
        if (directory / "initdb").is_file() and (directory / "pg_ctl").is_file():
            return directory
    raise PostgresUnavailableError(
        "no PostgreSQL server binaries (initdb, pg_ctl); install the Debian package "
        "'postgresql' (make install-dev does as root)")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class PostgresServer:
    """One temporary cluster; ``start()``, ``stop()``, ``url(database)``, ``cleanup()``."""

    def __init__(self) -> None:
        self.bin_dir = find_bin_dir()
        self.as_root = os.geteuid() == 0
        if self.as_root:
            try:
                self.owner = pwd.getpwnam(SERVER_USER)
            except KeyError as exc:
                raise PostgresUnavailableError(
                    f"running as root and there is no '{SERVER_USER}' user to own the "
                    "cluster (the postgresql package creates it)") from exc
            if shutil.which("runuser") is None:
                raise PostgresUnavailableError("running as root without runuser(1)")
        self.root = Path(tempfile.mkdtemp(prefix="suction-grasp-pg-"))
        self.data = self.root / "data"
        self.port = _free_port()
        if self.as_root:
            os.chown(self.root, self.owner.pw_uid, self.owner.pw_gid)
        self._run("initdb", "-D", str(self.data), "-U", SUPERUSER, "-A", "trust",
                  "-E", "UTF8", "--no-sync")

    def _command(self, tool: str, *args: str) -> list[str]:
        command = [str(self.bin_dir / tool), *args]
        if self.as_root:
            command = ["runuser", "-u", SERVER_USER, "--", *command]
        return command

    def _run(self, tool: str, *args: str) -> None:
        result = subprocess.run(self._command(tool, *args), capture_output=True, text=True,
                                timeout=START_TIMEOUT_S, cwd=self.root)
        if result.returncode != 0:
            raise PostgresUnavailableError(f"{tool} failed: {result.stderr.strip()[-500:]}")

    def start(self) -> None:
        options = (f"-h 127.0.0.1 -p {self.port} -k {self.root} -F "
                   "-c max_connections=100 -c shared_buffers=16MB")
        self._run("pg_ctl", "-D", str(self.data), "-o", options, "-l",
                  str(self.root / "server.log"), "-w", "-t", str(START_TIMEOUT_S), "start")

    def stop(self, mode: str = "fast") -> None:
        """Stop the server (``immediate`` is a crash: no checkpoint)."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def create_database(self) -> str:
        """A fresh empty database; returns its SQLAlchemy URL."""
        import psycopg

        name = f"t_{uuid.uuid4().hex[:16]}"
        with psycopg.connect(f"host=127.0.0.1 port={self.port} user={SUPERUSER} "
                             "dbname=postgres", autocommit=True) as connection:
            connection.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def cleanup(self) -> None:
        with contextlib.suppress(PostgresUnavailableError, subprocess.TimeoutExpired):
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)
