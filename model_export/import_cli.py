"""``suction-grasp import``: a model bundle back to a training checkpoint, for fine-tuning.

    suction-grasp import --model DIR --out FILE.pt [--data ROOT --split train]
                         [--calibration-scenes N] [--parity-scenes N]

The network is rebuilt from the bundle's graph and manifest (``model_export.import_bundle``):
weights from the graph, the norms the exporter folded away re-created with statistics
measured on ``--data``'s scenes (give the data the fine-tune will train on; without it,
the exporter's synthetic parity clouds), and torch checked against onnxruntime before
anything is written. The checkpoint is read by ``init_from``, ``suction-grasp export`` and
``suction-grasp evaluate --checkpoint``. ``init_from`` also takes a bundle directory
directly and imports it the same way, calibrating on the run's own training scenes.

Registered through the ``suction_grasp.commands`` entry-point group
(``import = "model_export.import_cli:register"``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from model_export.commands import register_command, standalone_main
from model_export.export import DEFAULT_PARITY_SCENES, ExportError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from model_export.import_bundle import DEFAULT_CALIBRATION_SCENES

    parser.add_argument("--model", required=True, type=Path, help="model bundle directory")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint file to write (.pt)")
    parser.add_argument("--data", type=Path, default=None,
                        help="dataset root whose scenes calibrate the re-created norms and "
                        "check parity (default: synthetic clouds)")
    parser.add_argument("--split", default="train", help="dataset split (default: train)")
    parser.add_argument("--calibration-scenes", type=int, default=DEFAULT_CALIBRATION_SCENES,
                        help="scenes for the norms' statistics "
                        f"(default: {DEFAULT_CALIBRATION_SCENES})")
    parser.add_argument("--parity-scenes", type=int, default=DEFAULT_PARITY_SCENES,
                        help=f"scenes for the parity check (default: {DEFAULT_PARITY_SCENES})")


def run(args: argparse.Namespace) -> int:
    """0 when the checkpoint was written, 1 when the bundle could not be imported."""
    from model_export.import_bundle import (
        calibration_and_parity,
        import_bundle,
        write_checkpoint,
    )

    if args.calibration_scenes < 1 or args.parity_scenes < 1:
        print("--calibration-scenes and --parity-scenes must be at least 1", file=sys.stderr)
        return 2
    try:
        calibration, parity, source = calibration_and_parity(
            args.model, args.data, args.split, args.calibration_scenes, args.parity_scenes)
        result = import_bundle(args.model, calibration, parity, parity_source=source)
    except ExportError as exc:
        print(f"import failed, nothing written: {exc}", file=sys.stderr)
        return 1
    path = write_checkpoint(result, args.out)
    print(f"wrote {path}: {result.manifest.name} {result.manifest.version} "
          f"({len(result.folded_norms)} folded norms re-created on {result.calibration_scenes} "
          f"{source} scenes)")
    print(f"parity over {result.parity.scenes} scenes ({result.parity.source}): max |score "
          f"diff| {result.parity.max_abs_point_score_diff:.2e}, sampled points identical")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``import`` subcommand (entry point of the ``suction_grasp.commands`` group)."""
    return register_command(subparsers, "import",
                            "a model bundle back to a training checkpoint (for fine-tuning)",
                            __doc__, add_arguments, run)


def main(argv: list[str] | None = None) -> int:
    logging.getLogger("onnx_ir").setLevel(logging.WARNING)
    return standalone_main("python -m model_export.import_cli", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
