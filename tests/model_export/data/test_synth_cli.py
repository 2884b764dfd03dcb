"""The ``synth`` command: arguments, outputs, previews, merge, registration."""

from __future__ import annotations

import argparse
import json

import pytest

from model_export import synth_cli
from model_export.dataset import ShardDataset

ARGS = ["--scenes", "2", "--seed", "3", "--image-width", "160", "--points", "128",
        "--no-progress"]


def test_synth_writes_a_loadable_dataset_with_previews(tmp_path, capsys):
    out = tmp_path / "data"
    rc = synth_cli.main(["--out", str(out), *ARGS, "--preview", "--meshes",
                         str(tmp_path / "no-meshes")])
    assert rc == 0
    card = json.loads((out / "dataset.json").read_text())
    assert card["num_points"] == 128 and card["seed"] == 3 and card["complete"]
    assert len(ShardDataset(out, "train")) == 2
    pngs = sorted((out / "preview").glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 1000 for p in pngs)
    assert "train: 2 scenes" in capsys.readouterr().out


def test_merge_rebuilds_a_deleted_card(tmp_path):
    out = tmp_path / "data"
    assert synth_cli.main(["--out", str(out), *ARGS, "--kind", "single"]) == 0
    (out / "dataset.json").unlink()
    assert synth_cli.main(["--merge", str(out)]) == 0
    card = json.loads((out / "dataset.json").read_text())
    assert card["kind"] == "single" and card["splits"]["train"]["num_scenes"] == 2


def test_bad_shard_argument_is_rejected():
    with pytest.raises(SystemExit):
        synth_cli.main(["--out", "x", "--shard", "2/2"])


def test_register_adds_the_synth_subcommand():
    parser = argparse.ArgumentParser(prog="suction-grasp")
    sub = parser.add_subparsers()
    synth_cli.register(sub)
    args = parser.parse_args(["synth", "--out", "d", "--shard", "1/4", "--kind", "clutter"])
    assert args.func is synth_cli.run
    assert args.shard == (1, 4) and args.kind == "clutter"
