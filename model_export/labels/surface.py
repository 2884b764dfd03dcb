"""Dense local samples of the TRUE scene surface around suction candidates.

The seal model needs a point in each of the 72 angular bins of the ring |rho - r| < 1 mm
(METHOD.md §7); random surface samples need ~8 points/mm^2 to fill every bin reliably.
Instead, for each contact we cast rays along the approach (against the true meshes) on
a polar grid in the cup's plane: rings just inside and outside the cup radius with
``RING_SAMPLES_PER_BIN`` rays per bin, a coarser disc inside the ring (for bumps rising
into the cup), and a sparse pattern from behind the contact for the collision cylinder.
Each ray returns the first true surface it meets, which is exactly what the cup meets
along that line. Every returned point lies on the true surface, so the samples of many
contacts can be pooled without corrupting any contact's score; ``LocalSurface`` gives
each contact its own samples, which is cheaper and sufficient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model_export.render.raycast import NO_HIT, Raycaster
from service.scoring.suction import SurfaceIndex

#: Angular bins of the seal ring (METHOD.md §7).
SEAL_RING_BINS = 72
#: Rays per ring bin on each sample ring.
RING_SAMPLES_PER_BIN = 2
#: Sample rings at r + these offsets (metres); the ring band is |rho - r| < 1 mm.
RING_OFFSETS_M = (-0.0009, 0.0009)
#: Radial and angular spacing of the disc samples inside the ring (metres).
DISC_SPACING_M = 0.002
#: Seal rays start this far in front of the contact along the outward normal (metres):
#: above the 5 mm "rises into the cup" limit, below the collision cylinder's start.
SEAL_RAY_START_M = 0.012
#: Collision cylinder along the approach behind the contact (METHOD.md §7), metres.
COLLISION_START_M = 0.01
COLLISION_END_M = 0.10
#: Collision rays start just beyond the cylinder's far end (metres).
COLLISION_RAY_START_M = COLLISION_END_M + 0.005
#: Collision rays: radii as fractions of the cup radius, and rays per radius.
COLLISION_RADII_FRACTIONS = (0.0, 0.5, 0.95)
COLLISION_RAYS_PER_RADIUS = 12


def _polar_pattern(cup_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Seal and collision sample offsets in the cup plane: (S, 2) and (C, 2) metres."""
    rings = []
    n_ring = SEAL_RING_BINS * RING_SAMPLES_PER_BIN
    # Half-step phase so samples sit inside bins, not on their edges.
    theta = (np.arange(n_ring) + 0.5) * (2 * np.pi / n_ring)
    for off in RING_OFFSETS_M:
        rho = cup_radius_m + off
        rings.append(np.column_stack([rho * np.cos(theta), rho * np.sin(theta)]))
    rings.append(np.zeros((1, 2)))
    rho = DISC_SPACING_M
    inner_limit = cup_radius_m + min(RING_OFFSETS_M) - 0.5 * DISC_SPACING_M
    while rho < inner_limit:
        n = max(6, int(np.ceil(2 * np.pi * rho / DISC_SPACING_M)))
        t = np.arange(n) * (2 * np.pi / n)
        rings.append(np.column_stack([rho * np.cos(t), rho * np.sin(t)]))
        rho += DISC_SPACING_M
    seal = np.vstack(rings)
    coll = []
    for frac in COLLISION_RADII_FRACTIONS:
        if frac == 0:
            coll.append(np.zeros((1, 2)))
            continue
        t = np.arange(COLLISION_RAYS_PER_RADIUS) * (2 * np.pi / COLLISION_RAYS_PER_RADIUS)
        coll.append(frac * cup_radius_m * np.column_stack([np.cos(t), np.sin(t)]))
    return seal, np.vstack(coll)


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (M, 3) each, orthogonal to the unit ``normals`` (M, 3)."""
    n = np.asarray(normals, np.float64)
    helper = np.where(np.abs(n[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return t1, t2


@dataclass(frozen=True)
class LocalSamples:
    """Samples of the true surface around M contacts.

    ``seal_points`` (K, 3) float64 are the seal-ray hits, grouped by contact:
    ``seal_points[offsets[i]:offsets[i + 1]]`` belong to contact i. ``obstacle_points``
    (L, 3) are hits at least ``COLLISION_START_M`` in front of the contact they were
    cast for, i.e. inside some cup body's reach (the only samples the collision check
    can use; keeping only those makes its query cheap).
    """

    contacts_m: np.ndarray
    seal_points: np.ndarray
    offsets: np.ndarray
    obstacle_points: np.ndarray


def local_surface_samples(
    raycaster: Raycaster,
    contacts_m: np.ndarray,
    normals: np.ndarray,
    cup_radius_m: float,
) -> LocalSamples:
    """Cast the seal and collision ray patterns of every contact (see module doc).

    Args:
        raycaster: the scene's true meshes.
        contacts_m: (M, 3) contact points on the true surface, metres.
        normals: (M, 3) unit outward true normals; the cup approaches along -normal.
        cup_radius_m: suction cup radius.
    """
    contacts = np.asarray(contacts_m, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    num = len(contacts)
    if num == 0:
        return LocalSamples(contacts, np.empty((0, 3)), np.zeros(1, np.int64), np.empty((0, 3)))
    t1, t2 = tangent_frames(n)
    seal, coll = _polar_pattern(cup_radius_m)
    out = []
    for pattern, start in ((seal, SEAL_RAY_START_M), (coll, COLLISION_RAY_START_M)):
        # origins (M, P, 3): contact + start * n + a * t1 + b * t2
        origins = (
            contacts[:, None, :]
            + start * n[:, None, :]
            + pattern[None, :, 0, None] * t1[:, None, :]
            + pattern[None, :, 1, None] * t2[:, None, :]
        ).reshape(-1, 3)
        dirs = np.broadcast_to(-n[:, None, :], (num, len(pattern), 3)).reshape(-1, 3)
        hits = raycaster.cast(origins, dirs)
        ok = hits.geometry != NO_HIT
        t = np.where(ok, hits.t, 0.0)
        pts = origins + dirs * t[:, None]
        # A first hit on a face looking the way the ray goes means the ray started
        # inside a solid: the solid fills the cup body there, so its origin is an
        # obstacle (hits beyond it would miss a solid taller than the ray's start).
        inside = ok & (np.sum(hits.normals * dirs, axis=1) > 0)
        obstacle = (ok & (start - t >= COLLISION_START_M)) | inside
        out.append((pts, ok, np.where(inside[:, None], origins, pts)[obstacle]))
    seal_pts, seal_ok, seal_obstacles = out[0]
    counts = seal_ok.reshape(num, -1).sum(axis=1)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    obstacles = np.vstack([seal_obstacles, out[1][2]])
    return LocalSamples(contacts, seal_pts[seal_ok], offsets, obstacles)


class LocalSurface:
    """The true surface as seen by each contact's own samples (a scorer ``Surface``).

    A query whose centres are exactly the sampled contacts, in order (how the seal
    check asks), returns for centre i the points of contact i's own ray pattern within
    the radius: every one a true surface point, and all the cup can meet, without the
    neighbouring contacts' samples that would multiply the work. Any other query is
    answered from all samples pooled in a KD-tree, which is always correct.
    """

    def __init__(self, samples: LocalSamples) -> None:
        self.samples = samples
        self._pooled: SurfaceIndex | None = None

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        centres = np.asarray(centres_m, np.float64).reshape(-1, 3)
        s = self.samples
        if centres.shape != s.contacts_m.shape or not np.array_equal(centres, s.contacts_m):
            if self._pooled is None:
                self._pooled = SurfaceIndex(s.seal_points)
            return self._pooled.neighbourhoods(centres, radius_m)
        owner = np.repeat(np.arange(len(centres), dtype=np.int64), np.diff(s.offsets))
        d = s.seal_points - centres[owner]
        near = np.einsum("ij,ij->i", d, d) <= radius_m * radius_m
        return owner[near], s.seal_points[near]

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> None:
        # Two rays per ring bin: dense enough for the model as stated.
        return None

    def view_stretch(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
        # Never asked (no spacing is reported); mesh samples have no viewpoint.
        return np.ones(len(centres_m))
