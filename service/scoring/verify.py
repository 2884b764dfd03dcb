"""Verified, refined candidates: the last stage of both policies.

A policy proposes candidate rows of the cloud with a prior score (the network's
probability, or the analytic quality). For the best ``num_verified`` of them (the best
prior of each cube of a cup's radius, so that they lie a cup's width apart) this stage

1. keeps only candidates on an object instance of the scene model (when it has any);
2. tries the candidate and points around it within ``refine_radius_m`` on the same
   instance, above the region of interest's floor (a ring and two steps toward the
   instance's centre of mass, taken on the full-resolution depth image);
3. scores every try on the observed surface: seal on the depth image, approach from a
   plane fitted over the cup's footprint, wrench about the instance's estimated centre
   of mass;
4. keeps, per candidate, the try of highest quality (seal * wrench, zero where the cup
   body collides with the observed scene: checked best try first, so only the tries
   that could win are checked), and scores it
   ``quality ** (1 - prior_weight) * prior ** prior_weight``, each over a floor; where
   both are under it, the wrench orders the candidates. Best score first, a candidate
   whose best try lies within a cup's radius of a better one's takes its best try
   elsewhere: refined candidates converge on the best spot near them, and copies of
   one grasp are no fallback for each other.

Instances the image border cuts are not candidates while an uncut instance has one.

``unseen_centre_candidates`` adds, for each group of fragments of an object the sensor
read little of (``Instance.hole_group``), one candidate over the group's estimated
centre of mass: it has no cloud row (``source_rows`` -1), no observed seal and a fixed
score, and is tried after every candidate that scores more.

Camera frame, metres, throughout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np

from service.compiled import compiled
from service.geometry.camera import CameraIntrinsics, pixels_in_mask, project
from service.geometry.cloud import box_mask
from service.geometry.normals import smallest_eigenvectors
from service.geometry.preprocess import Cloud
from service.geometry.transform import transform_points
from service.pose.ranking import excluded_mask
from service.scene import Instance, Scene
from service.scoring.suction import (
    DepthSurface,
    Radius,
    SuctionModelParams,
    SuctionScores,
    Surface,
    collision_mask,
    seal_query_radius_m,
    seal_scores,
    seal_spacing_radius,
    squared_radius,
    suction_frames,
    wrench_scores,
)
from service.types import ExcludeSphere

WARN_OFF_OBJECTS = "no candidate lies on an object the scene model found"


@dataclass(frozen=True)
class VerifyParams:
    """Knobs of candidate verification; metres."""

    num_verified: int = 12
    #: At most this many of the verified candidates on one instance.
    per_instance_cap: int = 4
    #: Also verified: on each of this many instances (largest first), the candidate
    #: nearest the instance's centre of mass across gravity, whatever its prior.
    centre_proposals: int = 6
    refine_radius_m: float = 0.015
    ring_points: int = 6
    prior_weight: float = 0.3
    #: Leave candidates of zero verified quality out of the answer when another one
    #: verifies (they stay when none does: the answer then warns of low confidence).
    drop_unverified: bool = True
    quality_floor: float = 0.01
    #: A try on an object whose cup rim lies on things (any instance) for less than
    #: this share of ``rim_samples`` points straddles the object's edge, the ring
    #: half on the support beside it: it does not verify (0: no such check).
    rim_on_objects_min: float = 0.75
    rim_samples: int = 16
    suction: SuctionModelParams = field(default_factory=SuctionModelParams)
    #: Score of a candidate over the centre of an object the sensor read little of
    #: (``unseen_centre_candidates``; 0: none). It cannot verify (no reading where the
    #: cup would seal), so it is tried after every candidate scoring more and before
    #: those scoring less; below the low-confidence score, the answer says so.
    unseen_centre_score: float = 0.2
    #: ... and only where the image holds readings at no more than this share of the
    #: pixels within half a cup radius of that point: where the sensor did read the
    #: spot, the observed candidates judge it (and a centre that falls on a reading of
    #: something else is no object's missing part).
    unseen_centre_max_read: float = 0.25
    #: ... for at most this many groups, the largest first (a bound on the work a frame
    #: of many fragments can cause; an answer has a handful of grasps).
    unseen_centre_max: int = 16


@dataclass(frozen=True)
class VerifiedCandidates:
    """Refined candidates, one row each, in the order given (not ranked).

    ``positions_cam_m`` (K, 3), ``normals_cam`` (K, 3) unit toward the camera,
    ``pixels_uv`` (K, 2), ``scores`` (K,) final, ``prior`` (K,), ``seal``, ``wrench``,
    ``quality`` (K,), ``collision`` (K,) bool, ``instance`` (K,) int64 (-1: none),
    ``source_rows`` (K,) the cloud row each was refined from.
    """

    positions_cam_m: np.ndarray
    normals_cam: np.ndarray
    pixels_uv: np.ndarray
    scores: np.ndarray
    prior: np.ndarray
    seal: np.ndarray
    wrench: np.ndarray
    quality: np.ndarray
    collision: np.ndarray
    instance: np.ndarray
    source_rows: np.ndarray
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @staticmethod
    def empty(warnings: tuple[str, ...] = ()) -> VerifiedCandidates:
        none = np.zeros(0)
        return VerifiedCandidates(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2)),
                                  none, none, none, none, none, np.zeros(0, bool),
                                  np.zeros(0, np.int64), np.zeros(0, np.int64), warnings)

    def extended(self, other: VerifiedCandidates) -> VerifiedCandidates:
        """These rows, then ``other``'s; the warnings of both."""
        joined = {f.name: np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                  for f in fields(self) if f.name != "warnings"}
        return VerifiedCandidates(**joined, warnings=self.warnings + other.warnings)



@compiled
def _pairs_within(owner: np.ndarray, points: np.ndarray, dist_sq: np.ndarray,
                  limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (centre, point) pairs whose squared distance is within their centre's limit
    (``limits`` (M,), in the distances' dtype), in order: one pass instead of a mask
    and two gathers."""
    keep = np.empty(owner.shape[0], dtype=np.bool_)
    count = 0
    for k in range(owner.shape[0]):
        keep[k] = dist_sq[k] <= limits[owner[k]]
        count += keep[k]
    out_owner = np.empty(count, dtype=owner.dtype)
    out_points = np.empty((count, 3), dtype=points.dtype)
    j = 0
    for k in range(owner.shape[0]):
        if keep[k]:
            out_owner[j] = owner[k]
            out_points[j, 0], out_points[j, 1], out_points[j, 2] = (
                points[k, 0], points[k, 1], points[k, 2])
            j += 1
    return out_owner, out_points


class GatheredSurface:
    """One gather of a surface's neighbourhoods around fixed centres at the largest
    radius any later query will use (one radius, or one per centre); later queries
    (same centres, radii no larger) are filters of it. The footprint normals and the
    seal share one image gather."""

    def __init__(self, surface: Surface, centres_m: np.ndarray, radius_m: Radius) -> None:
        self.surface = surface
        self.centres_m = np.asarray(centres_m, dtype=np.float64)
        self.radius_m = radius_m
        self._spacings: dict[float, np.ndarray | None] = {}
        if isinstance(surface, DepthSurface):
            self.owner, self.points, self._dist_sq = surface.gather(self.centres_m, radius_m)
        else:
            self.owner, self.points = surface.neighbourhoods(self.centres_m, radius_m)
            d = np.asarray(self.points, dtype=np.float64) - self.centres_m[self.owner]
            self._dist_sq = np.einsum("ij,ij->i", d, d)

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray]:
        if not np.array_equal(centres_m, self.centres_m):
            return self.surface.neighbourhoods(centres_m, radius_m)
        num = len(self.centres_m)
        gathered = np.broadcast_to(np.asarray(self.radius_m, dtype=np.float64), (num,))
        wanted = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (num,))
        if np.any(wanted > gathered + 1e-12):
            return self.surface.neighbourhoods(centres_m, radius_m)
        if np.all(wanted >= gathered):
            return self.owner, self.points
        limit = squared_radius(radius_m, self._dist_sq.dtype)
        limits = np.broadcast_to(np.asarray(limit, dtype=self._dist_sq.dtype), (num,))
        return _pairs_within(self.owner, self.points, self._dist_sq, np.ascontiguousarray(limits))

    @classmethod
    def for_seal(cls, surface: Surface, contacts_m: np.ndarray, cup_radius_m: float,
                 params: SuctionModelParams) -> GatheredSurface:
        """The gather ``seal_scores`` and ``footprint_normals`` need at these contacts;
        the sample spacing the seal reads is computed once, here."""
        contacts = np.asarray(contacts_m, dtype=np.float64)
        spacing_radius = seal_spacing_radius(cup_radius_m, params)
        spacing = surface.sample_spacing_m(contacts, spacing_radius)
        gathered = cls(surface, contacts, seal_query_radius_m(spacing, cup_radius_m, params))
        gathered._spacings[spacing_radius] = spacing
        return gathered

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray | None:
        if radius_m in self._spacings and np.array_equal(centres_m, self.centres_m):
            return self._spacings[radius_m]
        return self.surface.sample_spacing_m(centres_m, radius_m)

    def view_stretch(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
        return self.surface.view_stretch(centres_m, radius_m)


def seal_query_radius(
    surface: Surface, contacts_m: np.ndarray, cup_radius_m: float, params: SuctionModelParams
) -> Radius:
    """The radius (one, or one per contact) ``seal_scores`` will query ``surface`` with
    at these contacts."""
    spacing = surface.sample_spacing_m(contacts_m, seal_spacing_radius(cup_radius_m, params))
    return seal_query_radius_m(spacing, cup_radius_m, params)


@compiled
def _footprint_moments(owner: np.ndarray, points: np.ndarray, contacts: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(readings (M,) float64, covariances (M, 3, 3)) of each contact's (M, 3) readings,
    from one pass over the (contact, point) pairs (``owner`` (K,), ``points`` (K, 3)):
    the offsets from the contact summed in pair order, covariance = E[d d^T] - E[d]
    E[d]^T."""
    num = contacts.shape[0]
    counts = np.zeros(num)
    first = np.zeros((num, 3))
    second = np.zeros((num, 3, 3))
    for k in range(owner.shape[0]):
        m = owner[k]
        d0 = np.float64(points[k, 0]) - contacts[m, 0]
        d1 = np.float64(points[k, 1]) - contacts[m, 1]
        d2 = np.float64(points[k, 2]) - contacts[m, 2]
        counts[m] += 1.0
        first[m, 0] += d0
        first[m, 1] += d1
        first[m, 2] += d2
        second[m, 0, 0] += d0 * d0
        second[m, 0, 1] += d0 * d1
        second[m, 0, 2] += d0 * d2
        second[m, 1, 1] += d1 * d1
        second[m, 1, 2] += d1 * d2
        second[m, 2, 2] += d2 * d2
    cov = np.empty((num, 3, 3))
    for m in range(num):
        safe = max(counts[m], 1.0)
        for i in range(3):
            for j in range(i, 3):
                cov[m, i, j] = cov[m, j, i] = (second[m, i, j] / safe
                                               - (first[m, i] / safe) * (first[m, j] / safe))
    return counts, cov


def footprint_normals(
    surface: Surface, contacts_cam_m: np.ndarray, radius_m: float
) -> np.ndarray:
    """Unit normals (M, 3) of the plane fitted to the readings within ``radius_m`` of each
    contact (camera frame), oriented toward the camera."""
    contacts = np.asarray(contacts_cam_m, dtype=np.float64).reshape(-1, 3)
    owner, points = surface.neighbourhoods(contacts, radius_m)
    counts, cov = _footprint_moments(np.asarray(owner, dtype=np.int64), np.asarray(points),
                                     np.ascontiguousarray(contacts))
    normals = smallest_eigenvectors(cov)
    few = counts < 3
    normals[few] = -contacts[few] / np.linalg.norm(contacts[few], axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", normals, contacts) > 0  # must face the camera at the origin
    normals[flip] *= -1
    return normals


#: Which centre ``contact_coms`` takes: the instance's own, that of its touch group, or
#: that over the holes it borders (``Instance.hole_com_cam_m``).
COM_SOURCES = ("instance", "group", "holes")


def contact_coms(scene: Scene, instance: np.ndarray, contacts_cam_m: np.ndarray,
                 *, source: str = "instance") -> np.ndarray:
    """(M, 3) centre of mass behind each contact: its instance's estimate (``source``
    "group": that of the instance and those touching it; "holes": that over the holes
    it borders, where the instance has one), or, off every instance, a point 2 cm below
    the contact along gravity (no lever arm to judge)."""
    if source not in COM_SOURCES:
        raise ValueError(f"source must be one of {COM_SOURCES}, got {source!r}")
    com = np.asarray(contacts_cam_m, dtype=np.float64) - 0.02 * scene.up_cam
    on = instance >= 0
    if np.any(on) and scene.instances:
        def centre(inst: Instance) -> np.ndarray:
            other = (inst.group_com_cam_m if source == "group"
                     else inst.hole_com_cam_m if source == "holes" else None)
            return inst.com_cam_m if other is None else other

        table = np.stack([centre(inst) for inst in scene.instances])
        com[on] = table[instance[on]]
    return com


def score_observed(
    surface: DepthSurface,
    obstacles: Surface | None,
    scene: Scene,
    contacts_cam_m: np.ndarray,
    instance: np.ndarray,
    cup_radius_m: float,
    params: SuctionModelParams,
    approaches_cam: np.ndarray | None = None,
    *,
    collision: str = "all",
) -> tuple[np.ndarray, SuctionScores]:
    """(footprint normals (M, 3), scores) of contacts on the observed depth, each about
    the centre of mass of its instance, gravity against the scene's up. The cup travels
    along minus the footprint normal, or along ``approaches_cam`` (M, 3) unit where a
    row of it is finite (a caller's own approach).

    ``collision`` says where the cup body is checked against ``obstacles``: "all";
    "positive", only where seal * wrench > 0 (elsewhere the quality is 0 whatever the
    cup hits, and the collision is reported as 0); "none", nowhere (the caller checks
    the contacts it keeps with ``collision_mask``)."""
    contacts = np.asarray(contacts_cam_m, dtype=np.float64).reshape(-1, 3)
    gathered = GatheredSurface.for_seal(surface, contacts, cup_radius_m, params)
    normals = footprint_normals(gathered, contacts, cup_radius_m)
    approaches = -normals
    if approaches_cam is not None:
        given = np.asarray(approaches_cam, dtype=np.float64).reshape(-1, 3)
        use = np.all(np.isfinite(given), axis=1)
        approaches = np.where(use[:, None], given, approaches)
    frames = suction_frames(approaches)
    seal = seal_scores(gathered, contacts, approaches, cup_radius_m, params, frames=frames)
    # The wrench is judged about the instance's centre, that of the group of instances
    # it touches and, for a fragment of an object the sensor read little of, that over
    # the holes it borders; the worst counts: a fragment of an object the segmentation
    # split, or the sensor left in pieces, must not look like a whole small object.
    wrench = np.min([
        wrench_scores(contacts, approaches, contact_coms(scene, instance, contacts,
                                                         source=source),
                      scene.gravity_cam, cup_radius_m, params, frames=frames)
        for source in COM_SOURCES], axis=0)
    hits = np.zeros(len(contacts))
    if collision != "none" and obstacles is not None and len(contacts):
        check = np.ones(len(contacts), bool) if collision == "all" else seal * wrench > 0
        if np.any(check):
            hits[check] = collision_mask(obstacles, contacts[check], approaches[check],
                                         cup_radius_m, params, frames=frames[check])
    quality = seal * wrench * (1.0 - hits)
    return normals, SuctionScores(seal, wrench, hits, quality)


def _best_tries(obstacles: Surface | None, contacts: np.ndarray, normals: np.ndarray,
                owner: np.ndarray, free_quality: np.ndarray, cup_radius_m: float,
                params: SuctionModelParams) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate, the try of highest quality = ``free_quality`` (seal * wrench) *
    (1 - collision), the earliest on ties, and the collisions checked.

    ``owner`` (T,) is the candidate of each try, ascending, its first try the candidate
    itself; ``contacts`` / ``normals`` (T, 3). Tries are checked for collision best first,
    a round at a time, until each candidate has one that scores and does not collide:
    the choice checking every try would make, with a few collision queries instead of
    one per try. Returns (best try (K,), collision (T,): 1 where checked and hit)."""
    num = int(owner.max()) + 1 if len(owner) else 0
    hits = np.zeros(len(owner))
    order = np.lexsort((np.arange(len(owner)), -free_quality, owner))
    start = np.searchsorted(owner[order], np.arange(num))
    end = np.searchsorted(owner[order], np.arange(num), side="right")
    # Where no try scores or every scoring one collides, all qualities are 0 and the
    # earliest try (the candidate itself) is the best.
    best = np.searchsorted(owner, np.arange(num))
    if obstacles is None:
        scores = free_quality[order[start]] > 0
        best[scores] = order[start[scores]]
        return best, hits
    found = np.zeros(num, dtype=bool)
    pos = start.copy()
    live = np.flatnonzero(free_quality[order[pos]] > 0)
    while len(live):
        tries = order[pos[live]]
        hit = collision_mask(obstacles, contacts[tries], -normals[tries], cup_radius_m, params)
        hits[tries] = hit
        best[live[~hit]], found[live[~hit]] = tries[~hit], True
        pos[live] += 1
        # A colliding candidate goes on to its next try while that still scores.
        live = live[hit & (pos[live] < end[live])]
        live = live[free_quality[order[pos[live]]] > 0]
    # The earliest try stands in where nothing was found: report its collision too.
    rest = best[~found]
    if len(rest):
        hits[rest] = collision_mask(obstacles, contacts[rest], -normals[rest], cup_radius_m,
                                    params)
    return best, hits


def rim_on_objects(scene: Scene, intrinsics: CameraIntrinsics, contacts_cam_m: np.ndarray,
                   normals_cam: np.ndarray, cup_radius_m: float, samples: int) -> np.ndarray:
    """(M,) share of ``samples`` points on each cup's rim (a circle of ``cup_radius_m``
    about the contact, across its normal) whose pixel is on an instance of ``scene``."""
    contacts = np.asarray(contacts_cam_m, dtype=np.float64).reshape(-1, 3)
    if len(contacts) == 0 or samples <= 0:
        return np.ones(len(contacts))
    frames = suction_frames(-np.asarray(normals_cam, dtype=np.float64).reshape(-1, 3))
    angles = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1) * cup_radius_m
    rim = contacts[:, None, :] + np.einsum("ak,mkj->maj", circle, frames[:, :2])
    uv = project(rim.reshape(-1, 3), intrinsics)
    on = scene.instance_at_pixels(uv) >= 0
    inside = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) \
        & (uv[:, 0] <= intrinsics.width - 1) & (uv[:, 1] <= intrinsics.height - 1)
    return (on & inside).reshape(len(contacts), samples).mean(axis=1)


def _final_scores(quality: np.ndarray, prior: np.ndarray, params: VerifyParams,
                  fallback: np.ndarray | None = None) -> np.ndarray:
    """``quality ** (1 - prior_weight) * prior ** prior_weight``, each over
    ``quality_floor``, so that an order remains where nothing verifies (a real frame
    full of holes, where every ring has a gap) and the score stays near zero there.
    Where the prior is under the floor too (the analytic policy's prior, its quality at
    the unrefined point, is zero there as well), ``fallback`` (K,) in [0, 1], where
    given, scales the quality's floor: what orders candidates that nothing else does.
    """
    w = params.prior_weight
    low = np.full(np.shape(quality), params.quality_floor)
    if fallback is not None:
        low = np.where(prior <= params.quality_floor, low * fallback, low)
    return (np.maximum(quality, low) ** (1.0 - w)
            * np.maximum(prior, params.quality_floor) ** w)


#: Rounds of ``_distinct_best_tries``: candidates that still share a spot after them keep
#: it (the ranking's separation then returns one of them).
DISTINCT_ROUNDS = 4


def _distinct_best_tries(obstacles: Surface | None, contacts: np.ndarray, normals: np.ndarray,
                         owner: np.ndarray, free_quality: np.ndarray, prior: np.ndarray,
                         cup_radius_m: float, params: VerifyParams
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_best_tries`` on qualities where, best final score first, a verified candidate
    whose best try lies within a cup's radius of a better candidate's has given up the
    tries there (refined candidates converge on the best spot near them, and copies of
    one grasp are no fallback for each other). The spots are shared out on the
    collision-free qualities, a few rounds, before the one collision pass. Returns (best
    try (K,), collision (T,), the tries' qualities with the given-up ones 0 (T,))."""
    free = np.asarray(free_quality, dtype=np.float64).copy()
    num = int(owner.max()) + 1 if len(owner) else 0
    reach_sq = cup_radius_m * cup_radius_m
    for _ in range(DISTINCT_ROUNDS):
        # Each candidate's best try on these qualities (the earliest on ties).
        order = np.lexsort((np.arange(len(owner)), -free, owner))
        best = order[np.searchsorted(owner[order], np.arange(num))]
        quality = free[best]
        spots = contacts[best]
        gap = spots[:, None, :] - spots[None]
        close = np.einsum("kli,kli->kl", gap, gap) < reach_sq
        kept = np.zeros(num, dtype=bool)
        losers = np.zeros(num, dtype=bool)
        # Greedy over the (at most a few dozen) candidates, best final score first.
        for k in np.argsort(-_final_scores(quality, prior, params), kind="stable"):
            if quality[k] > 0:
                if np.any(close[k, kept]):
                    losers[k] = True
                else:
                    kept[k] = True
        if not losers.any():
            break
        tries = np.flatnonzero(losers[owner])
        d = contacts[tries][:, None, :] - spots[kept][None]
        free[tries[np.min(np.einsum("tci,tci->tc", d, d), axis=1) < reach_sq]] = 0.0
    best, hits = _best_tries(obstacles, contacts, normals, owner, free, cup_radius_m,
                             params.suction)
    return best, hits, free


def _tangent_offsets(normals: np.ndarray, towards: np.ndarray, radius_m: float,
                     ring_points: int) -> np.ndarray:
    """(M, P, 3) offsets in each contact's tangent plane: zero, a ring at 2/3 of the
    radius, and two steps along ``towards`` (M, 3) (half the radius, and the radius)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    ref = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]),
                   np.array([[0.0, 1.0, 0.0]]))
    e1 = ref - np.sum(ref * n, axis=1, keepdims=True) * n
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    steps = [np.zeros((len(n), 3))]
    r = 2.0 * radius_m / 3.0
    for j in range(ring_points):
        a = 2 * math.pi * j / ring_points
        steps.append(r * (math.cos(a) * e1 + math.sin(a) * e2))
    t = towards - np.sum(towards * n, axis=1, keepdims=True) * n
    t_norm = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.where(t_norm > 1e-9, t / np.maximum(t_norm, 1e-12), 0.0)
    for r in (radius_m / 2, radius_m):
        steps.append(r * t * np.minimum(1.0, t_norm / r))
    return np.stack(steps, axis=1)


def _surface_at(depth_m: np.ndarray, rays: np.ndarray, intrinsics: CameraIntrinsics,
                points_cam_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The observed surface point under each camera-frame point (M, 3): (points (M, 3),
    pixels (M, 2), ok (M,)) -- the reading of the pixel it projects to."""
    uv = np.rint(project(points_cam_m, intrinsics))
    h, w = depth_m.shape
    ok = np.all(np.isfinite(uv), axis=1)
    u = np.clip(np.nan_to_num(uv[:, 0]), 0, w - 1).astype(np.int64)
    v = np.clip(np.nan_to_num(uv[:, 1]), 0, h - 1).astype(np.int64)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    z = depth_m[v, u]
    ok &= np.isfinite(z)
    pts = rays[v, u].astype(np.float64) * np.where(ok, z, 0.0)[:, None]
    return pts, np.stack([u, v], axis=1).astype(np.float64), ok


def _best_per_cell(points_m: np.ndarray, prior: np.ndarray, cell_m: float) -> np.ndarray:
    """Positions (ascending) of the highest-prior point in each cubic cell of edge
    ``cell_m`` (the first on ties): candidates a cup's width apart instead of a crowd
    around one peak of the prior."""
    cell = np.floor(np.asarray(points_m, dtype=np.float64) / cell_m).astype(np.int64)
    order = np.lexsort((np.arange(len(prior)), -prior, cell[:, 2], cell[:, 1], cell[:, 0]))
    c = cell[order]
    first = np.r_[True, np.any(c[1:] != c[:-1], axis=1)]
    return np.sort(order[first])


def _select(cloud: Cloud, scene: Scene, rows: np.ndarray, prior: np.ndarray,
            params: VerifyParams, cell_m: float) -> np.ndarray:
    """Positions in ``rows`` to verify: the best prior of each ``cell_m`` cell, best
    first, at most ``per_instance_cap`` per instance, ``num_verified`` in all; then the
    centre proposals."""
    spread = _best_per_cell(cloud.points_cam_m[rows], prior, cell_m)
    order = spread[np.argsort(-prior[spread], kind="stable")]
    inst = scene.instance_labels[rows[order]]
    # Rank of each candidate within its instance, in prior order.
    by_inst = np.lexsort((np.arange(len(order)), inst))
    first = np.r_[True, inst[by_inst][1:] != inst[by_inst][:-1]]
    starts = np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
    within = np.empty(len(order), dtype=np.int64)
    within[by_inst] = np.arange(len(order)) - starts
    # Tiers of ``per_instance_cap`` per instance: an instance's fifth candidate comes
    # after every instance's first four, so one object cannot take all the places.
    tier = within // max(1, params.per_instance_cap)
    keep = order[np.lexsort((np.arange(len(order)), tier))][: params.num_verified]
    # Centre proposals: the candidate nearest the centre of mass of each large instance.
    big = sorted(scene.instances, key=lambda i: (i.cut_by_border, -i.num_cells))
    big = big[: params.centre_proposals]
    if big and len(rows):
        inst = scene.instance_labels[rows]
        pts = cloud.points_cam_m[rows].astype(np.float64)
        up = scene.up_cam
        extra = []
        for item in big:
            on = np.flatnonzero(inst == item.id)
            if len(on) == 0:
                continue
            d = pts[on] - item.com_cam_m
            across = d - np.outer(d @ up, up)
            extra.append(on[int(np.argmin(np.einsum("ij,ij->i", across, across)))])
        keep = np.unique(np.concatenate([keep, np.asarray(extra, dtype=np.int64)]))
    return keep


def verify_candidates(
    cloud: Cloud,
    scene: Scene,
    rows: np.ndarray,
    prior: np.ndarray,
    normals_cam: np.ndarray | None,
    cup_radius_m: float,
    params: VerifyParams | None = None,
    *,
    exclude: Sequence[ExcludeSphere] = (),
) -> VerifiedCandidates:
    """Verify and refine candidates (``rows`` (M,) of ``cloud`` with ``prior`` (M,) in
    [0, 1] and optionally the normals (M, 3) they were proposed with); see the module
    docstring. Neither a candidate nor a refined point may lie in an ``exclude`` sphere
    (base frame): regions that failed before."""
    params = params or VerifyParams()
    if cloud.depth_m is None or cloud.intrinsics is None:
        raise ValueError("verification needs the cloud's depth image and intrinsics")
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    prior = np.clip(np.asarray(prior, dtype=np.float64).reshape(-1), 0.0, 1.0)
    warnings: list[str] = []
    if exclude and len(rows):
        allowed = ~excluded_mask(cloud.points_base_m[rows], exclude)
        rows, prior = rows[allowed], prior[allowed]
        normals_cam = None if normals_cam is None else np.asarray(normals_cam)[allowed]
    on_object = scene.instance_labels[rows] >= 0 if len(rows) else np.zeros(0, bool)
    if scene.instances and len(rows):
        if not np.any(on_object):
            warnings.append(WARN_OFF_OBJECTS)
        else:
            # Things the image border cuts are not candidates while an uncut one is.
            cut = np.array([inst.cut_by_border for inst in scene.instances])
            uncut = on_object & ~cut[np.maximum(scene.instance_labels[rows], 0)]
            keep = uncut if np.any(uncut) else on_object
            rows, prior = rows[keep], prior[keep]
            if normals_cam is not None:
                normals_cam = np.asarray(normals_cam)[keep]
    pick = (_select(cloud, scene, rows, prior, params, cup_radius_m) if len(rows)
            else np.zeros(0, np.int64))
    rows, prior = rows[pick], prior[pick]
    num = len(rows)
    if num == 0:
        return VerifiedCandidates.empty(tuple(warnings))
    contacts = cloud.points_cam_m[rows].astype(np.float64)
    instance = scene.instance_labels[rows]
    base_normals = (np.asarray(normals_cam, dtype=np.float64)[pick] if normals_cam is not None
                    else -contacts / np.linalg.norm(contacts, axis=1, keepdims=True))
    towards = contact_coms(scene, instance, contacts) - contacts
    offsets = _tangent_offsets(base_normals, towards, params.refine_radius_m,
                               params.ring_points)
    tries = offsets.shape[1]
    surface = scene.surface or DepthSurface(cloud.depth_m, cloud.intrinsics, cloud.valid_mask)
    guess = (contacts[:, None, :] + offsets).reshape(-1, 3)
    pts, uv, ok = _surface_at(surface.depth_m, surface.rays, cloud.intrinsics, guess)
    owner = np.repeat(np.arange(num), tries)
    ok[::tries] = True  # the candidate itself is always tried
    pts[::tries], uv[::tries] = contacts, cloud.pixels_uv[rows]
    near = np.linalg.norm(pts - contacts[owner], axis=1) <= 1.5 * params.refine_radius_m
    same = scene.instance_at_pixels(uv) == instance[owner]
    # A try on the instance's rim cell may read the support just past the object.
    ok &= near & (same | (instance[owner] < 0)) & scene.above_floor(pts)
    ok[::tries] = True
    if exclude:
        ok &= ~excluded_mask(transform_points(cloud.T_base_cam, pts), exclude)
        ok[::tries] = True  # the candidates themselves are outside already
    idx = np.flatnonzero(ok)
    normals, sc = score_observed(surface, None, scene, pts[idx], instance[owner[idx]],
                                 cup_radius_m, params.suction, collision="none")
    if params.rim_on_objects_min > 0 and scene.instances:
        # A cup on an object's edge, its rim half on the support beside it, does not
        # verify, however flat the two look together (a thin object on a bin floor).
        on_object_try = instance[owner[idx]] >= 0
        share = rim_on_objects(scene, cloud.intrinsics, pts[idx][on_object_try],
                               normals[on_object_try], cup_radius_m, params.rim_samples)
        straddles = np.zeros(len(idx), dtype=bool)
        straddles[on_object_try] = share < params.rim_on_objects_min
        if np.any(straddles):
            sc = replace(sc, quality=np.where(straddles, 0.0, sc.quality))
    # Best try per candidate: highest quality, the earliest (the candidate itself) on
    # ties; the collision is checked only on the tries that could be it; no two
    # candidates on the same spot.
    best, hits, free = _distinct_best_tries(scene.obstacles, pts[idx], normals, owner[idx],
                                            sc.quality, prior, cup_radius_m, params)
    assert len(best) == num
    quality = free[best] * (1.0 - hits[best])
    # Where neither the verification nor the prior orders candidates, the wrench does:
    # nearer the centre of mass first, a cup body hitting the scene last.
    scores = _final_scores(quality, prior, params,
                           fallback=sc.wrench[best] * (1.0 - hits[best]))
    keep = quality > 0
    if params.drop_unverified and keep.any() and not keep.all():
        # Some candidate verifies: those that do not (no seal, a hopeless wrench, the cup
        # body hitting the scene) are not worth a try after it.
        best, rows, instance = best[keep], rows[keep], instance[keep]
        quality, scores, prior = quality[keep], scores[keep], prior[keep]
    return VerifiedCandidates(
        positions_cam_m=pts[idx][best],
        normals_cam=normals[best],
        pixels_uv=uv[idx][best],
        scores=scores,
        prior=prior,
        seal=sc.seal[best],
        wrench=sc.wrench[best],
        quality=quality,
        collision=hits[best] > 0.5,
        instance=instance,
        source_rows=rows,
        warnings=tuple(warnings),
    )


def _read_share(valid: np.ndarray, intrinsics: CameraIntrinsics, points_cam_m: np.ndarray,
                radius_m: float) -> np.ndarray:
    """(M,) share of the pixels within ``radius_m`` of each point (in front of the
    camera), projected at its depth, that hold a reading in ``valid`` (H, W); 1 for a
    point behind the camera or whose disc leaves the image."""
    h, w = valid.shape
    out = np.ones(len(points_cam_m))
    uv = project(points_cam_m, intrinsics).reshape(-1, 2)
    for i, ((u, v), z) in enumerate(zip(uv, points_cam_m[:, 2], strict=True)):
        if not (z > 0 and np.isfinite(u) and np.isfinite(v)):
            continue
        r = max(1, int(math.ceil(radius_m * intrinsics.fx / z)))
        u0, v0 = int(round(u)), int(round(v))
        if u0 - r < 0 or v0 - r < 0 or u0 + r >= w or v0 + r >= h:
            continue
        dv, du = np.mgrid[-r:r + 1, -r:r + 1]
        disc = du * du + dv * dv <= r * r
        out[i] = float(valid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1][disc].mean())
    return out


def unseen_centre_candidates(
    cloud: Cloud,
    scene: Scene,
    cup_radius_m: float,
    params: VerifyParams | None = None,
    *,
    mask: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
) -> VerifiedCandidates:
    """One candidate per group of fragments of an object the sensor read little of
    (``Instance.hole_group``): the point over the group's centre of mass with its holes
    at its top (``Instance.hole_top_cam_m``), the cup coming down against gravity,
    scored ``params.unseen_centre_score``. Where the readings around a shiny or dark
    lid are its edges only, every observed spot is far from its centre; this one is
    not, though nothing there verifies its seal (seal 0, prior 0; the wrench about the
    group's centre). Left out: a point whose pixels the sensor did read (more than
    ``params.unseen_centre_max_read`` of them within half a cup radius), a cup body
    hitting the observed scene, a point outside the request's ``mask`` (H, W) bool (its
    pixel) or ``workspace`` (min, max) base-frame box (as the observed candidates, which
    come from the cloud those bound; ``exclude`` spheres are ranking's, for every
    candidate). The candidate stands for the group's largest instance, and the
    ``params.unseen_centre_max`` groups with the largest such instances are considered."""
    params = params or VerifyParams()
    if params.unseen_centre_score <= 0 or cloud.intrinsics is None:
        return VerifiedCandidates.empty()
    members: dict[int, Instance] = {}
    for inst in scene.instances:
        if inst.hole_group < 0 or inst.hole_top_cam_m is None or inst.cut_by_border:
            continue
        kept = members.get(inst.hole_group)
        if kept is None or inst.num_cells > kept.num_cells:
            members[inst.hole_group] = inst
    if not members:
        return VerifiedCandidates.empty()
    chosen = sorted(members.values(), key=lambda inst: -inst.num_cells)
    chosen = chosen[: params.unseen_centre_max]
    points = np.stack([np.asarray(inst.hole_top_cam_m, np.float64) for inst in chosen])
    coms = np.stack([np.asarray(inst.hole_com_cam_m, np.float64) for inst in chosen])
    up = np.asarray(scene.up_cam, np.float64)
    approaches = np.tile(-up, (len(chosen), 1))
    frames = suction_frames(approaches)
    wrench = wrench_scores(points, approaches, coms, scene.gravity_cam, cup_radius_m,
                           params.suction, frames=frames)
    keep = points[:, 2] > 0
    if cloud.valid_mask is not None:
        keep &= _read_share(cloud.valid_mask, cloud.intrinsics, points,
                            0.5 * cup_radius_m) <= params.unseen_centre_max_read
    if scene.obstacles is not None and np.any(keep):
        keep[keep] = ~collision_mask(scene.obstacles, points[keep], approaches[keep],
                                     cup_radius_m, params.suction, frames=frames[keep])
    if workspace is not None:
        keep &= box_mask(transform_points(cloud.T_base_cam, points), workspace[0],
                         workspace[1])
    pixels = project(points, cloud.intrinsics).reshape(-1, 2)
    if mask is not None:
        keep &= pixels_in_mask(mask, pixels)
    if not np.any(keep):
        return VerifiedCandidates.empty()
    count = int(keep.sum())
    return VerifiedCandidates(
        positions_cam_m=points[keep],
        normals_cam=np.tile(up, (count, 1)),
        pixels_uv=pixels[keep],
        scores=np.full(count, params.unseen_centre_score),
        prior=np.zeros(count),
        seal=np.zeros(count),
        wrench=wrench[keep],
        quality=np.zeros(count),
        collision=np.zeros(count, bool),
        instance=np.array([inst.id for inst in chosen], np.int64)[keep],
        source_rows=np.full(count, -1, np.int64),
    )
