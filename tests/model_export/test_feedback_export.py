"""``suction-grasp feedback export``: frames recorded by the real app, tries reported
through the SDK, exported in the shard format and fine-tuned on beside synthetic scenes."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from starlette.exceptions import StarletteDeprecationWarning

with warnings.catch_warnings():
    # Starlette 1.0 deprecates its TestClient over plain httpx (it wants httpx2) at
    # import time; the client still works (as in tests/service/api/conftest.py).
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

from clients import GraspClient
from clients import cli as suction_cli
from model_export.config import load_config
from model_export.dataset.generate import SynthConfig
from model_export.dataset.loader import ShardDataset
from model_export.dataset.writer import run_synth
from model_export.losses import classification_loss, quality_loss
from model_export.scenes.cell import SyntheticCell, judge
from model_export.train import train
from model_export.train_data import collate, extra_repeats, open_source
from service.api.app import create_app
from service.geometry.preprocess import PreprocessParams
from service.inference.manifest import read_manifest
from service.models import bundled_model_dir
from service.settings import Settings

pytestmark = pytest.mark.slow

IMAGE_WIDTH = 320
FRAMES = 4


@pytest.fixture(scope="module")
def bundle():
    directory = bundled_model_dir()
    if directory is None:
        pytest.skip("this installation has no bundled model")
    return directory, read_manifest(directory)


@pytest.fixture(scope="module")
def synth_config(bundle):
    _, manifest = bundle
    return SynthConfig(seed=11, num_scenes=10, kind="single", num_points=manifest.num_points,
                       preprocess=PreprocessParams.from_dict(manifest.preprocess),
                       image_width=IMAGE_WIDTH)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, bundle, synth_config):
    """A data dir the real app wrote with RECORD_FRAMES=all: FRAMES answers, each with
    its first two grasps reported as the true meshes judge them, plus one answer nobody
    reported on."""
    data_dir = tmp_path_factory.mktemp("service-data")
    settings = Settings(data_dir=data_dir, record_frames="all", model_dir=bundle[0])
    cell = SyntheticCell(synth_config)
    reported = []
    with TestClient(create_app(settings)) as http:
        # The SDK over the app's own ASGI transport: no socket, the real routes.
        client = GraspClient("http://testserver", transport=http._transport)
        for index in range(FRAMES + 1):
            frame = cell.frame(index)
            result = client.predict(frame.depth_mm, intrinsics=frame.intrinsics,
                                    camera_to_base=frame.T_base_cam, top_k=3,
                                    workspace=frame.workspace)
            if index == FRAMES or not result.grasps:
                continue
            success = judge(frame, result.grasps[:2], result.frame)
            for grasp, ok in zip(result.grasps[:2], success, strict=True):
                client.report(result, grasp.rank, success=bool(ok))
                reported.append((result.request_id, grasp.rank, bool(ok)))
    assert reported, "the model returned no grasp on any frame"
    return data_dir, reported


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    data_dir, reported = recorded
    out = tmp_path_factory.mktemp("feedback-set") / "set"
    assert suction_cli.main(["feedback", "export", "--out", str(out),
                             "--data-dir", str(data_dir)]) == 0
    return out, reported


def test_export_writes_one_scene_per_reported_frame_with_the_models_preprocessing(
        exported, bundle):
    out, reported = exported
    _, manifest = bundle
    card = json.loads((out / "dataset.json").read_text())
    frames = {request_id for request_id, _, _ in reported}
    assert card["splits"]["train"]["num_scenes"] == len(frames)
    assert card["complete"] and card["kind"] == "feedback"
    assert card["num_points"] == manifest.num_points
    assert card["preprocess"] == PreprocessParams.from_dict(manifest.preprocess).to_dict()
    scenes = ShardDataset(out, "train")
    assert {s.meta["request_id"] for s in (scenes[i] for i in range(len(scenes)))} == frames


def test_export_labels_points_near_each_try_by_its_outcome_and_masks_the_rest(exported):
    out, reported = exported
    outcome = {(rid, rank): ok for rid, rank, ok in reported}
    scenes = ShardDataset(out, "train")
    for i in range(len(scenes)):
        scene = scenes[i]
        labelled = scene.label_weight > 0
        assert 0 < labelled.sum() < len(labelled)  # only points near the tries
        assert np.all(scene.quality[~labelled] == 0)
        for attempt in scene.meta["tries"]:
            ok = outcome[(scene.meta["request_id"], attempt["rank"])]
            assert attempt["outcome"] == ("success" if ok else "failure")
            if attempt["labelled_points"]:
                contact = np.asarray(attempt["position_base_m"])
                d = np.linalg.norm(scene.points_base_m - contact, axis=1)
                nearest = int(np.argmin(d))
                assert labelled[nearest]
                assert scene.quality[nearest] == (1.0 if ok else 0.0)


def test_export_refuses_a_folder_that_is_not_empty(recorded, tmp_path, capsys):
    (tmp_path / "old.txt").write_text("x")
    assert suction_cli.main(["feedback", "export", "--out", str(tmp_path),
                             "--data-dir", str(recorded[0])]) != 0
    assert "not empty" in capsys.readouterr().err


def test_unlabelled_points_do_not_move_the_per_point_losses():
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 16, 2, generator=generator)
    labels = torch.rand(2, 16, generator=generator) > 0.5
    quality = labels.float()
    weight = torch.zeros(2, 16)
    weight[:, :5] = 1.0
    other = logits.clone()
    other[:, 5:] = torch.randn(2, 11, 2, generator=generator) * 10
    flipped = labels.clone()
    flipped[:, 5:] = ~flipped[:, 5:]
    for fn in (lambda lg, lb: classification_loss(lg, lb, 4.0, weight),
               lambda lg, lb: quality_loss(lg, lb.float(), weight)):
        assert torch.allclose(fn(logits, labels), fn(other, flipped))
    ones = torch.ones(2, 16)
    assert torch.allclose(classification_loss(logits, labels, 4.0, ones),
                          classification_loss(logits, labels, 4.0))
    assert torch.allclose(quality_loss(logits, quality, ones), quality_loss(logits, quality))


def test_extra_roots_are_repeated_to_their_share_of_the_stream():
    assert extra_repeats([1000, 10], 0.25) == [1, 33]
    assert extra_repeats([1000, 10], None or 0.0) == [1, 1]
    assert extra_repeats([10, 1000], 0.5) == [1, 1]


def test_a_tiny_fine_tune_on_feedback_mixed_with_synthetic_scenes(exported, synth_config,
                                                                   tmp_path):
    out, _ = exported
    synth = tmp_path / "synth"
    # Full-size images: a test-sized one leaves too few points for 1024 on some scenes.
    run_synth(replace(synth_config, image_width=None), synth, mesh_dir=None, progress=False)
    cfg = load_config("configs/finetune_feedback.yaml", {
        "init_from": None, "steps": 3, "batch_size": 2, "eval_every": 3,
        "checkpoint_every": 3, "log_every": 1, "progress_bar": False,
        "output_dir": str(tmp_path / "run"), "data.root": str(synth),
        "data.extra_roots": [str(out)], "data.max_val_scenes": 2,
        "data.val_split": "train"})
    source = open_source(cfg, "train")
    assert len(source) > len(ShardDataset(synth, "train"))  # the feedback scenes, repeated
    batch = collate([source[i] for i in range(len(source))], 0.5)
    assert batch.weight is not None and bool((batch.weight == 0).any())
    result = train(cfg)
    assert result.step == 3 and result.last_checkpoint is not None
    assert all(np.isfinite(v) for v in result.train_terms.values())
