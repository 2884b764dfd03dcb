"""Tiny network configs and clouds for the network tests: ``configs/tiny.yaml``."""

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
def tiny_cfg():
    """Factory: the tiny config with a given sampler and dotted-key overrides."""

    def make(sampler: str = "selection", **overrides) -> TrainConfig:
        return load_config(TINY_CONFIG, {"sampler": sampler, **overrides})

    return make


@pytest.fixture
def cloud():
    """Factory: points (B, N, 3) in a 0.3 m cube off the origin, unit normals (B, N, 3)."""

    def make(batch: int = 2, n: int = 256, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        points = torch.rand(batch, n, 3, generator=g) * 0.3 + torch.tensor([0.5, -0.2, 0.1])
        normals = torch.nn.functional.normalize(torch.randn(batch, n, 3, generator=g), dim=-1)
        return points, normals

    return make
