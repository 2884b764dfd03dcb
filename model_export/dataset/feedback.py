"""Scenes made from the robot's own picks: recorded frames labelled by reported outcomes.

Each recorded ``/v1/predict`` answer that kept its depth frame and got at least one
reported try becomes one ``SceneRecord``. The frame goes through the same
preprocessing as the model it is meant for (``service.geometry.preprocess`` with the
manifest's ``PreprocessParams``, then ``sample_network_input``), exactly as the data
engine prepares a rendered frame (``generate.py``). The network input points near each
tried grasp take the reported outcome as their label: quality 1 for a success and 0 for
a failure, within ``radius_m`` (the cup radius) of the tried contact; where no input
point is that close, the nearest one within ``NEAREST_LIMIT`` radii stands for the try.
Every other point has no label (``label_weight`` 0), so training leaves it out of the
per-point losses instead of calling it a failure.

What the frame cannot tell is filled in plainly: the estimated normals stand for the
true ones, seal and wrench equal the quality, no collision, and the labelled points are
instance 0 (``"tried"``) and all others the support (-1).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model_export.dataset.card import build_card, shard_summary
from model_export.dataset.generate import code_revision
from model_export.dataset.record import SceneRecord
from model_export.dataset.shards import write_shard
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import PreprocessParams, preprocess, sample_network_input
from service.geometry.transform import transform_points
from service.scene import SceneParams, build_scene
from service.scene.context import CONTEXT_VERSION, object_context

#: Version of this exporter (the card's ``generator_version``).
FEEDBACK_EXPORT_VERSION = "feedback-1.0.0"
#: Outcomes of the feedback API and the quality label each gives.
OUTCOME_QUALITY = {"success": 1.0, "failure": 0.0}
#: Where no input point lies within the radius, the nearest one within this many radii
#: labels the try (the network input is a farthest-point sample about 1-2 cm apart).
NEAREST_LIMIT = 2.0
#: Scenes per shard file (the data engine's default).
SCENES_PER_SHARD = 64
#: Depth of the shards' ``depth_mm``: millimetres, as the data engine stores it.
DEPTH_UNIT_M = 0.001
_UINT16_MAX = 65535
#: Split every exported scene goes to (validation stays on held-out synthetic scenes).
EXPORT_SPLIT = "train"


@dataclass(frozen=True)
class Try:
    """One reported try of a recorded answer."""

    rank: int
    outcome: str  # "success" | "failure"
    reason: str | None = None


@dataclass(frozen=True)
class RecordedFrame:
    """A recorded frame (``service.feedback.frames.Frame`` fields)."""

    depth_m: np.ndarray  # (H, W) float32 metres, NaN = no reading
    mask: np.ndarray | None  # (H, W) bool
    K: np.ndarray  # (3, 3) float64
    T_base_cam: np.ndarray  # (4, 4) float64, camera-to-base


@dataclass(frozen=True)
class LabelSettings:
    """What the scenes are prepared for: the model's manifest values."""

    preprocess: PreprocessParams
    num_points: int
    cup_radius_m: float
    positive_threshold: float
    radius_m: float | None = None  # None: the cup radius
    seed: int = 0
    context: bool = True

    @property
    def label_radius_m(self) -> float:
        return self.cup_radius_m if self.radius_m is None else self.radius_m


@dataclass
class ExportReport:
    """What an export wrote and what it left out."""

    scenes: int = 0
    tries: int = 0
    successes: int = 0
    labelled_points: int = 0
    unlabelled_tries: int = 0
    skipped: dict[str, int] = field(default_factory=dict)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def depth_mm_of(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres (NaN = none) -> (H, W) uint16 millimetres (0 = none)."""
    depth = np.asarray(depth_m, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    mm = np.where(valid, np.rint(depth / DEPTH_UNIT_M), 0.0)
    return np.clip(mm, 0, _UINT16_MAX).astype(np.uint16)


def intrinsics_of(K: np.ndarray, height: int, width: int) -> CameraIntrinsics:
    K = np.asarray(K, np.float64)
    return CameraIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                            cy=float(K[1, 2]), skew=float(K[0, 1]), width=int(width),
                            height=int(height))


def tried_contacts_base_m(answer: Mapping[str, Any], tries: Sequence[Try],
                          T_base_cam: np.ndarray) -> list[np.ndarray | None]:
    """The base-frame contact (3,) of each try's grasp (None: rank not in the answer)."""
    by_rank = {int(g["rank"]): g for g in answer["grasps"]}
    out: list[np.ndarray | None] = []
    for attempt in tries:
        grasp = by_rank.get(attempt.rank)
        if grasp is None:
            out.append(None)
            continue
        position = np.asarray(grasp["position"], np.float64).reshape(1, 3)
        if answer.get("answer_frame") == "camera":
            position = transform_points(T_base_cam, position)
        out.append(position[0])
    return out


def label_tries(points_base_m: np.ndarray, contacts: Sequence[np.ndarray | None],
                outcomes: Sequence[str], radius_m: float
                ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Quality (N,) and label weight (N,) float32 of the input points from the tries,
    and how many points each try labelled. A point near several tries takes the
    nearest one's outcome."""
    n = len(points_base_m)
    quality = np.zeros(n, np.float32)
    weight = np.zeros(n, np.float32)
    best = np.full(n, np.inf)
    counts = []
    for contact, outcome in zip(contacts, outcomes, strict=True):
        if contact is None or n == 0:
            counts.append(0)
            continue
        d = np.linalg.norm(points_base_m.astype(np.float64) - contact, axis=1)
        near = d <= radius_m
        if not near.any():
            nearest = int(np.argmin(d))
            near = np.zeros(n, bool)
            near[nearest] = d[nearest] <= NEAREST_LIMIT * radius_m
        take = near & (d < best)
        best[take] = d[take]
        quality[take] = OUTCOME_QUALITY[outcome]
        weight[take] = 1.0
        counts.append(int(near.sum()))
    return quality, weight, counts


def feedback_record(answer: Mapping[str, Any], tries: Sequence[Try], frame: RecordedFrame,
                    settings: LabelSettings, index: int) -> tuple[SceneRecord | None, str]:
    """The scene of one recorded answer (see module doc), or None and why not."""
    depth_m = np.asarray(frame.depth_m, np.float32)
    height, width = depth_m.shape
    intrinsics = intrinsics_of(frame.K, height, width)
    options = answer.get("params") or {}
    workspace = None
    if options.get("workspace"):
        workspace = (np.asarray(options["workspace"]["min"], np.float64),
                     np.asarray(options["workspace"]["max"], np.float64))
    depth_range = tuple(options["depth_range"]) if options.get("depth_range") else None
    cloud = preprocess(depth_m, intrinsics, frame.T_base_cam, settings.preprocess,
                       mask=frame.mask, workspace=workspace, depth_range=depth_range)
    if len(cloud) == 0:
        return None, "empty cloud"
    rng = np.random.default_rng([settings.seed, index])
    idx = sample_network_input(cloud, settings.num_points, rng)
    points = np.ascontiguousarray(cloud.points_base_m[idx], np.float32)
    normals = np.ascontiguousarray(cloud.normals_base[idx], np.float32)
    contacts = tried_contacts_base_m(answer, tries, np.asarray(cloud.T_base_cam))
    quality, weight, counts = label_tries(points, contacts, [t.outcome for t in tries],
                                          settings.label_radius_m)
    if not weight.any():
        return None, "no input point near a tried grasp"
    context = None
    meta: dict[str, Any] = {}
    if settings.context:
        # The service's scene model of the same cloud, as serving and the data engine
        # build it, so a network that takes object context can be fine-tuned too.
        model = build_scene(cloud, SceneParams())
        context = object_context(cloud.points_cam_m, idx, model,
                                 np.asarray(cloud.T_base_cam, np.float64)[:3, :3])
        meta["context_version"] = CONTEXT_VERSION
        meta["scene_model_instances"] = len(model.instances)
    labelled = weight > 0
    meta.update({
        "split": EXPORT_SPLIT,
        "index": int(index),
        "kind": "feedback",
        "support": "unknown",
        "request_id": str(answer["request_id"]),
        "recorded_at": str(answer.get("recorded_at")),
        "model": {"name": answer.get("model_name"), "version": answer.get("model_version")},
        "policy": answer.get("policy"),
        "cloud_points": len(cloud),
        "tries": [
            {"rank": t.rank, "outcome": t.outcome, "reason": t.reason,
             "position_base_m": None if c is None else [float(v) for v in c],
             "labelled_points": k}
            for t, c, k in zip(tries, contacts, counts, strict=True)
        ],
    })
    record = SceneRecord(
        depth_mm=depth_mm_of(depth_m),
        K=np.asarray(frame.K, np.float64),
        T_base_cam=np.asarray(cloud.T_base_cam, np.float64),
        points_base_m=points,
        normals_base=normals,
        pixels_uv=np.ascontiguousarray(cloud.pixels_uv[idx], np.float32),
        quality=quality,
        seal=quality.copy(),
        wrench=quality.copy(),
        collision=np.zeros(len(idx), bool),
        true_normals_base=normals.copy(),
        instance_ids=np.where(labelled, 0, -1).astype(np.int16),
        object_ids=["tried"],
        scene_id=f"feedback-{answer['request_id']}",
        meta=meta,
        context=context,
        label_weight=weight,
    )
    return record, ""


def card_settings(settings: LabelSettings, num_scenes: int, source: Mapping[str, Any]) -> dict:
    """What the card records about how the scenes were made (the data engine's keys)."""
    return {
        "generator_version": FEEDBACK_EXPORT_VERSION,
        "seed": settings.seed,
        "num_scenes": num_scenes,
        "kind": "feedback",
        "num_points": settings.num_points,
        "cup_radius_m": settings.cup_radius_m,
        "positive_threshold": settings.positive_threshold,
        "preprocess": settings.preprocess.to_dict(),
        "catalog_seed": None,
        "split_seed": None,
        "held_out_families": [],
        "scenes_per_shard": SCENES_PER_SHARD,
        "image_width": None,
        "context_version": CONTEXT_VERSION if settings.context else None,
        "objects_per_split": {},
        "sensor_presets": [],
        "label_model": {
            "source": "reported pick outcomes (POST /v1/feedback)",
            "success": "quality 1 within label_radius_m of the tried contact",
            "failure": "quality 0 within label_radius_m of the tried contact",
            "untried_points": "label_weight 0: left out of the per-point losses",
            "label_radius_m": settings.label_radius_m,
        },
        "feedback_source": dict(source),
        "settling": None,
    }


def write_feedback_dataset(records: Sequence[SceneRecord], out: Path, settings: LabelSettings,
                           source: Mapping[str, Any]) -> dict:
    """Shards, sidecars and ``dataset.json`` of ``records`` (indices 0..n-1) in ``out``;
    returns the card."""
    out = Path(out)
    (out / EXPORT_SPLIT).mkdir(parents=True, exist_ok=True)
    settings_dict = card_settings(settings, len(records), source)
    revision = code_revision()
    for shard, start in enumerate(range(0, len(records), SCENES_PER_SHARD)):
        part = list(records[start:start + SCENES_PER_SHARD])
        stem = out / EXPORT_SPLIT / f"shard-{shard:05d}"
        write_shard(stem.with_suffix(".npz"), part)
        summary = shard_summary(part, settings_dict, EXPORT_SPLIT, shard)
        summary["code_revision"] = revision
        stem.with_suffix(".json").write_text(json.dumps(summary, indent=1, sort_keys=True)
                                             + "\n")
    return build_card(out)
