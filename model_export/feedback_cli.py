"""``suction-grasp feedback export --out DIR``: a fine-tuning set from the robot's picks.

Reads the answers the service recorded (its ``SUCTION_GRASP_DATABASE_URL`` /
``SUCTION_GRASP_DATA_DIR``, or ``--database`` / ``--data-dir``); every answer that kept
its depth frame (``SUCTION_GRASP_RECORD_FRAMES``) and has at least one reported try
becomes one scene in the data engine's shard format with a ``dataset.json`` card
(docs/DATASET.md), prepared with the preprocessing of ``--model`` (default: the bundled
model) and labelled near each tried grasp by its outcome
(``model_export.dataset.feedback``). Train on it beside synthetic scenes with
``suction-grasp train --config configs/finetune_feedback.yaml --feedback-data DIR``.

Registered under ``suction_grasp.feedback_commands``, so ``service`` never imports it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from datetime import datetime
from pathlib import Path
from typing import Any

from model_export.commands import register_command, standalone_main

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from service.feedback.cli import add_database_options, iso_time

    parser.add_argument("--out", type=Path, required=True,
                        help="dataset folder to write (must be empty or absent)")
    add_database_options(parser)
    parser.add_argument("--since", type=iso_time, help="ISO 8601; answers recorded at or after")
    parser.add_argument("--model", type=Path, default=None,
                        help="model bundle whose manifest gives the preprocessing "
                        "(default: the bundled model)")
    parser.add_argument("--radius", type=float, default=None, metavar="M",
                        help="label the input points within this distance of a tried "
                        "contact (default: the model's cup radius)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the input sampling")
    parser.add_argument("--no-context", action="store_true",
                        help="do not store the object context of the input points")


def label_settings(model_dir: Path | None, radius_m: float | None, seed: int,
                   context: bool = True) -> tuple[Any, dict[str, Any]]:
    """``LabelSettings`` from a bundle's manifest, and the bundle's identity."""
    from model_export.dataset.feedback import LabelSettings
    from service.geometry.preprocess import PreprocessParams
    from service.inference.manifest import read_manifest
    from service.models import bundled_model_dir

    directory = model_dir if model_dir is not None else bundled_model_dir()
    if directory is None:
        raise FileNotFoundError("no bundled model in this installation; pass --model DIR")
    manifest = read_manifest(Path(directory))
    threshold = (manifest.label_quality_threshold
                 if manifest.label_quality_threshold is not None
                 else manifest.positive_threshold)
    settings = LabelSettings(preprocess=PreprocessParams.from_dict(manifest.preprocess),
                             num_points=manifest.num_points, cup_radius_m=manifest.cup_radius_m,
                             positive_threshold=threshold, radius_m=radius_m, seed=seed,
                             context=context)
    return settings, {"name": manifest.name, "version": manifest.version,
                      "sha256": manifest.sha256}


def export_feedback(store: Any, frames_root: Path, out: Path, settings: Any,
                    source: dict[str, Any], since: datetime | None = None) -> Any:
    """Write the dataset of every tried answer with a kept frame; returns the
    ``ExportReport`` (the card is ``out/dataset.json``)."""
    from model_export.dataset.feedback import (
        ExportReport,
        RecordedFrame,
        Try,
        feedback_record,
        write_feedback_dataset,
    )
    from service.feedback.frames import read_frame

    report = ExportReport()
    records = []
    for request_id in store.tried_request_ids(since):
        answer, rows = store.get_answer(request_id)
        path = frames_root / answer["frame_file"]
        if not path.is_file():
            report.skip("frame evicted")
            continue
        frame = read_frame(path)
        tries = [Try(r.rank, r.outcome, r.reason) for r in rows]
        record, why = feedback_record(
            answer, tries, RecordedFrame(frame.depth_m, frame.mask, frame.K, frame.T_base_cam),
            settings, index=len(records))
        if record is None:
            report.skip(why)
            continue
        records.append(record)
        report.scenes += 1
        report.tries += len(tries)
        report.successes += sum(t.outcome == "success" for t in tries)
        report.labelled_points += int((record.label_weight > 0).sum())
        report.unlabelled_tries += sum(t["labelled_points"] == 0 for t in record.meta["tries"])
    if records:
        write_feedback_dataset(records, out, settings, {**source, "since": since and
                                                        since.isoformat()})
    return report


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.feedback.cli import FeedbackCommandError, open_store, settings_from_args
    from service.feedback.frames import FRAMES_SUBDIR

    out: Path = args.out
    if out.exists() and any(out.iterdir()):
        print(f"suction-grasp feedback export: {out} is not empty", file=sys.stderr)
        return EXIT_USAGE
    try:
        service_settings = settings_from_args(args)
    except ValidationError as exc:
        print(f"suction-grasp feedback export: invalid settings:\n{exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        settings, model = label_settings(args.model, args.radius, args.seed,
                                         context=not args.no_context)
    except (OSError, ValueError) as exc:
        print(f"suction-grasp feedback export: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        store = open_store(service_settings)
    except FeedbackCommandError as exc:
        print(f"suction-grasp feedback export: {exc}", file=sys.stderr)
        return EXIT_FAILED
    try:
        report = export_feedback(store, Path(service_settings.data_dir) / FRAMES_SUBDIR, out,
                                 settings, {"model": model}, since=args.since)
    finally:
        store.close()
    skipped = ", ".join(f"{k}: {v}" for k, v in sorted(report.skipped.items())) or "none"
    if report.scenes == 0:
        print(f"suction-grasp feedback export: no recorded frame with a reported try "
              f"(skipped: {skipped})", file=sys.stderr)
        return EXIT_FAILED
    print(f"wrote {report.scenes} scenes to {out}: {report.tries} tries "
          f"({report.successes} successes), {report.labelled_points} labelled points, "
          f"{report.unlabelled_tries} tries with no input point near; skipped: {skipped}")
    return EXIT_OK


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``export`` (entry point of the ``suction_grasp.feedback_commands`` group)."""
    return register_command(subparsers, "export", "recorded frames with their tried grasps "
                            "as a training set", __doc__, add_arguments, run)


def main(argv: list[str] | None = None) -> int:
    return standalone_main("suction-grasp feedback export", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
