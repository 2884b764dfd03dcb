"""Dense local samples of the TRUE scene surface around suction candidates.

The seal model needs a point in each of the 72 angular bins of the ring |rho - r| < 1 mm
(METHOD.md §7); random surface samples need ~8 points/mm^2 to fill every bin reliably.
Instead, for each contact we cast rays along the approach (against the true meshes) on
a polar grid in the cup's plane: rings just inside and outside the cup radius with
``RING_SAMPLES_PER_BIN`` rays per bin, a coarser disc inside the ring (for bumps rising
into the cup), and a sparse pattern from behind the contact for the collision cylinder.
Each ray returns the first true surface it meets, which is exactly what the cup meets
along that line. Every returned point lies on the true surface, so the samples of many
contacts can be pooled into one surface without corrupting any contact's score.
"""

from __future__ import annotations

import numpy as np

from model_export.render.raycast import NO_HIT, Raycaster

#: Angular bins of the seal ring (METHOD.md §7).
SEAL_RING_BINS = 72
#: Rays per ring bin on each sample ring.
RING_SAMPLES_PER_BIN = 2
#: Sample rings at r + these offsets (metres); the ring band is |rho - r| < 1 mm.
RING_OFFSETS_M = (-0.0006, 0.0, 0.0006)
#: Radial spacing of the inner disc samples (metres) and their angular spacing (metres).
DISC_SPACING_M = 0.002
#: Seal rays start this far in front of the contact along the outward normal (metres):
#: above the 5 mm "rises into the cup" limit, below the collision cylinder's start.
SEAL_RAY_START_M = 0.012
#: Collision cylinder along the approach behind the contact (METHOD.md §7), metres.
COLLISION_START_M = 0.01
COLLISION_END_M = 0.10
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


def local_surface_samples(
    raycaster: Raycaster,
    contacts_m: np.ndarray,
    normals: np.ndarray,
    cup_radius_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """True-surface samples around each contact, same frame as the scene, metres.

    Args:
        raycaster: the scene's true meshes.
        contacts_m: (M, 3) contact points on the true surface.
        normals: (M, 3) unit outward true normals; the cup approaches along -normal.
        cup_radius_m: suction cup radius.

    Returns:
        ``seal_points`` (K, 3) float64: the surface under each cup (seal rays), and
        ``obstacle_points`` (L, 3) float64: hits at least ``COLLISION_START_M`` in front
        of the contact they were cast for, i.e. inside some cup body's reach. Keeping
        only those makes the collision query cheap; a contact's own rays find whatever
        enters its own cylinder.
    """
    contacts = np.asarray(contacts_m, np.float64)
    if len(contacts) == 0:
        return np.empty((0, 3)), np.empty((0, 3))
    n = np.asarray(normals, np.float64)
    t1, t2 = tangent_frames(n)
    seal, coll = _polar_pattern(cup_radius_m)
    out = []
    for pattern, start in ((seal, SEAL_RAY_START_M), (coll, COLLISION_END_M + 0.005)):
        # origins (M, P, 3): contact + start * n + a * t1 + b * t2
        origins = (
            contacts[:, None, :]
            + start * n[:, None, :]
            + pattern[None, :, 0, None] * t1[:, None, :]
            + pattern[None, :, 1, None] * t2[:, None, :]
        )
        dirs = np.broadcast_to(-n[:, None, :], origins.shape).reshape(-1, 3)
        hits = raycaster.cast(origins.reshape(-1, 3), dirs)
        ok = hits.geometry != NO_HIT
        height = start - np.where(ok, hits.t, np.inf)
        pts = origins.reshape(-1, 3) + dirs * np.where(ok, hits.t, 0.0)[:, None]
        out.append((pts[ok], pts[ok & (height >= COLLISION_START_M)]))
    seal_points = out[0][0]
    obstacle_points = np.vstack([out[0][1], out[1][1]])
    return seal_points, obstacle_points
