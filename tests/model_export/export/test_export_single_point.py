"""The single-point scorer's export: parity, manifest, and the service's verification."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.config import TrainConfig  # noqa: E402
from model_export.export_single_point import NUM_QUERIES, export_single_point  # noqa: E402
from model_export.nets.grasp_net import GraspTrainModule  # noqa: E402
from service.inference.manifest import IntegrityError  # noqa: E402
from service.inference.single_point import load_single_point  # noqa: E402

# torch's dynamo exporter pickles pytree specs through a deprecated isinstance check.
pytestmark = pytest.mark.filterwarnings(
    r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning"
)

TINY_CONFIG = Path(__file__).resolve().parents[3] / "configs" / "tiny.yaml"


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    cfg = TrainConfig.model_validate(__import__("yaml").safe_load(TINY_CONFIG.read_text()))
    torch.manual_seed(0)
    module = GraspTrainModule(cfg).eval()
    run = tmp_path_factory.mktemp("run")
    torch.save({"config": cfg.to_dict(), "model": module.state_dict(), "step": 40,
                "metrics": {"val.single_point_f1": 0.5}}, run / "best.pt")
    out = tmp_path_factory.mktemp("bundle") / "single_point"
    export_single_point(run / "best.pt", out, None)
    return out


def test_export_writes_a_bundle_the_service_verifies(bundle) -> None:
    model = load_single_point(bundle)
    manifest = model.manifest
    assert manifest.parity.max_abs_score_diff <= manifest.parity.tolerance
    assert manifest.parity.source == "synthetic"
    assert manifest.num_queries == NUM_QUERIES and manifest.metrics == {"f1": 0.5}
    assert [s.name for s in manifest.inputs] == ["points", "normals", "candidates"]
    n = manifest.num_points + NUM_QUERIES
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(1, n, 3)).astype(np.float32)
    (scores,) = model.session.run(["scores"], {
        "points": rng.uniform(-0.1, 0.1, (1, n, 3)).astype(np.float32),
        "normals": normals / np.linalg.norm(normals, axis=-1, keepdims=True),
        "candidates": (manifest.num_points + np.arange(NUM_QUERIES))[None]})
    assert scores.shape == (1, NUM_QUERIES) and np.all((scores >= 0) & (scores <= 1))


def test_a_tampered_scorer_is_refused(bundle, tmp_path) -> None:
    copy = tmp_path / "single_point"
    copy.mkdir()
    for name in ("manifest.json", "MODEL_CARD.md"):
        (copy / name).write_bytes((bundle / name).read_bytes())
    data = bytearray((bundle / "model.onnx").read_bytes())
    data[-1] ^= 0xFF
    (copy / "model.onnx").write_bytes(bytes(data))
    with pytest.raises(IntegrityError):
        load_single_point(copy)
