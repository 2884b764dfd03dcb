"""Benchmark of ``Predictor`` with the analytic policy on synthetic frames.

Prints per-stage p50/p90 milliseconds for 640x480 and 1280x720 frames of a box and a
can on a table (rendered analytically, base frame), plus the decode of the same frame
as a 16-bit PNG (what the route does before the predictor), and how the total grows
with the number of points that reach the policy (voxel size halved in volume per row).

Usage: ``python benchmarks/bench_predict.py [--runs N] [--cores K]``. ``--cores``
(default 2) pins the process to that many cores, the serving target; set before numpy
and Open3D start their thread pools. On a machine shared with other jobs the wall-clock
figures measure the other jobs too: run it as ``chrt -r 10 python benchmarks/...``
(root) to take the cores first; the ``cpu`` column (process CPU time) is less
sensitive to the load either way.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

STAGES = ("decode", "backproject", "preprocess", "normals", "inference", "postprocess", "total")


def _pin_cores(cores: int) -> str:
    """Pin this process to ``cores`` CPUs and cap the thread pools to match."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(cores)
    available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if available and len(available) > cores:
        os.sched_setaffinity(0, set(available[:cores]))
        return f"pinned to cores {available[:cores]}"
    return f"{len(available) or os.cpu_count()} cores available"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=30, help="timed runs per configuration")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--cores", type=int, default=2)
    args = parser.parse_args(argv)
    pinning = _pin_cores(args.cores)

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import numpy as np
    from PIL import Image

    from service.geometry.camera import CameraIntrinsics
    from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
    from service.policies.analytic import ANALYTIC_PREPROCESS, AnalyticPolicy
    from service.predictor import Predictor
    from service.types import PredictParams

    T_base_cam = look_at([0.05, -0.35, 0.65], [0.02, 0.02, 0.0])
    params = PredictParams(top_k=10, min_separation_m=0.02)

    def frame(width: int, height: int) -> tuple[np.ndarray, CameraIntrinsics, bytes]:
        focal = 615.0 * width / 640.0
        intr = CameraIntrinsics(fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2,
                                width=width, height=height)
        depth = render_depth(box_and_cylinder_scene(), intr, T_base_cam)
        noisy = depth + np.random.default_rng(0).normal(0, 0.0005, depth.shape).astype(np.float32)
        buf = io.BytesIO()
        Image.fromarray(np.nan_to_num(noisy * 1000).astype(np.uint16)).save(buf, format="PNG")
        return noisy, intr, buf.getvalue()

    def run(predictor: Predictor, depth: np.ndarray, intr: CameraIntrinsics, png: bytes):
        rows, cpu, points = [], [], 0
        for i in range(args.warmup + args.runs):
            start = time.perf_counter()
            decoded = np.asarray(Image.open(io.BytesIO(png))).astype(np.float32) * 1e-3
            decode_ms = (time.perf_counter() - start) * 1e3
            assert decoded.shape == depth.shape
            cpu_start = time.process_time()
            out = predictor.predict(depth, intr, T_base_cam, params)
            cpu_ms = (time.process_time() - cpu_start) * 1e3
            if i >= args.warmup:
                timings = dict(out.timings_ms)
                timings["decode"] = decode_ms
                timings["total"] += decode_ms
                rows.append(timings)
                cpu.append(cpu_ms)
                points = out.num_points
        return rows, cpu, points

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(np.asarray(values), q))

    print(f"analytic policy, {args.runs} runs after {args.warmup} warm-up; {pinning}")
    print("total = decode (16-bit PNG) + predictor; cpu = process CPU time of predict\n")
    predictor = Predictor({"analytic": AnalyticPolicy()}, "analytic")
    header = f"{'frame':>10} {'points':>7} " + " ".join(f"{s:>17}" for s in STAGES)
    print(header + f" {'cpu p50':>8}")
    print(f"{'':>10} {'':>7} " + " ".join(f"{'p50 / p90 ms':>17}" for _ in STAGES))
    for width, height in ((640, 480), (1280, 720)):
        depth, intr, png = frame(width, height)
        rows, cpu, points = run(predictor, depth, intr, png)
        cells = [f"{pct([r[s] for r in rows], 50):8.1f} /{pct([r[s] for r in rows], 90):7.1f}"
                 for s in STAGES]
        print(f"{f'{width}x{height}':>10} {points:>7} " + " ".join(f"{c:>17}" for c in cells)
              + f" {pct(cpu, 50):8.1f}")

    print("\npoints reaching the policy vs total time (640x480, every pixel back-projected;"
          " voxel edge / sqrt(2) per row, so about twice the points per row on a surface;"
          " candidate count fixed)")
    depth, intr, png = frame(640, 480)
    print(f"{'voxel mm':>9} {'points':>7} {'total p50 ms':>13} {'ratio':>6} {'cpu p50 ms':>11}"
          f" {'ratio':>6} {'points ratio':>13}")
    previous = None
    voxel = 0.016
    for _ in range(5):
        policy = AnalyticPolicy(
            preprocess_params=replace(ANALYTIC_PREPROCESS, voxel_size_m=voxel, pixel_stride=1)
        )
        rows, cpu, points = run(Predictor({"analytic": policy}, "analytic"), depth, intr, png)
        total, cpu50 = pct([r["total"] for r in rows], 50), pct(cpu, 50)
        if previous is None:
            print(f"{voxel * 1e3:9.2f} {points:>7} {total:13.1f} {'':>6} {cpu50:11.1f}")
        else:
            print(f"{voxel * 1e3:9.2f} {points:>7} {total:13.1f} {total / previous[1]:6.2f}"
                  f" {cpu50:11.1f} {cpu50 / previous[2]:6.2f} {points / previous[0]:13.2f}")
        previous = (points, total, cpu50)
        voxel /= np.sqrt(2.0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
