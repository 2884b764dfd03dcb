import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.config import TrainConfig, load_config
from model_export.train import spawn_local, train
from model_export.train_data import stream_indices


def _log(out_dir, kind="train"):
    lines = (Path(out_dir) / "log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_config_round_trips_through_dict_yaml_and_json(tiny_run, tmp_path):
    cfg = tiny_run()
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    cfg.save(tmp_path / "c.yaml")
    cfg.save(tmp_path / "c.json")
    assert load_config(tmp_path / "c.yaml") == cfg == load_config(tmp_path / "c.json")


def test_config_rejects_unknown_keys(tiny_run):
    with pytest.raises(ValueError, match="extra"):
        TrainConfig.from_dict({**tiny_run().to_dict(), "learning_rate": 1.0})


def test_stream_indices_cover_each_epoch_once_across_ranks():
    n, batch, world = 10, 2, 2
    seen = [i for step in range(5) for rank in range(world)
            for i in stream_indices(step, rank, world, batch, n, seed=3)]
    assert sorted(seen[:n]) == list(range(n))
    assert sorted(seen[n:]) == list(range(n)) and seen[:n] != seen[n:]


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["selection", "chamfer", "none"])
def test_tiny_training_loss_falls(sampler, tiny_run):
    # Four fixed scenes without augmentation at a constant rate: the net must fit them.
    cfg = tiny_run(sampler, sampler=sampler, steps=60, log_every=1, eval_every=60,
                   checkpoint_every=60, **{"data.procedural_train_scenes": 4,
                                           "data.augment_rotate_z": False,
                                           "optim.min_lr_ratio": 1.0})
    result = train(cfg)
    losses = [r["loss"] for r in _log(cfg.output_dir)]
    assert len(losses) == 60
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    out = Path(cfg.output_dir)
    for name in ("config.yaml", "last.pt", "loss.png", "precision_recall_val.png"):
        assert (out / name).is_file(), name
    assert load_config(out / "config.yaml") == cfg
    assert result.val_metrics and "classifier_f1" in result.val_metrics


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tiny_run):
    full = tiny_run("full", steps=8, checkpoint_every=4, eval_every=100, log_every=100)
    train(full)
    first = tiny_run("split", steps=8, checkpoint_every=4, eval_every=100, log_every=100)
    # Interrupted after 3 steps (between periodic checkpoints), then resumed.
    stopped = train(first, stop_at_step=3)
    assert stopped.step == 3
    resumed = train(first, resume="auto")
    assert resumed.step == 8
    a = torch.load(Path(full.output_dir) / "last.pt", weights_only=False)
    b = torch.load(Path(first.output_dir) / "last.pt", weights_only=False)
    assert a["step"] == b["step"] == 8
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]


def test_checkpoint_carries_what_export_reads(tiny_run):
    cfg = tiny_run(steps=2, checkpoint_every=2, eval_every=2)
    train(cfg)
    ckpt = torch.load(Path(cfg.output_dir) / "last.pt", weights_only=False)
    assert TrainConfig.from_dict(ckpt["config"]) == cfg
    assert {"model", "optimizer", "scheduler", "rng", "step", "quality_threshold",
            "wall_time_s", "metrics"} <= set(ckpt)
    assert any(k.startswith("net.backbone.") for k in ckpt["model"])


def test_freeze_needs_a_checkpoint_to_start_from(tiny_run):
    with pytest.raises(ValueError, match="init_from"):
        tiny_run(freeze=["backbone"])


def test_sampler_trains_on_a_frozen_backbone_and_classifier(tiny_run):
    # A classifier-only run, then a selection sampler trained on top of it with both
    # parts frozen: they (batch-norm statistics included) end exactly as they started,
    # the sampler moves.
    base = tiny_run("base", sampler="none", steps=4, checkpoint_every=4, eval_every=100)
    train(base)
    start = Path(base.output_dir) / "last.pt"
    cfg = tiny_run("sampler", init_from=str(start), freeze=["backbone", "classifier"],
                   steps=4, checkpoint_every=2, eval_every=2, best_metric="sampler_coverage",
                   **{"loss.sample_spread_weight": 1.0})
    result = train(cfg)
    assert "sample_spread" in result.train_terms
    best = torch.load(Path(cfg.output_dir) / "best.pt", weights_only=False)
    assert best["best_value"] == best["metrics"]["sampler_coverage"]
    before = torch.load(start, weights_only=False)["model"]
    after = torch.load(Path(cfg.output_dir) / "last.pt", weights_only=False)["model"]
    frozen = [k for k in before if k.startswith(("net.backbone.", "net.classifier."))]
    assert frozen and any("running_mean" in k for k in frozen)
    for key in frozen:
        assert torch.equal(before[key], after[key]), key
    # Between its two periodic checkpoints the sampler's weights moved.
    midway = torch.load(Path(cfg.output_dir) / "step_000002.pt", weights_only=False)["model"]
    sampler = [k for k in after if k.startswith("net.sampler.") and after[k].is_floating_point()]
    assert sampler and any(not torch.equal(after[k], midway[k]) for k in sampler)


def test_centre_of_mass_head_learns_and_stays_out_of_the_exported_net(tiny_run):
    cfg = tiny_run("com", steps=40, log_every=1, eval_every=100, checkpoint_every=40,
                   **{"loss.com_offset_weight": 1.0, "data.procedural_train_scenes": 4,
                      "data.augment_rotate_z": False, "optim.min_lr_ratio": 1.0})
    train(cfg)
    terms = [r["com_offset"] for r in _log(cfg.output_dir)]
    assert len(terms) == 40 and np.mean(terms[-8:]) < 0.7 * np.mean(terms[:8])
    state = torch.load(Path(cfg.output_dir) / "last.pt", weights_only=False)["model"]
    assert any(k.startswith("com_head.") for k in state)
    assert not any(k.startswith("net.") and "com" in k for k in state)


def test_centre_of_mass_term_needs_scenes_that_record_their_centres(tiny_cfg_module):
    from model_export.losses import total_loss
    from model_export.train_data import collate, procedural_box_scene

    cfg, module = tiny_cfg_module
    batch = collate([procedural_box_scene(cfg.backbone.num_points, 0, 0)], 0.5)
    outputs = module(batch.points, batch.normals)
    loss, terms = total_loss(outputs, batch.quality, batch.labels, cfg, None,
                             batch.com_offset, batch.com_mask)
    assert "com_offset" in terms and torch.isfinite(loss)
    with pytest.raises(ValueError, match="centres of mass"):
        total_loss(outputs, batch.quality, batch.labels, cfg)


@pytest.fixture
def tiny_cfg_module(tiny_run):
    from model_export.nets.grasp_net import GraspTrainModule

    cfg = tiny_run("m", sampler="none", **{"loss.com_offset_weight": 1.0})
    return cfg, GraspTrainModule(cfg).train()


def test_an_unknown_best_metric_fails_at_the_first_validation(tiny_run):
    cfg = tiny_run("typo", steps=2, eval_every=2, best_metric="classifier_avg_precision")
    with pytest.raises(ValueError, match="classifier_average_precision"):
        train(cfg)


def test_init_from_refuses_a_checkpoint_without_the_frozen_part(tiny_run):
    base = tiny_run("base", steps=2, checkpoint_every=2, eval_every=100)
    train(base)
    wide = {"classifier.hidden_widths": [24, 8]}  # the checkpoint's classifier is [16, 8]
    cfg = tiny_run("other", init_from=str(Path(base.output_dir) / "last.pt"),
                   freeze=["classifier"], steps=2, **wide)
    with pytest.raises(ValueError, match="frozen part 'classifier'"):
        train(cfg)


@pytest.mark.slow
def test_two_process_ddp_training_runs_and_replicas_agree(tiny_run):
    # train() all-reduces the final weights and raises if the two ranks differ.
    cfg = tiny_run("ddp", steps=6, checkpoint_every=6, eval_every=6, log_every=3)
    spawn_local(cfg, world_size=2)
    ckpt = torch.load(Path(cfg.output_dir) / "last.pt", weights_only=False)
    assert ckpt["step"] == 6 and ckpt["scenes_seen"] == 6 * cfg.batch_size * 2
    assert [r["step"] for r in _log(cfg.output_dir)] == [3, 6]
