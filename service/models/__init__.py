"""Model bundles shipped with the service.

``default/`` holds the bundled default model (``model.onnx``, ``manifest.json``,
``MODEL_CARD.md``), exported by ``suction-grasp export`` from a checkpoint trained by
this project's pipeline on its own synthetic scenes; docs/MODELS.md says how it was
made and how to replace it.
"""

from __future__ import annotations

from pathlib import Path

#: Directory of the bundled default model.
BUNDLED_MODEL_DIR = Path(__file__).resolve().parent / "default"
_MANIFEST_FILE = "manifest.json"


def bundled_model_dir() -> Path | None:
    """The bundled default model's directory, or None when this installation has none."""
    return BUNDLED_MODEL_DIR if (BUNDLED_MODEL_DIR / _MANIFEST_FILE).is_file() else None
