"""Contract: the client SDK stays light; importing it pulls in no service dependencies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = ("fastapi", "starlette", "uvicorn", "onnxruntime", "open3d", "torch", "scipy",
             "pydantic_settings", "model_export")
CLIENT_MODULES = ("clients", "clients.cli", "clients.overlay", "clients.fallback",
                  "clients.intrinsics", "clients.extrinsics", "clients.table")


def _modules_after_import(code: str) -> set[str]:
    script = f"import json, sys\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    completed = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, check=True,
                               capture_output=True, text=True, timeout=60)
    return set(json.loads(completed.stdout.strip().splitlines()[-1]))


def test_import_clients_pulls_in_no_heavy_dependency():
    loaded = _modules_after_import("\n".join(f"import {m}" for m in CLIENT_MODULES))
    heavy = sorted(m for m in loaded if m.split(".")[0] in FORBIDDEN)
    assert heavy == []
    # Only the wire schemas of the service package are imported.
    assert sorted(m for m in loaded if m.startswith("service")) == ["service", "service.schemas"]
    assert "clients.cli" in loaded  # the check really imported the SDK


def test_the_cli_builds_its_parser_without_heavy_dependencies():
    loaded = _modules_after_import(
        "from clients.cli import build_parser\nbuild_parser(load_plugins=False)")
    assert not any(m.split(".")[0] in FORBIDDEN for m in loaded)
