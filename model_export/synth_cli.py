"""``suction-grasp synth``: generate a labelled synthetic dataset (docs/DATASET.md).

    suction-grasp synth --out DIR --scenes N --seed S [--kind single|clutter|mixed]
                        [--shard I/N] [--preview] [--workers W] [--meshes DIR]
                        [--points N] [--pixel-stride K] [--voxel M] [--outliers METHOD]
                        [--support-removal M]
    suction-grasp synth --merge DIR

Registered through the ``suction_grasp.commands`` entry-point group
(``synth = "model_export.synth_cli:register"``); ``python -m model_export.synth_cli``
runs the same command without the console script.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from model_export.commands import register_command, standalone_main
from model_export.dataset.card import build_card
from model_export.dataset.generate import SynthConfig
from model_export.dataset.writer import run_synth
from model_export.labels.labeller import DEFAULT_POSITIVE_THRESHOLD
from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.scenes.scene import KINDS
from service.geometry.preprocess import OUTLIER_METHODS, PreprocessParams
from service.types import DEFAULT_CUP_RADIUS_M

logger = logging.getLogger(__name__)


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--shard wants I/N, got {text!r}") from exc
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, got {text!r}")
    return i, n


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="dataset folder (created)")
    parser.add_argument("--scenes", type=int, default=100, help="scenes in the whole dataset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kind", choices=KINDS, default="mixed")
    parser.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N",
                        help="generate only part I of N (disjoint, mergeable)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--preview", action="store_true",
                        help="write PNGs of depth and label heat maps under OUT/preview")
    parser.add_argument("--meshes", type=Path, default=DEFAULT_MESH_DIR,
                        help="real mesh folder (default: ../shared/data/meshes); "
                        "absent = procedural objects only")
    parser.add_argument("--points", type=int, default=PreprocessParams().num_points,
                        help="network input points per scene")
    defaults = PreprocessParams()
    parser.add_argument("--pixel-stride", type=int, default=defaults.pixel_stride,
                        help="back-project every k-th pixel (preprocessing)")
    parser.add_argument("--voxel", type=float, default=defaults.voxel_size_m,
                        help="voxel edge of the downsampling grid, metres (0: none)")
    parser.add_argument("--outliers", choices=OUTLIER_METHODS, default=defaults.outlier_method,
                        help="outlier removal of the preprocessing")
    parser.add_argument("--support-removal", type=float, default=defaults.support_removal_m,
                        metavar="M", help="drop the support plane and points less than M "
                        "metres above it (0: keep it)")
    parser.add_argument("--cup-radius", type=float, default=DEFAULT_CUP_RADIUS_M,
                        help="suction cup radius, metres")
    parser.add_argument("--threshold", type=float, default=DEFAULT_POSITIVE_THRESHOLD,
                        help="quality at or above which a point is a positive")
    parser.add_argument("--scenes-per-shard", type=int, default=SynthConfig().scenes_per_shard)
    parser.add_argument("--image-width", type=int, default=None,
                        help="scale every sensor to this width (for quick tests)")
    parser.add_argument("--merge", type=Path, metavar="DIR",
                        help="only rebuild DIR/dataset.json from the shards present")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.merge is not None:
        card = build_card(args.merge)
        print(json.dumps({s: card["splits"][s]["num_scenes"] for s in card["splits"]}))
        return 0
    if args.out is None:
        print("synth: --out is required (or --merge DIR)", file=sys.stderr)
        return 2
    mesh_dir = args.meshes if args.meshes is not None and args.meshes.is_dir() else None
    if mesh_dir is None:
        logger.warning("mesh folder %s not found: procedural objects only, no bin", args.meshes)
    config = SynthConfig(
        seed=args.seed,
        num_scenes=args.scenes,
        kind=args.kind,
        num_points=args.points,
        cup_radius_m=args.cup_radius,
        positive_threshold=args.threshold,
        preprocess=PreprocessParams(num_points=args.points, pixel_stride=args.pixel_stride,
                                    voxel_size_m=args.voxel, outlier_method=args.outliers,
                                    support_removal_m=args.support_removal),
        scenes_per_shard=args.scenes_per_shard,
        image_width=args.image_width,
    )
    start = time.perf_counter()
    card = run_synth(config, args.out, mesh_dir, shard=args.shard, workers=args.workers,
                     preview=args.preview, progress=not args.no_progress)
    elapsed = time.perf_counter() - start
    for name, s in card["splits"].items():
        print(f"{name}: {s['num_scenes']} scenes, positive fraction "
              f"{s['positive_fraction']:.4f} (objects {s['positive_fraction_objects']:.4f})")
    print(f"card: {args.out / 'dataset.json'} ({elapsed:.1f} s)")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand (entry point of the ``suction_grasp.commands`` group)."""
    return register_command(subparsers, "synth", "generate a labelled synthetic dataset", __doc__,
                            add_arguments, run)


def main(argv: list[str] | None = None) -> int:
    return standalone_main("python -m model_export.synth_cli", __doc__, add_arguments, run,
                           argv, configure_logging=False)


if __name__ == "__main__":
    sys.exit(main())
