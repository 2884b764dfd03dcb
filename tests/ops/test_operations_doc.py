"""docs/OPERATIONS.md documents every setting and the commands it tells operators to run."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path("docs/OPERATIONS.md")


@pytest.fixture(scope="module")
def doc(repo_root) -> str:
    return (repo_root / DOC).read_text(encoding="utf-8")


def test_every_setting_is_in_the_settings_table(doc):
    settings = pytest.importorskip("service.settings", reason="service extra not installed")
    documented = set(re.findall(r"^\| `([A-Z_]+)` \|", doc, flags=re.MULTILINE))
    expected = {name.upper() for name in settings.Settings.model_fields}
    assert expected - documented == set(), "settings missing from OPERATIONS.md"
    assert documented - expected == set(), "OPERATIONS.md documents settings that do not exist"


def test_build_command_names_the_dockerfile_and_the_repository_context(doc):
    assert "docker build -f docker/Dockerfile -t suction-grasp:0.1.0 ." in doc


def test_paths_the_doc_names_exist(repo_root, doc):
    for path in set(re.findall(r"`((?:docker|benchmarks|tests/ops|docs)/[\w./-]+)`", doc)):
        assert (repo_root / path).exists(), path
