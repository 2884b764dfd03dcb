"""Suite-wide set-up: a private data directory for every app the tests build.

Apps built with default settings record their answers in ``SUCTION_GRASP_DATA_DIR``
(an embedded SQLite database); without this the suite would write one into the
working directory. Tests that need their own directory pass ``Settings(data_dir=...)``.
"""

from __future__ import annotations

import os
import shutil
import tempfile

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
