"""Cost of the transfer evaluation's stages, and the serving pipeline's latency on the
second sensor's 1032 x 772 frames beside the training sensors'.

    .venv/bin/python benchmarks/bench_transfer.py                 # 4 scenes per kind and sensor
    .venv/bin/python benchmarks/bench_transfer.py --scenes 8 --model DIR

Per scene: the scene and its render through the sensor model (``evaluation_scene``),
``Predictor.predict`` of each policy (its own "total", and its stages), and judging the
answer on the true meshes (``labels.grasps.judge_grasps``); medians in milliseconds.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from model_export.labels.grasps import judge_grasps
from model_export.objects.catalog import DEFAULT_CATALOG_SEED, ObjectCatalog
from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.transfer.heldout import held_out_real_meshes, model_split_seed
from model_export.transfer.serving import ask, serving_predictors
from model_export.transfer.synthetic import SENSORS, evaluation_scene
from service.models import bundled_model_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=bundled_model_dir())
    parser.add_argument("--scenes", type=int, default=4, help="scenes per kind and sensor")
    args = parser.parse_args()
    predictors = serving_predictors(args.model, ("learned", "analytic"))
    pool = held_out_real_meshes(DEFAULT_MESH_DIR, model_split_seed(args.model))
    catalog = ObjectCatalog(DEFAULT_CATALOG_SEED, DEFAULT_MESH_DIR)
    times: dict[tuple[str, str], list[float]] = defaultdict(list)
    for sensor in SENSORS:
        for kind in ("single", "clutter"):
            for i in range(args.scenes):
                start = time.perf_counter()
                item = evaluation_scene(i, kind, sensor, pool, catalog)
                times[(sensor, "scene + render + sensor")].append(
                    (time.perf_counter() - start) * 1e3)
                for policy, predictor in predictors.items():
                    answer = ask(predictor, policy, item.depth_m, item.scene.intrinsics,
                                 item.scene.T_base_cam)
                    for stage, ms in answer.timings_ms.items():
                        times[(sensor, f"{policy}: {stage}")].append(ms)
                    start = time.perf_counter()
                    judge_grasps(item.scene, answer.positions_m, answer.approaches)
                    times[(sensor, "judge")].append((time.perf_counter() - start) * 1e3)
    print("| sensor | stage | median ms | samples |")
    print("|---|---|---|---|")
    for (sensor, stage), values in sorted(times.items()):
        print(f"| {sensor} | {stage} | {np.median(values):.1f} | {len(values)} |")


if __name__ == "__main__":
    main()
