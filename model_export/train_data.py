"""What training and evaluation read: a tiny scene protocol, the batch the networks
consume, a deterministic per-step batch order, and procedural box scenes.

``SceneSource`` is the subset of ``model_export.dataset.ShardDataset`` the trainer
uses, so the data engine's loader and ``ProceduralScenes`` are interchangeable. Batch
order, augmentation and candidate draws are pure functions of (seed, step, rank): a
resumed run reads exactly the batches an uninterrupted one would have read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

from model_export.config import DataConfig, TrainConfig
from service.geometry.sampling import farthest_point_sampling
from service.scene.context import rotate_context

#: Label threshold when a source's card gives none (METHOD.md §7 leaves it to us).
DEFAULT_POSITIVE_THRESHOLD = 0.5
#: Card keys that may hold the label threshold, most specific first.
THRESHOLD_KEYS = ("positive_threshold", "threshold")
#: Instance id of the support (table / bin) in the data engine's records.
SUPPORT_INSTANCE = -1


class SceneLike(Protocol):
    points_base_m: np.ndarray  # (N, 3) float32, farthest-point order
    normals_base: np.ndarray  # (N, 3) float32, estimated
    quality: np.ndarray  # (N,) float32 in [0, 1]
    collision: np.ndarray  # (N,) bool
    instance_ids: np.ndarray  # (N,) int16, -1 = support
    scene_id: str


class SceneSource(Protocol):
    card: dict[str, Any]

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> SceneLike: ...


def positive_threshold(source: SceneSource) -> float:
    """The quality at or above which a point is a positive, from the source's card."""
    for key in THRESHOLD_KEYS:
        if key in source.card:
            return float(source.card[key])
    return DEFAULT_POSITIVE_THRESHOLD


class SceneBatch(NamedTuple):
    """B scenes stacked; everything in the base frame, metres."""

    points: Tensor  # (B, N, 3) float32
    normals: Tensor  # (B, N, 3) float32
    quality: Tensor  # (B, N) float32
    labels: Tensor  # (B, N) bool, quality >= threshold and no collision
    candidates: Tensor | None  # (B, C) int64, single-point scorer candidates
    candidate_labels: Tensor | None  # (B, C) bool
    #: Offset of each point to its object's centre of mass (B, N, 3), and where that is
    #: known (B, N) bool (object points of scenes that record their objects' centres);
    #: None when no scene of the batch does.
    com_offset: Tensor | None = None
    com_mask: Tensor | None = None
    #: Object-context features of each point (B, N, 8) (``service.scene.context``), the
    #: offset channels rotated with the points; None unless every scene records them.
    context: Tensor | None = None
    #: Weight of each point's label in the per-point losses (B, N) float32, 0 = no label
    #: (points of a recorded frame nobody tried); None when every label counts.
    weight: Tensor | None = None


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def draw_candidates(labels: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` point indices, half positives and half negatives where the scene has
    both (with replacement when a class is small): (count,) int64."""
    positives = np.flatnonzero(labels)
    negatives = np.flatnonzero(~labels)
    n_pos = count // 2 if len(positives) and len(negatives) else (count if len(positives) else 0)
    picks = []
    if n_pos:
        picks.append(rng.choice(positives, n_pos, replace=len(positives) < n_pos))
    if count - n_pos:
        picks.append(rng.choice(negatives, count - n_pos, replace=len(negatives) < count - n_pos))
    return np.concatenate(picks).astype(np.int64)


def centres_of_mass(scene: SceneLike) -> np.ndarray | None:
    """Each object instance's centre of mass (K, 3), base frame, as the scene records
    it (``meta["com_base_m"]``), or None."""
    coms = getattr(scene, "com_base_m", None)
    if coms is None:
        coms = (getattr(scene, "meta", None) or {}).get("com_base_m")
    if coms is None:
        return None
    coms = np.asarray(coms, dtype=np.float32).reshape(-1, 3)
    return coms if len(coms) else None


def point_com_targets(points: np.ndarray, instance_ids: np.ndarray,
                      coms: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) offset from each point to its instance's centre of mass, and (N,) bool
    where it is defined (object points whose instance has a recorded centre)."""
    ids = np.asarray(instance_ids, dtype=np.int64)
    offset = np.zeros((len(ids), 3), np.float32)
    if coms is None:
        return offset, np.zeros(len(ids), bool)
    mask = (ids >= 0) & (ids < len(coms))
    offset[mask] = coms[ids[mask]] - points[mask]
    return offset, mask


def scene_context(scene: SceneLike) -> np.ndarray | None:
    """The scene's recorded object context (N, 8) float32, or None."""
    context = getattr(scene, "context", None)
    return None if context is None else np.asarray(context, dtype=np.float32)


def scene_label_weight(scene: SceneLike) -> np.ndarray | None:
    """The scene's per-point label weights (N,) float32, or None (all labels count)."""
    weight = getattr(scene, "label_weight", None)
    return None if weight is None else np.asarray(weight, dtype=np.float32)


def collate(scenes: Sequence[SceneLike], threshold: float, rng: np.random.Generator | None = None,
            data: DataConfig | None = None, num_candidates: int = 0) -> SceneBatch:
    """Stack scenes into a ``SceneBatch``; with ``rng`` and ``data``, augment (rotation
    about base z, which keeps gravity and so the labels; optional jitter) and draw
    ``num_candidates`` single-point candidates per scene. Centres of mass move with the
    points, so the offsets stay those of the augmented cloud."""
    points, normals, quality, labels, cands = [], [], [], [], []
    offsets, offset_masks, any_com = [], [], False
    contexts: list[np.ndarray | None] = []
    weights = [scene_label_weight(scene) for scene in scenes]
    for scene in scenes:
        p = np.asarray(scene.points_base_m, dtype=np.float32)
        n = np.asarray(scene.normals_base, dtype=np.float32)
        ctx = scene_context(scene)
        coms = centres_of_mass(scene)
        any_com |= coms is not None
        if rng is not None and data is not None:
            if data.augment_rotate_z:
                rot = rotation_z(float(rng.uniform(0.0, 2.0 * np.pi)))
                centre = p.mean(axis=0, keepdims=True)
                p = (p - centre) @ rot.T + centre
                n = n @ rot.T
                if coms is not None:
                    coms = (coms - centre) @ rot.T + centre
                if ctx is not None:
                    # The offsets to the centres of mass are vectors: they turn too.
                    ctx = rotate_context(ctx, rot)
            if data.augment_jitter_m > 0:
                p = p + rng.normal(0.0, data.augment_jitter_m, p.shape).astype(np.float32)
        contexts.append(ctx)
        offset, offset_mask = point_com_targets(p, scene.instance_ids, coms)
        offsets.append(offset)
        offset_masks.append(offset_mask)
        q = np.asarray(scene.quality, dtype=np.float32)
        lab = (q >= threshold) & ~np.asarray(scene.collision, dtype=bool)
        points.append(p)
        normals.append(n)
        quality.append(q)
        labels.append(lab)
        if num_candidates and rng is not None:
            cands.append(draw_candidates(lab, num_candidates, rng))
    labels_t = torch.from_numpy(np.stack(labels))
    candidates = candidate_labels = None
    if cands:
        candidates = torch.from_numpy(np.stack(cands))
        candidate_labels = torch.gather(labels_t, 1, candidates)
    com_offset = com_mask = None
    if any_com:
        com_offset = torch.from_numpy(np.stack(offsets))
        com_mask = torch.from_numpy(np.stack(offset_masks))
    context = None
    if contexts and all(c is not None for c in contexts):
        context = torch.from_numpy(np.stack(contexts).astype(np.float32, copy=False))
    weight = None
    if any(w is not None for w in weights):
        weight = torch.from_numpy(np.stack([
            np.ones(len(q), np.float32) if w is None else w
            for w, q in zip(weights, quality, strict=True)]))
    return SceneBatch(torch.from_numpy(np.stack(points)), torch.from_numpy(np.stack(normals)),
                      torch.from_numpy(np.stack(quality)), labels_t, candidates, candidate_labels,
                      com_offset, com_mask, context, weight)


def batch_context(batch: SceneBatch, cfg: TrainConfig) -> Tensor | None:
    """The batch's object context when the network takes it (else None); a dataset
    without it cannot train such a network."""
    if not cfg.backbone.context_features:
        return None
    if batch.context is None:
        raise ValueError("backbone.context_features is on, but the scenes carry no object "
                         "context: synthesise the data with a generator that stores it "
                         "(docs/DATASET.md, field `context`)")
    return batch.context


def stream_indices(step: int, rank: int, world_size: int, batch_size: int, num_items: int,
                   seed: int) -> list[int]:
    """Scene indices of ``rank``'s batch at ``step``.

    The run reads one endless stream: epoch e is a permutation of the items seeded by
    (seed, e); step s takes positions [s * B * W, (s + 1) * B * W) of the stream and
    rank r the r-th slice of B. A pure function of its arguments, so resuming at any
    step reproduces the stream.
    """
    start = (step * world_size + rank) * batch_size
    out = []
    for pos in range(start, start + batch_size):
        epoch, offset = divmod(pos, num_items)
        perm = np.random.default_rng([seed, epoch]).permutation(num_items)
        out.append(int(perm[offset]))
    return out


def step_rng(seed: int, step: int, rank: int, stream: int) -> np.random.Generator:
    """The generator of one (step, rank) for one purpose (``stream``)."""
    return np.random.default_rng([seed, step, rank, stream])


# --------------------------------------------------------------------------- procedural

#: Half-width of the square table the procedural box stands on, metres.
TABLE_HALF_M = 0.15
#: Box edge lengths are drawn in this range, metres.
BOX_SIZE_RANGE_M = (0.06, 0.14)
#: Box heights, metres.
BOX_HEIGHT_RANGE_M = (0.03, 0.10)
#: Candidate surface points drawn before FPS, per output point.
OVERSAMPLE = 4
#: Standard deviation of the noise added to the true normals ("estimated" normals).
NORMAL_NOISE = 0.05


@dataclass
class ProceduralScene:
    """One box on a table; same field names as the data engine's ``SceneRecord``."""

    points_base_m: np.ndarray
    normals_base: np.ndarray
    true_normals_base: np.ndarray
    quality: np.ndarray
    collision: np.ndarray
    instance_ids: np.ndarray
    scene_id: str
    meta: dict = field(default_factory=dict)
    context: np.ndarray | None = None


def procedural_box_scene(num_points: int, seed: int, index: int) -> ProceduralScene:
    """A box on a table, sampled in farthest-point order, labelled by a toy rule:
    quality falls linearly from 1 at the centre of the top face to 0 at a distance of
    the smaller half-extent; sides and table score 0. The rule is geometric (it needs
    the top face, its centre and its extent), so a network must learn shape to fit it.
    """
    rng = np.random.default_rng([seed, index])
    sx, sy = rng.uniform(*BOX_SIZE_RANGE_M, size=2)
    sz = rng.uniform(*BOX_HEIGHT_RANGE_M)
    yaw = rng.uniform(0.0, np.pi)
    centre_xy = rng.uniform(-TABLE_HALF_M / 3, TABLE_HALF_M / 3, size=2)
    faces = [  # (area, sampler of local points, local normal, is top)
        (sx * sy, lambda k: np.c_[rng.uniform(-sx / 2, sx / 2, k), rng.uniform(-sy / 2, sy / 2, k),
                                  np.full(k, sz)], (0, 0, 1), True),
        (sy * sz, lambda k: np.c_[np.full(k, sx / 2), rng.uniform(-sy / 2, sy / 2, k),
                                  rng.uniform(0, sz, k)], (1, 0, 0), False),
        (sy * sz, lambda k: np.c_[np.full(k, -sx / 2), rng.uniform(-sy / 2, sy / 2, k),
                                  rng.uniform(0, sz, k)], (-1, 0, 0), False),
        (sx * sz, lambda k: np.c_[rng.uniform(-sx / 2, sx / 2, k), np.full(k, sy / 2),
                                  rng.uniform(0, sz, k)], (0, 1, 0), False),
        (sx * sz, lambda k: np.c_[rng.uniform(-sx / 2, sx / 2, k), np.full(k, -sy / 2),
                                  rng.uniform(0, sz, k)], (0, -1, 0), False),
    ]
    total = num_points * OVERSAMPLE
    table_area = (2 * TABLE_HALF_M) ** 2 - sx * sy
    areas = np.array([table_area] + [f[0] for f in faces])
    counts = np.maximum(1, np.round(total * areas / areas.sum()).astype(int))
    rot = rotation_z(yaw)
    pts, nrm, qual, inst = [], [], [], []
    # Table: uniform on the square, outside the box footprint.
    table = rng.uniform(-TABLE_HALF_M, TABLE_HALF_M, size=(counts[0] * 2, 2))
    local = (table - centre_xy) @ rot[:2, :2]
    table = table[(np.abs(local[:, 0]) > sx / 2) | (np.abs(local[:, 1]) > sy / 2)][: counts[0]]
    pts.append(np.c_[table, np.zeros(len(table))])
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(table), 1)))
    qual.append(np.zeros(len(table)))
    inst.append(np.full(len(table), SUPPORT_INSTANCE))
    half_min = min(sx, sy) / 2
    for count, (_, sample, normal, is_top) in zip(counts[1:], faces, strict=True):
        local_pts = sample(count)
        if is_top:
            q = np.clip(1.0 - np.hypot(local_pts[:, 0], local_pts[:, 1]) / half_min, 0.0, 1.0)
        else:
            q = np.zeros(count)
        pts.append(local_pts @ rot.T + np.r_[centre_xy, 0.0])
        nrm.append(np.tile(np.asarray(normal, float) @ rot.T, (count, 1)))
        qual.append(q)
        inst.append(np.zeros(count))
    points = np.concatenate(pts).astype(np.float32)
    true_normals = np.concatenate(nrm).astype(np.float32)
    order = farthest_point_sampling(points, num_points, start_index=int(rng.integers(len(points))))
    noisy = true_normals + rng.normal(0.0, NORMAL_NOISE, true_normals.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    instance_ids = np.concatenate(inst).astype(np.int16)[order]
    com = np.array([centre_xy[0], centre_xy[1], sz / 2], dtype=np.float32)
    # The object context from the box's truth (the data engine's comes from the scene
    # model): offset to the centre, height, footprint (larger side first), height, flag.
    context = np.zeros((num_points, 8), np.float32)
    on = instance_ids >= 0
    context[on, 0:3] = com - points[order][on]
    context[on, 3] = points[order][on, 2]
    context[on, 4:7] = (max(sx, sy), min(sx, sy), sz)
    context[on, 7] = 1.0
    return ProceduralScene(
        points_base_m=points[order], normals_base=noisy[order].astype(np.float32),
        true_normals_base=true_normals[order],
        quality=np.concatenate(qual).astype(np.float32)[order],
        collision=np.zeros(num_points, dtype=bool),
        instance_ids=instance_ids,
        scene_id=f"procedural-{seed}-{index}",
        meta={"box_size_m": [float(sx), float(sy), float(sz)],
              # A solid box of uniform density: its centre, half-way up.
              "com_base_m": [[float(centre_xy[0]), float(centre_xy[1]), float(sz / 2)]]},
        context=context,
    )


class ProceduralScenes:
    """``num_scenes`` procedural box scenes, generated on first access and cached."""

    def __init__(self, num_scenes: int, num_points: int, seed: int,
                 threshold: float = DEFAULT_POSITIVE_THRESHOLD) -> None:
        self.num_scenes = num_scenes
        self.num_points = num_points
        self.seed = seed
        self.card: dict[str, Any] = {"positive_threshold": threshold, "num_points": num_points,
                                     "kind": "procedural", "seed": seed}
        self._cache: dict[int, ProceduralScene] = {}

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, i: int) -> ProceduralScene:
        if not 0 <= i < self.num_scenes:
            raise IndexError(i)
        if i not in self._cache:
            self._cache[i] = procedural_box_scene(self.num_points, self.seed, i)
        return self._cache[i]


@dataclass
class SlimScene:
    """The per-point arrays training reads, without the depth image."""

    points_base_m: np.ndarray
    normals_base: np.ndarray
    quality: np.ndarray
    collision: np.ndarray
    instance_ids: np.ndarray
    scene_id: str
    com_base_m: np.ndarray | None = None
    context: np.ndarray | None = None
    label_weight: np.ndarray | None = None


class CachedPoints:
    """Keeps the training fields of up to ``capacity`` scenes of ``source`` in memory
    (about 60 kB a scene at 2048 points), so each step does not re-read and decode
    whole shard entries (depth images included)."""

    def __init__(self, source: SceneSource, capacity: int) -> None:
        self.source = source
        self.card = source.card
        self.capacity = capacity
        self._cache: dict[int, SlimScene] = {}

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> SlimScene:
        hit = self._cache.get(i)
        if hit is not None:
            return hit
        scene = self.source[i]
        slim = SlimScene(np.asarray(scene.points_base_m), np.asarray(scene.normals_base),
                         np.asarray(scene.quality), np.asarray(scene.collision),
                         np.asarray(scene.instance_ids), scene.scene_id,
                         centres_of_mass(scene), scene_context(scene),
                         scene_label_weight(scene))
        if len(self._cache) < self.capacity:
            self._cache[i] = slim
        return slim


#: Card entries that must agree for datasets to be read as one.
SHARED_CARD_KEYS = ("num_points", "positive_threshold", "cup_radius_m", "preprocess")


class ConcatScenes:
    """Several sources read as one, in order; the card is the first's, and the sources
    must agree on ``SHARED_CARD_KEYS`` (a model is trained for one preprocessing).
    ``repeats[k]`` (default 1) lists source k that many times, so a small source can
    make a given share of the batch stream."""

    def __init__(self, sources: Sequence[SceneSource],
                 repeats: Sequence[int] | None = None) -> None:
        if not sources:
            raise ValueError("no scene source")
        if repeats is not None:
            if len(repeats) != len(sources) or any(r < 1 for r in repeats):
                raise ValueError("repeats needs one count >= 1 per source")
            sources = [s for s, r in zip(sources, repeats, strict=True) for _ in range(r)]
        first = sources[0].card
        for other in sources[1:]:
            for key in SHARED_CARD_KEYS:
                if other.card.get(key) != first.get(key):
                    raise ValueError(f"datasets differ in {key!r}: {first.get(key)!r} vs "
                                     f"{other.card.get(key)!r}")
        self.sources = list(sources)
        self.card = first
        self._offsets = np.cumsum([0] + [len(s) for s in self.sources])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int) -> SceneLike:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return self.sources[k][i - int(self._offsets[k])]


def extra_repeats(sizes: Sequence[int], fraction: float) -> list[int]:
    """How often to list each source so that the extra sources (all but the first)
    make about ``fraction`` of the stream: [1, r, r, ...] (at least 1 each)."""
    main, extra = sizes[0], sum(sizes[1:])
    if extra == 0 or main == 0 or fraction <= 0:
        return [1] * len(sizes)
    wanted = fraction / max(1.0 - fraction, 1e-9) * main
    return [1] + [max(1, round(wanted / extra))] * (len(sizes) - 1)


#: Seed offsets keeping procedural train, validation and test scenes disjoint.
PROCEDURAL_SPLIT_SEEDS = {"train": 0, "val": 1, "test": 2}


def open_source(cfg: TrainConfig, split: str, root: str | None = None) -> SceneSource:
    """The scenes of ``split``: the data engine's shards (``root``, or the config's
    ``data.root`` and ``data.extra_roots``) or procedural boxes."""
    data = cfg.data
    if data.kind == "procedural":
        count = data.procedural_train_scenes if split == "train" else data.procedural_val_scenes
        return ProceduralScenes(count, cfg.backbone.num_points,
                                seed=cfg.seed * 1000 + PROCEDURAL_SPLIT_SEEDS.get(split, 3))
    from model_export.dataset.loader import ShardDataset

    roots = [root] if root else [data.root, *data.extra_roots]
    sources = [ShardDataset(r, split) for r in roots]
    repeats = None
    if not root and split == data.train_split and data.extra_fraction is not None:
        repeats = extra_repeats([len(s) for s in sources], data.extra_fraction)
    source: SceneSource = (sources[0] if len(sources) == 1
                           else ConcatScenes(sources, repeats))
    n = int(source.card.get("num_points", cfg.backbone.num_points))
    if n != cfg.backbone.num_points:
        raise ValueError(f"the dataset has {n} points per scene, the network expects "
                         f"{cfg.backbone.num_points}")
    return source
