"""``suction-grasp evaluate --checkpoint C [C ...] --data DIR --split test``.

Prints the thesis's metrics for each checkpoint (classifier alone, classifier + its
sampler, single-point scorer), the samplers at an equal number of unique points, and
the service's analytic policy on the same scenes; writes ``evaluation.json``,
``report.md`` and PNG plots to ``--out`` and each model's ``evaluation.json`` beside
its checkpoint (where ``suction-grasp export`` picks it up).

``suction-grasp evaluate --transfer --model service/models/default`` needs no checkpoint:
it asks the serving pipeline (the bundle loaded as the server loads it, no mask, no
workspace) for grasps on scenes of held-out real meshes rendered with a second sensor
model (``--sensor second``; ``training`` for the training sensors, or both), judges them
on the true meshes, scores the real frames of ``--real-frames``, measures the scene
model's segmentation, and writes ``transfer.json``, ``transfer-summary.json``,
``transfer.md`` and ``segmentation.png`` to ``--out`` (docs/EVALUATION.md); with
``--baseline`` an earlier summary's figures beside the new ones (``comparison.md``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from model_export.commands import register_command, standalone_main
from model_export.transfer.defaults import (
    DEFAULT_CLUTTER_SCENES,
    DEFAULT_SEED,
    DEFAULT_SINGLE_SCENES,
    TUNING_SEED,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", nargs="+", default=None,
                        help="one or more training checkpoints (e.g. runs/x/best.pt)")
    parser.add_argument("--data", default=None,
                        help="dataset root (default: the checkpoint config's data.root)")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--out", default=None,
                        help="report folder (default: eval-<split> beside the first checkpoint)")
    parser.add_argument("--max-scenes", type=int, default=0, help="cap on scenes (0: all)")
    parser.add_argument("--no-analytic", action="store_true",
                        help="skip the analytic policy baseline")
    transfer = parser.add_argument_group("transfer evaluation (no checkpoint needed)")
    transfer.add_argument("--transfer", action="store_true",
                          help="evaluate a model bundle through the serving pipeline")
    transfer.add_argument("--model", type=Path, default=None,
                          help="model bundle (default: the bundled service/models/default)")
    transfer.add_argument("--policies", default="learned,analytic",
                          help="comma-separated policies (default: learned,analytic)")
    transfer.add_argument("--sensor", default="second",
                          help="second, training, or both comma-separated (default: second)")
    transfer.add_argument("--scenes-single", type=int, default=DEFAULT_SINGLE_SCENES,
                          help="single-object scenes per sensor "
                               f"(default: {DEFAULT_SINGLE_SCENES})")
    transfer.add_argument("--scenes-clutter", type=int, default=DEFAULT_CLUTTER_SCENES,
                          help="clutter scenes (3-6 objects) per sensor "
                               f"(default: {DEFAULT_CLUTTER_SCENES})")
    transfer.add_argument("--real-frames", type=Path, default=None,
                          help="real frames folder (default: ../shared/data/depth; "
                               "'none' for none)")
    transfer.add_argument("--meshes", type=Path, default=None,
                          help="real mesh folder (default: ../shared/data/meshes)")
    transfer.add_argument("--seed", type=int, default=None,
                          help=f"scene seed (default: {DEFAULT_SEED}, the reporting scenes; "
                               f"compare changes on {TUNING_SEED}, the tuning scenes)")
    transfer.add_argument("--no-segmentation", action="store_true",
                          help="skip the scene model's segmentation figures")
    transfer.add_argument("--baseline", type=Path, default=None,
                          help="an earlier transfer-summary.json (or transfer.json): print "
                               "and write the figures before and after (comparison.md)")


def run_transfer_command(args: argparse.Namespace) -> int:
    from model_export.objects.meshes import DEFAULT_MESH_DIR
    from model_export.transfer import report as rp
    from model_export.transfer.real_frames import DEFAULT_DEPTH_DIR
    from model_export.transfer.run import TransferConfig, run_transfer
    from model_export.transfer.segmentation import segmentation_table
    from service.models import bundled_model_dir

    model = args.model if args.model is not None else bundled_model_dir()
    if model is None:
        print("no model bundle given and none is bundled", file=sys.stderr)
        return 2
    frames = args.real_frames if args.real_frames is not None else DEFAULT_DEPTH_DIR
    if str(frames) == "none" or not Path(frames).is_dir():
        frames = None
    cfg = TransferConfig(
        model_dir=Path(model),
        policies=tuple(p.strip() for p in args.policies.split(",") if p.strip()),
        sensors=tuple(s.strip() for s in args.sensor.split(",") if s.strip()),
        scenes_single=args.scenes_single, scenes_clutter=args.scenes_clutter,
        real_frames=frames, mesh_dir=args.meshes or DEFAULT_MESH_DIR,
        seed=DEFAULT_SEED if args.seed is None else args.seed,
        segmentation=not args.no_segmentation,
    )
    out = Path(args.out) if args.out else Path("eval-transfer")
    report = run_transfer(cfg, out)
    print(f"held-out real meshes: {', '.join(report['held_out_objects'])}\n")
    if report["synthetic_rows"]:
        print(rp.synthetic_table(report["synthetic_rows"]))
    if report["real_rows"]:
        print("\nreal frames:")
        print(rp.real_table(report["real_rows"]))
    if report.get("segmentation_rows"):
        print("\nscene model segmentation:")
        print(segmentation_table(report["segmentation_rows"]))
    if args.baseline is not None:
        import json

        baseline = json.loads(Path(args.baseline).read_text())
        sections = [f"## {sensor} sensor: before ({args.baseline}) and after\n\n"
                    + rp.comparison_table(baseline, report, cfg.policies, sensor)
                    for sensor in cfg.sensors]
        comparison = "\n\n".join(sections) + "\n"
        (out / "comparison.md").write_text(comparison)
        print("\n" + comparison)
    print(f"\nwrote {out / 'transfer.json'} and {out / 'transfer.md'}")
    return 0


def run(args: argparse.Namespace) -> int:
    from model_export.evaluate import evaluate_checkpoints, markdown_table

    if args.transfer:
        return run_transfer_command(args)
    if not args.checkpoint:
        print("--checkpoint is required (or --transfer)", file=sys.stderr)
        return 2

    out = Path(args.out) if args.out else Path(args.checkpoint[0]).parent / f"eval-{args.split}"
    report = evaluate_checkpoints(args.checkpoint, args.data, args.split, out,
                                  max_scenes=args.max_scenes, analytic=not args.no_analytic)
    print(markdown_table(report["rows"]))
    for kind, rows in report["rows_by_kind"].items():
        print(f"\nscenes of kind {kind}:")
        print(markdown_table(rows))
    print(f"\nwrote {out / 'evaluation.json'} and {out / 'report.md'}")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand (entry point of the ``suction_grasp.commands`` group)."""
    return register_command(subparsers, "evaluate", "evaluate trained checkpoints", __doc__,
                            add_arguments, run)


def main(argv: list[str] | None = None) -> int:
    return standalone_main("suction-grasp evaluate", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
