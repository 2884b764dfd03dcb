"""The feedback loop end to end, on a synthetic cell: serve, pick, report, export,
fine-tune, and the success rate before and after.

1. ``suction-grasp synth``: a small synthetic set with the bundled model's preprocessing.
2. ``suction-grasp serve`` on loopback with ``SUCTION_GRASP_RECORD_FRAMES=all`` and a
   temporary data directory serves the bundled model. A robot renders frames of its
   cell (objects of the synthetic set's test split), asks ``/v1/predict``, tries the
   grasps in the fallback order until one picks, as the labeller on the TRUE meshes
   judges them (``labels.grasps.judge_grasps``), and reports each try with
   ``client.report``.
3. ``suction-grasp feedback export`` writes those frames as a dataset;
   ``suction-grasp train --config configs/finetune_feedback.yaml --feedback-data`` fine-
   tunes the bundled model itself (``init_from`` the bundle directory: the network is
   rebuilt from its graph, ``model_export.import_bundle``) on it mixed with the
   synthetic set; the result is exported with ``suction-grasp export``.
4. A second server with both bundles answers held-out frames of the same cell (scenes
   the robot never reported on) with each model; the true meshes judge the first grasp
   and the first three.

    nice -n 5 .venv/bin/python benchmarks/feedback_loop.py [--frames 40 --test-frames 30]

Every step runs single-threaded (``OMP_NUM_THREADS=1``) under ``nice``. The defaults
finish in about ten minutes on two shared cores; ``--json`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from clients import GraspClient  # noqa: E402
from model_export.dataset.generate import SynthConfig  # noqa: E402
from model_export.dataset.splits import ObjectSplit  # noqa: E402
from model_export.objects.meshes import DEFAULT_MESH_DIR  # noqa: E402
from model_export.scenes.cell import SyntheticCell, judge  # noqa: E402
from service.geometry.preprocess import PreprocessParams  # noqa: E402
from service.inference.manifest import read_manifest  # noqa: E402
from service.models import bundled_model_dir  # noqa: E402

#: The robot tries at most this many grasps of an answer (the fallback order).
TRIES = 3
#: Seconds a server gets to become ready.
READY_TIMEOUT_S = 120.0
#: First scene index of the held-out frames (the reported ones start at 0).
HELD_OUT_START = 100_000
#: Objects of the cell: the synthetic set's test split, unseen in training.
CELL_SPLIT = "test"
#: The served model before and after the fine-tune (directory and, after, model name).
BASE = "bundled"
TUNED = "bundled-ft"


def _cli() -> list[str]:
    return [sys.executable, "-m", "clients.cli"]


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=str(REPO))
    return env


def _run(args: list[str], log: Path) -> None:
    start = time.perf_counter()
    with log.open("a") as out:
        out.write(f"$ {' '.join(args)}\n")
        out.flush()
        code = subprocess.call(["nice", "-n", "5", *args], stdout=out, stderr=subprocess.STDOUT,
                               cwd=REPO, env=_env())
    if code != 0:
        raise SystemExit(f"{args[2:4]} failed ({code}); see {log}")
    print(f"  {' '.join(args[2:4])}: {time.perf_counter() - start:.0f} s", flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``suction-grasp serve`` on loopback, stopped on exit."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = log.open("a")
        self._proc = subprocess.Popen(
            ["nice", "-n", "5", *_cli(), "serve", "--host", "127.0.0.1", "--port",
             str(self.port)], cwd=REPO, env={**_env(), **env}, stdout=self._log,
            stderr=subprocess.STDOUT)

    def __enter__(self) -> Server:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise SystemExit(f"the server exited ({self._proc.returncode})")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise SystemExit("the server did not become ready")

    def __exit__(self, *exc: Any) -> None:
        self._proc.terminate()
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        self._log.close()


def play(client: GraspClient, cell: SyntheticCell, indices: range, *, report: bool,
         model: str | None = None) -> dict[str, Any]:
    """Send each frame, try up to ``TRIES`` grasps in order until one picks (reporting
    each try when ``report``); success of the first grasp and within ``TRIES``."""
    first, any_of, frames, tries = [], [], 0, 0
    for index in indices:
        frame = cell.frame(index, CELL_SPLIT)
        options: dict[str, Any] = {"top_k": TRIES, "workspace": frame.workspace}
        if model is not None:
            options["model"] = model
        result = client.predict(frame.depth_mm, intrinsics=frame.intrinsics,
                                camera_to_base=frame.T_base_cam, **options)
        frames += 1
        grasps = result.grasps[:TRIES]
        success = judge(frame, grasps, result.frame) if grasps else np.zeros(0, bool)
        for grasp, ok in zip(grasps, success, strict=True):
            if report:
                client.report(result, grasp.rank, success=bool(ok), robot="synthetic-cell")
            tries += 1
            if ok:
                break
        first.append(bool(success[0]) if len(success) else False)
        any_of.append(bool(success.any()))
    return {"frames": frames, "tries": tries, "success_top1": float(np.mean(first)),
            f"success_any_of_{TRIES}": float(np.mean(any_of))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--synth-scenes", type=int, default=40,
                        help="synthetic scenes (8/1/1 train/val/test)")
    parser.add_argument("--frames", type=int, default=40, help="frames the robot reports on")
    parser.add_argument("--test-frames", type=int, default=30, help="held-out frames")
    parser.add_argument("--finetune-steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=4, help="fine-tune batch size")
    parser.add_argument("--kind", default="single", choices=["single", "clutter", "mixed"])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--workdir", type=Path, default=None,
                        help="keep everything here (default: a temporary folder, removed)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)

    bundled = bundled_model_dir()
    if bundled is None:
        raise SystemExit("no bundled model: its preprocessing defines the loop's")
    manifest = read_manifest(bundled)
    preprocess = PreprocessParams.from_dict(manifest.preprocess)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="feedback-loop-"))
    work.mkdir(parents=True, exist_ok=True)
    log = work / "loop.log"
    started = time.perf_counter()
    print(f"working in {work} (log: {log})", flush=True)
    try:
        synth = work / "synth"
        _run([*_cli(), "synth", "--out", str(synth), "--scenes", str(args.synth_scenes),
              "--seed", str(args.seed), "--kind", args.kind, "--points",
              str(manifest.num_points), "--pixel-stride", str(preprocess.pixel_stride),
              "--voxel", str(preprocess.voxel_size_m), "--outliers", preprocess.outlier_method,
              "--support-removal", str(preprocess.support_removal_m), "--no-progress"], log)

        models = work / "models"
        shutil.copytree(bundled, models / BASE)

        # The cell's objects: the synthetic set's own split (split.json), its test part.
        cell = SyntheticCell(SynthConfig(seed=args.seed + 1, kind=args.kind,
                                         num_points=manifest.num_points, preprocess=preprocess),
                             mesh_dir=DEFAULT_MESH_DIR, split=ObjectSplit.from_json(
                                 json.loads((synth / "split.json").read_text())))
        data_dir = work / "service-data"
        start = time.perf_counter()
        with Server({"SUCTION_GRASP_MODEL_DIR": str(models / BASE),
                     "SUCTION_GRASP_DATA_DIR": str(data_dir),
                     "SUCTION_GRASP_RECORD_FRAMES": "all"}, log) as server, \
                GraspClient(server.url, timeout=60) as client:
            robot = play(client, cell, range(args.frames), report=True)
        print(f"  robot: {robot['frames']} frames, {robot['tries']} tries reported: "
              f"{time.perf_counter() - start:.0f} s", flush=True)

        feedback = work / "feedback"
        _run([*_cli(), "feedback", "export", "--out", str(feedback), "--data-dir",
              str(data_dir), "--model", str(models / BASE)], log)
        card = json.loads((feedback / "dataset.json").read_text())

        ft_cfg = work / "finetune.yaml"
        ft_cfg.write_text(yaml.safe_dump({
            "base": str(REPO / "configs" / "finetune_feedback.yaml"), "name": TUNED,
            "output_dir": str(work / "ft"), "init_from": str(models / BASE),
            "steps": args.finetune_steps, "batch_size": args.batch_size,
            "eval_every": args.finetune_steps, "checkpoint_every": args.finetune_steps,
            "log_every": 50, "progress_bar": False, "num_threads": 1,
            "data": {"root": str(synth), "max_val_scenes": 8}}))
        _run([*_cli(), "train", "--config", str(ft_cfg), "--feedback-data", str(feedback)], log)
        _run([*_cli(), "export", "--checkpoint", str(work / "ft" / "last.pt"), "--out",
              str(models / TUNED), "--data", str(synth), "--name", TUNED,
              "--parity-scenes", "4"], log)

        held_out = range(HELD_OUT_START, HELD_OUT_START + args.test_frames)
        rows = {}
        with Server({"SUCTION_GRASP_MODEL_DIR": str(models),
                     "SUCTION_GRASP_RECORD_ANSWERS": "false"}, log) as server, \
                GraspClient(server.url, timeout=60) as client:
            for directory in (BASE, TUNED):
                name = read_manifest(models / directory).name
                rows[directory] = play(client, cell, held_out, report=False, model=name)
        figures = {
            "robot": robot,
            "feedback_set": {"scenes": card["splits"]["train"]["num_scenes"],
                             "labelled_points": card["splits"]["train"]["num_object_points"]},
            "held_out": rows,
            "settings": {k: (str(v) if isinstance(v, Path) else v)
                         for k, v in vars(args).items()},
            "wall_time_s": round(time.perf_counter() - started, 1),
        }
        print(f"\nreported: {robot['frames']} frames, {robot['tries']} tries "
              f"(robot's success within {TRIES}: {100 * robot[f'success_any_of_{TRIES}']:.1f} %)"
              f"; exported {figures['feedback_set']['scenes']} scenes")
        print(f"held-out frames: {args.test_frames} (same cell, never reported)")
        print(f"{'model':<12} {'first grasp':>12} {f'within {TRIES}':>10}")
        for name, row in rows.items():
            print(f"{name:<12} {100 * row['success_top1']:>11.1f} % "
                  f"{100 * row[f'success_any_of_{TRIES}']:>8.1f} %")
        print(f"wall time {figures['wall_time_s']:.0f} s")
        if args.json:
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
