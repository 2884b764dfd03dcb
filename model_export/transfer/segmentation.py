"""The scene model's instances (``service.scene.build_scene``) against the true
instances of synthetic scenes.

The cloud is what the predictor builds for the first policy evaluated (its own
``PreprocessParams``), and the scene model runs with the predictor's ``SceneParams``;
each row's true instance is that of the true surface point it
stands for (``labels.labeller.true_surface_points``: its pixel's noiseless hit, or the
nearest true surface for flying pixels), -1 on the support. A true instance counts when
it has at least ``MIN_TRUE_ROWS`` rows; a predicted instance matches a true one at IoU
>= ``MATCH_IOU`` over rows (one to one: above 0.5 a match is unique). Precision =
matched / predicted instances, recall = matched / true instances, and the mean IoU of
the matches.
"""

from __future__ import annotations

import io
import logging
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from model_export.labels.labeller import true_surface_points
from service.geometry.preprocess import preprocess

logger = logging.getLogger(__name__)

MATCH_IOU = 0.5
MIN_TRUE_ROWS = 10
PICTURE_FILE = "segmentation.png"
PICTURE_COLOURS = 64


def match_instances(true_labels: np.ndarray, predicted_labels: np.ndarray,
                    min_true_rows: int = MIN_TRUE_ROWS) -> tuple[int, int, list[float]]:
    """(number of true instances, number predicted, IoUs of the matches) for per-row
    labels (N,) (-1 = none)."""
    true_ids = [t for t in np.unique(true_labels[true_labels >= 0])
                if np.sum(true_labels == t) >= min_true_rows]
    pred_ids = list(np.unique(predicted_labels[predicted_labels >= 0]))
    ious = []
    for t in true_ids:
        truth = true_labels == t
        best = 0.0
        for p in pred_ids:
            pred = predicted_labels == p
            union = np.sum(truth | pred)
            best = max(best, float(np.sum(truth & pred) / union) if union else 0.0)
        if best >= MATCH_IOU:
            ious.append(best)
    return len(true_ids), len(pred_ids), ious


@dataclass
class Segmentation:
    """Accumulates the figures scene by scene (``add``) and writes them (``finish``)."""

    build_scene: Any
    preprocess_params: Any
    pictures: int
    scene_params: Any = None
    counts: dict[tuple[str, str], list[int]] = field(default_factory=lambda: defaultdict(
        lambda: [0, 0, 0]))
    ious: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    drawn: list[tuple] = field(default_factory=list)

    @classmethod
    def create(cls, predictors: dict, pictures: int) -> Segmentation | None:
        """None (with a warning) where ``service.scene`` is not importable."""
        try:
            from service.scene import build_scene
        except ImportError:
            logger.warning("service.scene is not available: no segmentation figures")
            return None
        policy, predictor = next(iter(predictors.items()))
        return cls(build_scene, predictor.policies[policy].preprocess_params, pictures,
                   getattr(predictor, "scene_params", None))

    def add(self, item: Any, sensor: str) -> None:
        scene = item.scene
        cloud = preprocess(item.depth_m, scene.intrinsics, scene.T_base_cam,
                           self.preprocess_params)
        if len(cloud) == 0:
            return
        _, _, geometry = true_surface_points(scene, item.view, cloud.points_base_m,
                                             cloud.pixels_uv)
        truth = scene.instance_of_geometry(geometry).astype(np.int64)
        predicted = np.asarray(self.build_scene(cloud, self.scene_params).instance_labels,
                               np.int64)
        num_true, num_pred, ious = match_instances(truth, predicted)
        for key in ((sensor, scene.kind), (sensor, "all")):
            c = self.counts[key]
            c[0], c[1], c[2] = c[0] + num_true, c[1] + num_pred, c[2] + len(ious)
            self.ious[key].extend(ious)
        wanted = {"single": (self.pictures + 1) // 2, "clutter": self.pictures // 2}
        if sum(d[0] == scene.kind for d in self.drawn) < wanted.get(scene.kind, 0):
            self.drawn.append((scene.kind, scene.scene_id, sensor, item.depth_m,
                               cloud.pixels_uv, truth, predicted))

    def rows(self) -> list[dict]:
        out = []
        for (sensor, kind), (num_true, num_pred, matched) in sorted(self.counts.items()):
            ious = self.ious[(sensor, kind)]
            out.append({"sensor": sensor, "kind": kind, "true_instances": num_true,
                        "predicted_instances": num_pred, "matched": matched,
                        "precision": matched / num_pred if num_pred else None,
                        "recall": matched / num_true if num_true else None,
                        "mean_matched_iou": float(np.mean(ious)) if ious else None})
        return out

    def finish(self, out_dir: Path) -> dict:
        picture = None
        if self.drawn:
            draw_scenes(self.drawn, Path(out_dir) / PICTURE_FILE)
            picture = PICTURE_FILE
        return {"segmentation_rows": self.rows(), "segmentation_picture": picture,
                "segmentation_match_iou": MATCH_IOU, "segmentation_min_true_rows": MIN_TRUE_ROWS}


def draw_scenes(drawn: list[tuple], path: Path) -> None:
    """One row per scene: depth, true instances and the scene model's, over the cloud."""
    from model_export.plots import plt

    fig, axes = plt.subplots(len(drawn), 3, figsize=(12, 3.2 * len(drawn)), squeeze=False)
    for row, (kind, sid, sensor, depth, uv, truth, predicted) in zip(axes, drawn, strict=True):
        row[0].imshow(depth, cmap="viridis")
        row[0].set_title(f"{sid} ({kind}, {sensor}): depth", fontsize=8)
        for ax, labels, title in ((row[1], truth, "true instances"),
                                  (row[2], predicted, "scene model instances")):
            ax.imshow(np.isfinite(depth), cmap="gray", alpha=0.3)
            off = labels < 0
            ax.scatter(uv[off, 0], uv[off, 1], s=1, c="lightgray")
            ax.scatter(uv[~off, 0], uv[~off, 1], s=1, c=labels[~off] % 10, cmap="tab10",
                       vmin=0, vmax=9)
            ax.set_title(f"{title} ({len(np.unique(labels[~off]))})", fontsize=8)
        for ax in row:
            ax.set_axis_off()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=80)
    plt.close(fig)
    # A palette image is a fraction of the size of the RGBA one, for a few label colours.
    Image.open(buffer).convert("RGB").quantize(PICTURE_COLOURS).save(path, optimize=True)


def segmentation_table(rows: list[dict]) -> str:
    def pct(v):
        return "–" if v is None else f"{100 * v:.1f} %"

    lines = ["| sensor | kind | true instances | predicted | matched (IoU ≥ 0.5) | precision "
             "| recall | mean IoU of matches |", "|---" * 8 + "|"]
    for r in rows:
        iou = "–" if r["mean_matched_iou"] is None else f"{r['mean_matched_iou']:.3f}"
        lines.append(f"| {r['sensor']} | {r['kind']} | {r['true_instances']} "
                     f"| {r['predicted_instances']} | {r['matched']} | {pct(r['precision'])} "
                     f"| {pct(r['recall'])} | {iou} |")
    return "\n".join(lines)
