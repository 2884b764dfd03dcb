"""Shared fixtures of the operations tests: the repository root and its helper scripts.

The helpers (``tests/ops/_dockerfile.py``, ``docker/pin_constraints.py``) are not
importable packages under pytest's importlib mode, so they are loaded from their
files once per session.
"""

from __future__ import annotations

import asyncio
import importlib.util
import sys
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]


def load_module(name: str, path: Path) -> ModuleType:
    """Import ``path`` as module ``name`` (registered, so dataclasses resolve their types)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def dockerfile_tools() -> ModuleType:
    return load_module("ops_dockerfile", Path(__file__).with_name("_dockerfile.py"))


@pytest.fixture(scope="session")
def pin_constraints() -> ModuleType:
    return load_module("ops_pin_constraints", REPO_ROOT / "docker" / "pin_constraints.py")


@pytest.fixture(scope="session")
def load_benchmark() -> ModuleType:
    return load_module("ops_load_benchmark", REPO_ROOT / "benchmarks" / "load.py")


def _asgi_responses(app, requests: Iterable[tuple[str, str, dict]]) -> list:
    """``httpx.Response`` of each ``(method, path, httpx kwargs)``, through the app with
    its lifespan run (startup once, then every request, then shutdown)."""
    import httpx

    async def fetch() -> list:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://ops") as client:
                return [await client.request(m, path, **kw) for m, path, kw in requests]

    return asyncio.run(fetch())


def _asgi_statuses(app, paths: Iterable[str]) -> dict[str, int]:
    paths = list(paths)
    responses = _asgi_responses(app, [("GET", path, {}) for path in paths])
    return {path: response.status_code for path, response in zip(paths, responses, strict=True)}


@pytest.fixture(scope="session")
def asgi_statuses():
    """``asgi_statuses(app, paths)``: status of ``GET path`` through the app, lifespan run."""
    return _asgi_statuses


@pytest.fixture(scope="session")
def asgi_responses():
    """``asgi_responses(app, [(method, path, kwargs), ...])``: responses through the app."""
    return _asgi_responses
