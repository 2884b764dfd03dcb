"""The object-context input end to end: the data engine stores it, training batches
rotate it with the points, a network trained with it exports to ONNX with a third input
that the manifest declares, and the learned policy feeds it when serving; a bundle
without it (the bundled default) still serves as before."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.dataset import ShardDataset
from model_export.dataset.generate import SynthConfig
from model_export.dataset.writer import run_synth
from model_export.export import export_checkpoint
from model_export.train import train
from model_export.train_data import collate, open_source
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import preprocess
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.inference.manifest import INPUT_NAMES, INPUT_NAMES_WITH_CONTEXT, load_bundle
from service.policies.analytic import AnalyticPolicy
from service.policies.learned import LearnedPolicy
from service.predictor import Predictor
from service.scene import build_scene
from service.scene.context import CONTEXT_CHANNELS, object_context
from service.types import PredictParams

NUM_POINTS = 256
SYNTH = SynthConfig(seed=5, num_scenes=6, kind="mixed", num_points=NUM_POINTS,
                    scenes_per_shard=3, image_width=160)
DEFAULT_BUNDLE = Path(__file__).resolve().parents[3] / "service" / "models" / "default"
INTRINSICS = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ctx") / "data"
    from service.geometry.preprocess import PreprocessParams

    run_synth(replace(SYNTH, preprocess=PreprocessParams(num_points=NUM_POINTS)), out,
              mesh_dir=None, progress=False)
    return out


def test_shards_carry_the_context_of_their_input_points(shards):
    data = ShardDataset(shards, "train")
    assert data.card["context_version"] == 1
    assert len(data) > 0
    for record in data:
        context = record.context
        assert context is not None and context.shape == (NUM_POINTS, CONTEXT_CHANNELS)
        assert context.dtype == np.float32
        on = context[:, 7] == 1.0
        assert on.any() and record.meta["context_version"] == 1
        np.testing.assert_array_equal(context[~on], 0.0)
        # point + offset is the estimated centre of mass of the point's instance: one
        # position per instance of the scene model, never more than it found.
        centres = np.round(record.points_base_m[on] + context[on, :3], 4)
        assert len(np.unique(centres, axis=0)) <= record.meta["scene_model_instances"]


def test_context_recomputed_from_the_stored_frame_matches(shards):
    """The stored context is ``object_context`` of the service's scene model on the
    same cloud: preprocess the stored depth image again and compare."""
    data = ShardDataset(shards, "train")
    record = data[0]
    from service.geometry.preprocess import PreprocessParams

    params = PreprocessParams.from_dict(data.card["preprocess"])
    K = record.K
    h, w = record.depth_mm.shape
    intr = CameraIntrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=w, height=h)
    cloud = preprocess(record.depth_mm.astype(np.float32) * np.float32(0.001), intr,
                       record.T_base_cam, params,
                       workspace=tuple(np.asarray(b) for b in record.meta["workspace_base_m"]))
    # The stored points are rows of that cloud.
    key = {tuple(p): i for i, p in enumerate(np.round(cloud.points_base_m, 6))}
    rows = np.array([key[tuple(p)] for p in np.round(record.points_base_m, 6)])
    again = object_context(cloud.points_cam_m, rows, build_scene(cloud),
                           record.T_base_cam[:3, :3])
    np.testing.assert_allclose(again, record.context, atol=1e-5)


def test_datasets_without_context_still_load(tmp_path):
    from service.geometry.preprocess import PreprocessParams

    cfg = replace(SYNTH, num_scenes=1, context=False,
                  preprocess=PreprocessParams(num_points=NUM_POINTS))
    run_synth(cfg, tmp_path / "old", mesh_dir=None, progress=False)
    record = ShardDataset(tmp_path / "old", "train")[0]
    assert record.context is None
    assert collate([record], 0.5).context is None


def test_training_batches_rotate_the_offsets_with_the_points(shards, tiny_run):
    cfg = tiny_run(**{"data.kind": "shards", "data.root": str(shards)})
    source = open_source(cfg, "train")
    scenes = [source[i] for i in range(len(source))]
    plain = collate(scenes, 0.5)
    turned = collate(scenes, 0.5, np.random.default_rng(3), cfg.data)
    assert plain.context is not None and turned.context is not None
    for b in range(len(scenes)):
        p0, c0 = plain.points[b].numpy(), plain.context[b].numpy()
        p1, c1 = turned.points[b].numpy(), turned.context[b].numpy()
        centre = p0.mean(axis=0)
        # The rotation about z that took the points: from their centred coordinates.
        R, *_ = np.linalg.lstsq(p0 - centre, p1 - centre, rcond=None)
        R = R.T
        assert abs(np.linalg.det(R) - 1) < 1e-3 and abs(R[2, 2] - 1) < 1e-4
        assert not np.allclose(R, np.eye(3), atol=1e-3)
        np.testing.assert_allclose(c1[:, :3], c0[:, :3] @ R.T, atol=1e-5)
        np.testing.assert_allclose(c1[:, 3:], c0[:, 3:], atol=1e-6)
        # Each point still points at its (rotated) centre of mass.
        np.testing.assert_allclose(p1 + c1[:, :3], (p0 + c0[:, :3] - centre) @ R.T + centre,
                                   atol=1e-5)


def test_a_context_network_needs_context_in_its_data(tmp_path, tiny_run):
    from service.geometry.preprocess import PreprocessParams

    root = tmp_path / "old"
    run_synth(replace(SYNTH, num_scenes=4, context=False,
                      preprocess=PreprocessParams(num_points=NUM_POINTS)), root,
              mesh_dir=None, progress=False)
    cfg = tiny_run(steps=1, **{"data.kind": "shards", "data.root": str(root),
                               "data.val_split": "train", "backbone.context_features": True})
    with pytest.raises(ValueError, match="context"):
        train(cfg)


@pytest.fixture(scope="module")
def context_bundle(tmp_path_factory):
    """A tiny network trained with context on procedural boxes, exported."""
    from model_export.config import load_config

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("ctxrun")
    tiny = Path(__file__).resolve().parents[3] / "configs" / "tiny.yaml"
    cfg = load_config(tiny, {"output_dir": str(root / "run"), "progress_bar": False,
                             "num_threads": 1, "steps": 6, "eval_every": 6,
                             "checkpoint_every": 6, "backbone.context_features": True})
    result = train(cfg)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"`isinstance\(treespec, LeafSpec\)`", FutureWarning)
        export_checkpoint(result.last_checkpoint, root / "bundle", parity_scenes=3)
    return root / "bundle"


def test_context_network_exports_with_a_third_input(context_bundle):
    bundle = load_bundle(context_bundle)
    manifest = bundle.manifest
    assert tuple(s.name for s in manifest.inputs) == INPUT_NAMES_WITH_CONTEXT
    assert manifest.inputs[2].shape == [1, NUM_POINTS, CONTEXT_CHANNELS]
    assert manifest.takes_context and manifest.context["channels"] == CONTEXT_CHANNELS
    assert manifest.parity.sample_indices_equal
    assert manifest.training_config["backbone"]["context_features"] is True
    with pytest.raises(ValueError, match="context"):
        bundle.session.run(np.zeros((NUM_POINTS, 3), np.float32),
                           np.zeros((NUM_POINTS, 3), np.float32))
    assert "object context" in (context_bundle / "MODEL_CARD.md").read_text()


def _frame():
    T_base_cam = look_at(np.array((0.05, -0.35, 0.6)), np.zeros(3))
    return render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam), T_base_cam


def test_learned_policy_feeds_the_context_and_serves_end_to_end(context_bundle):
    policy = LearnedPolicy(load_bundle(context_bundle))
    assert policy.takes_context
    depth_m, T_base_cam = _frame()
    cloud = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    scene = build_scene(cloud)
    got = policy.candidates(cloud, scene=scene)
    # What the policy gave the graph: the same rows with their context.
    rows = policy._input_rows(cloud, scene)
    normals = (policy._input_normals_cam(cloud, rows, scene)
               @ T_base_cam[:3, :3].T.astype(np.float32))
    context = object_context(cloud.points_cam_m, rows, scene, T_base_cam[:3, :3])
    assert context[:, 7].mean() > 0.9  # the input is drawn from the object instances
    want = policy.bundle.session.run(cloud.points_base_m[rows], normals, context)
    # The policy's best candidate is the best of the sampler's picks and of every input
    # point's classifier score.
    scores = np.concatenate([want.sample_scores, want.point_scores])
    best = np.concatenate([rows[want.sample_indices], rows])[np.argmax(scores)]
    assert got.indices[0] == best or got.scores[0] == pytest.approx(scores.max(), abs=1e-5)
    # Zeroed context changes the answer: the graph really reads it.
    blind = policy.bundle.session.run(cloud.points_base_m[rows], normals, np.zeros_like(context))
    assert not np.allclose(blind.point_scores, want.point_scores)

    predictor = Predictor({"learned": policy, "analytic": AnalyticPolicy()}, "learned")
    for T in (T_base_cam, np.eye(4)):  # with extrinsics, and in the camera frame
        prediction = predictor.predict(depth_m, INTRINSICS, T, PredictParams(top_k=5))
        assert 0 < len(prediction.grasps) <= 5
        assert all(0.0 <= g.score <= 1.0 for g in prediction.grasps)


def test_the_bundled_model_without_context_still_serves():
    bundle = load_bundle(DEFAULT_BUNDLE)
    assert tuple(s.name for s in bundle.manifest.inputs) in (INPUT_NAMES,
                                                              INPUT_NAMES_WITH_CONTEXT)
    policy = LearnedPolicy(bundle)
    depth_m, T_base_cam = _frame()
    predictor = Predictor({"learned": policy}, "learned")
    prediction = predictor.predict(depth_m, INTRINSICS, T_base_cam, PredictParams(top_k=3))
    assert len(prediction.grasps) > 0
    if not bundle.manifest.takes_context:
        assert policy.takes_context is False
        with pytest.raises(ValueError, match="no context"):
            bundle.session.run(np.zeros((bundle.manifest.num_points, 3), np.float32),
                               np.zeros((bundle.manifest.num_points, 3), np.float32),
                               np.zeros((bundle.manifest.num_points, 8), np.float32))


def test_a_context_network_still_runs_beside_the_rest_of_the_scene(context_bundle):
    policy = LearnedPolicy(load_bundle(context_bundle))
    depth_m, T_base_cam = _frame()
    cloud = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    scene = build_scene(cloud)
    seen: list[tuple[bool, bool]] = []
    run = policy.bundle.session.run

    def spy(*args):
        # When the network starts: the centres are there, the rest is not built yet.
        seen.append(("centres" in scene.__dict__, "_objects" in scene.__dict__))
        return run(*args)

    policy.bundle.session.run = spy
    try:
        got = policy.candidates(cloud, scene=scene)
    finally:
        policy.bundle.session.run = run
    assert seen == [(True, False)] and "_objects" in scene.__dict__
    # The same candidates as with the scene completed before the network.
    want = policy.candidates(cloud, scene=build_scene(cloud).complete())
    np.testing.assert_array_equal(got.indices, want.indices)
    np.testing.assert_array_equal(got.scores, want.scores)
