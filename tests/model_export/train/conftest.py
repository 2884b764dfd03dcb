"""The tiny training config (``configs/tiny.yaml``), pointed at a temporary directory."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from model_export.config import TrainConfig, load_config

TINY_CONFIG = Path(__file__).resolve().parents[3] / "configs" / "tiny.yaml"


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def tiny_run(tmp_path):
    """Factory: the tiny config writing under tmp_path, no progress bar."""

    def make(run_dir: str = "run", **overrides) -> TrainConfig:
        base = {"output_dir": str(tmp_path / run_dir), "progress_bar": False, "num_threads": 1}
        return load_config(TINY_CONFIG, {**base, **overrides})

    return make
