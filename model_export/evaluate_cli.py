"""``suction-grasp evaluate --checkpoint C [C ...] --data DIR --split test``.

Prints the thesis's metrics for each checkpoint (classifier alone, classifier + its
sampler, single-point scorer), the samplers at an equal number of unique points, and
the service's analytic policy on the same scenes; writes ``evaluation.json``,
``report.md`` and PNG plots to ``--out`` and each model's ``evaluation.json`` beside
its checkpoint (where ``suction-grasp export`` picks it up).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from model_export.commands import register_command, standalone_main


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", nargs="+", required=True,
                        help="one or more training checkpoints (e.g. runs/x/best.pt)")
    parser.add_argument("--data", default=None,
                        help="dataset root (default: the checkpoint config's data.root)")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--out", default=None,
                        help="report folder (default: eval-<split> beside the first checkpoint)")
    parser.add_argument("--max-scenes", type=int, default=0, help="cap on scenes (0: all)")
    parser.add_argument("--no-analytic", action="store_true",
                        help="skip the analytic policy baseline")


def run(args: argparse.Namespace) -> int:
    from model_export.evaluate import evaluate_checkpoints, markdown_table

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
