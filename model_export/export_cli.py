"""``suction-grasp export``: a training checkpoint to a verified ONNX model bundle."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from model_export.export import (
    CANDIDATE_SOURCES,
    DEFAULT_MODEL_NAME,
    DEFAULT_PARITY_SCENES,
    ExportError,
)

COMMAND = "export"


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``export`` subcommand to the ``suction-grasp`` CLI."""
    parser = subparsers.add_parser(
        COMMAND,
        help="export a trained checkpoint to model.onnx + manifest.json + MODEL_CARD.md",
        description="Export the whole inference path of a checkpoint to ONE ONNX file, check "
        "onnxruntime against torch on held-out scenes (scores within 1e-4, identical "
        "sampled points), and only then write the bundle.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="training checkpoint (.pt)")
    source.add_argument("--bundle", default=None,
                        help="a model bundle to export again with this exporter: its network "
                        "is rebuilt from its graph (as `suction-grasp import` does), its "
                        "manifest's facts are kept; --data calibrates and checks it")
    parser.add_argument("--out", required=True, help="bundle directory to write")
    parser.add_argument("--data", default=None, help="dataset root for held-out parity scenes")
    parser.add_argument("--split", default="val", help="dataset split for parity (default: val)")
    parser.add_argument("--name", default=DEFAULT_MODEL_NAME, help="model name in the manifest")
    parser.add_argument("--version", default=None,
                        help="model version (default: export date and sha256 prefix)")
    parser.add_argument("--evaluation", default=None,
                        help="evaluation JSON (default: one found beside the checkpoint)")
    parser.add_argument("--parity-scenes", type=int, default=DEFAULT_PARITY_SCENES,
                        help=f"scenes for the parity check (default: {DEFAULT_PARITY_SCENES})")
    parser.add_argument("--candidates", choices=CANDIDATE_SOURCES, default="sampler",
                        help="the graph's candidates: the trained sampler's picks, or the "
                        "classifier's M best-scored points with the sampler left out")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Run the export; 0 on success, 1 when the export or its parity check fails."""
    from model_export.export import export_checkpoint

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # The ONNX optimiser logs every deduplicated initializer at INFO.
    logging.getLogger("onnx_ir").setLevel(logging.WARNING)
    try:
        if args.bundle is not None:
            manifest = _reexport(args)
        else:
            manifest = export_checkpoint(
                args.checkpoint, args.out, data_root=args.data, split=args.split,
                name=args.name, version=args.version, evaluation_path=args.evaluation,
                parity_scenes=args.parity_scenes, candidates=args.candidates,
            )
    except ExportError as exc:
        print(f"export failed, nothing written: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {manifest.name} {manifest.version} sha256 {manifest.sha256}")
    print(f"parity over {manifest.parity.scenes} scenes ({manifest.parity.source}): "
          f"max |score diff| {manifest.parity.max_abs_point_score_diff:.2e}, sampled points "
          "identical")
    return 0


def _reexport(args: argparse.Namespace) -> Any:
    """``--bundle``: the bundle's network exported again (``import_bundle.reexport_bundle``);
    calibration and parity scenes from ``--data``/``--split`` (or synthetic clouds)."""
    from pathlib import Path

    from model_export.import_bundle import (
        DEFAULT_CALIBRATION_SCENES,
        calibration_and_parity,
        reexport_bundle,
    )

    if Path(args.bundle).resolve() == Path(args.out).resolve():
        raise ExportError("--out must differ from --bundle (write elsewhere, then replace)")
    calibration, parity, source = calibration_and_parity(
        args.bundle, args.data, args.split, DEFAULT_CALIBRATION_SCENES, args.parity_scenes)
    return reexport_bundle(args.bundle, args.out, calibration, parity, source,
                           version=args.version)


def main(argv: list[str] | None = None) -> int:
    """Standalone entry point: ``python -m model_export.export_cli --checkpoint ...``."""
    parser = argparse.ArgumentParser(prog="suction-grasp")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([COMMAND, *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
