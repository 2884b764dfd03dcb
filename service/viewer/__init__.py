"""The viewer: a static page (HTML, JS, CSS; no build step) the service serves at
``GET /viewer``, and the bundled example frames it offers."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def static_dir() -> Path:
    """The directory of the viewer's static files."""
    return Path(str(resources.files(__package__) / "static"))
