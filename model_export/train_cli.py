"""``suction-grasp train --config FILE``: train the thesis's networks.

Also ``python -m model_export.train_cli --config FILE``; under ``torchrun`` every
process runs it and they train together (DDP, gloo):

    torchrun --standalone --nproc_per_node 2 -m model_export.train_cli --config FILE
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Any

import yaml

from model_export.commands import register_command, standalone_main
from model_export.config import load_config

logger = logging.getLogger(__name__)


def _override(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, yaml.safe_load(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="training config (YAML or JSON)")
    parser.add_argument("--resume", default=None,
                        help="checkpoint to resume from, or 'auto' for OUTPUT_DIR/last.pt")
    parser.add_argument("--stop-at-step", type=int, default=None,
                        help="end this session at this step (checkpointed; resume later)")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="end this session after this many minutes (checkpointed)")
    parser.add_argument("--output-dir", default=None, help="override the config's output_dir")
    parser.add_argument("--data", default=None, help="override the config's data.root")
    parser.add_argument("--feedback-data", action="append", default=[], metavar="DIR",
                        help="a set written by `suction-grasp feedback export`, read beside "
                        "the config's data (appended to data.extra_roots; repeatable)")
    parser.add_argument("--set", dest="overrides", action="append", type=_override, default=[],
                        metavar="KEY=VALUE", help="override a config value (dotted key)")


def run(args: argparse.Namespace) -> int:
    from model_export.train import train

    overrides = dict(args.overrides)
    if args.output_dir:
        overrides["output_dir"] = args.output_dir
    if args.data:
        overrides["data.root"] = args.data
    if args.feedback_data:
        base = load_config(args.config, overrides)
        overrides["data.extra_roots"] = [*base.data.extra_roots, *args.feedback_data]
    cfg = load_config(args.config, overrides)
    result = train(cfg, resume=args.resume, stop_at_step=args.stop_at_step,
                   max_minutes=args.max_minutes)
    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 reports
        return 0
    print(f"trained to step {result.step}; mean step {result.mean_step_time_s:.3f} s; "
          f"last checkpoint {result.last_checkpoint}; best {result.best_checkpoint}")
    if result.val_metrics:
        keys = ("classifier_f1", "classifier_top1_distance_m", "sampler_coverage",
                "sampler_unique", "classifier_pick_success_top1")
        print("validation: " + ", ".join(f"{k}={result.val_metrics[k]:.4f}" for k in keys
                                         if k in result.val_metrics))
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand (entry point of the ``suction_grasp.commands`` group)."""
    return register_command(subparsers, "train", "train the grasp networks", __doc__,
                            add_arguments, run)


def main(argv: list[str] | None = None) -> int:
    return standalone_main("suction-grasp train", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
