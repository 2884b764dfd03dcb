"""Procedural object families, 2-30 cm, generated deterministically from an object id.

Each family is a builder ``(rng) -> list of disjoint watertight trimesh parts``; the
asset for ``"<family>-<index>"`` is built from a generator seeded by (catalogue seed,
family, index), so an id always names the same geometry.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import numpy as np
import trimesh

from model_export.objects.asset import ObjectAsset, asset_from_parts

#: Smallest and largest overall object size (longest side), metres (issue 3).
MIN_SIZE_M = 0.02
MAX_SIZE_M = 0.30
#: Thinnest wall/plate we make, metres.
MIN_THICKNESS_M = 0.004
#: Angular resolution of round shapes (segments around the axis).
ROUND_SECTIONS = 48
#: Icosphere subdivision for spheres and ellipsoids (642 vertices).
SPHERE_SUBDIVISIONS = 3
#: Longest edge after subdividing a box that will be dented, as a fraction of its size.
DENT_EDGE_FRACTION = 1.0 / 30.0

Builder = Callable[[np.random.Generator], list[trimesh.Trimesh]]


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(np.exp(rng.uniform(np.log(low), np.log(high))))


def _box_extents(rng: np.random.Generator) -> np.ndarray:
    longest = _log_uniform(rng, 0.04, MAX_SIZE_M)
    # Aspect ratios from cube-like to stick-like.
    ratios = np.array([1.0, rng.uniform(0.15, 1.0), rng.uniform(0.1, 1.0)])
    return np.maximum(longest * ratios, MIN_SIZE_M)


def _box(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    return [trimesh.creation.box(extents=_box_extents(rng))]


def _plate(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    a = _log_uniform(rng, 0.05, MAX_SIZE_M)
    b = a * rng.uniform(0.3, 1.0)
    t = rng.uniform(MIN_THICKNESS_M, 0.015)
    if rng.random() < 0.4:
        # A round disc.
        return [trimesh.creation.cylinder(radius=a / 2, height=t, sections=ROUND_SECTIONS)]
    return [trimesh.creation.box(extents=(a, b, t))]


def _cylinder(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius = _log_uniform(rng, 0.01, 0.08)
    height = _log_uniform(rng, max(MIN_SIZE_M, 0.3 * radius), MAX_SIZE_M)
    return [trimesh.creation.cylinder(radius=radius, height=height, sections=ROUND_SECTIONS)]


def _ellipsoid(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius = _log_uniform(rng, MIN_SIZE_M / 2, 0.12)
    if rng.random() < 0.4:
        semi = np.full(3, radius)
    else:
        semi = radius * np.array([1.0, rng.uniform(0.4, 1.0), rng.uniform(0.3, 1.0)])
    sphere = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS)
    sphere.apply_scale(semi)
    return [sphere]


def _capsule(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius = _log_uniform(rng, 0.01, 0.05)
    length = rng.uniform(0.0, min(MAX_SIZE_M - 2 * radius, 6 * radius))
    return [trimesh.creation.capsule(height=length, radius=radius, count=[ROUND_SECTIONS, 16])]


def revolve_profile(radius_m: np.ndarray, z_m: np.ndarray, sections: int) -> trimesh.Trimesh:
    """Closed surface of revolution about +z of the profile (r_i, z_i), i = 0..n-1.

    The profile runs from bottom to top; both ends are closed with flat caps (a fan to a
    centre vertex on the axis), so the result is watertight and faces outward.
    """
    r = np.asarray(radius_m, np.float64)
    z = np.asarray(z_m, np.float64)
    n = len(r)
    theta = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    rings = np.concatenate(
        [np.column_stack([ring * r[i], np.full(sections, z[i])]) for i in range(n)]
    )
    bottom = len(rings)
    top = bottom + 1
    vertices = np.vstack([rings, [[0.0, 0.0, z[0]], [0.0, 0.0, z[-1]]]])
    faces = []
    j = np.arange(sections)
    jn = (j + 1) % sections
    for i in range(n - 1):
        a, b = i * sections + j, i * sections + jn
        c, d = (i + 1) * sections + j, (i + 1) * sections + jn
        faces.append(np.column_stack([a, b, d]))
        faces.append(np.column_stack([a, d, c]))
    faces.append(np.column_stack([np.full(sections, bottom), jn, j]))
    last = (n - 1) * sections
    faces.append(np.column_stack([np.full(sections, top), last + j, last + jn]))
    mesh = trimesh.Trimesh(vertices, np.vstack(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _bottle(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    height = _log_uniform(rng, 0.06, MAX_SIZE_M)
    body_r = min(height * rng.uniform(0.15, 0.35), 0.07)
    if rng.random() < 0.35:
        # A jar: wide body, short neck almost as wide as the body.
        neck_r = body_r * rng.uniform(0.7, 0.9)
        shoulder = rng.uniform(0.75, 0.9)
    else:
        neck_r = max(body_r * rng.uniform(0.2, 0.5), 0.008)
        shoulder = rng.uniform(0.45, 0.7)
    base_round = rng.uniform(0.0, 0.08)
    z = np.array([0.0, base_round, shoulder, shoulder + 0.12, 0.88, 1.0]) * height
    z[3] = min(z[3], 0.85 * height)
    r = np.array([body_r * 0.9, body_r, body_r, neck_r, neck_r, neck_r])
    # Smooth shoulder: a few extra points on a cosine blend.
    t = np.linspace(0, 1, 6)[1:-1]
    zs = z[2] + (z[3] - z[2]) * t
    rs = neck_r + (body_r - neck_r) * 0.5 * (1 + np.cos(np.pi * t))
    z = np.concatenate([z[:3], zs, z[3:]])
    r = np.concatenate([r[:3], rs, r[3:]])
    return [revolve_profile(r, z, ROUND_SECTIONS)]


def _ring(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    major = _log_uniform(rng, 0.02, 0.12)
    minor = major * rng.uniform(0.12, 0.45)
    return [
        trimesh.creation.torus(
            major_radius=major, minor_radius=minor, major_sections=ROUND_SECTIONS,
            minor_sections=24,
        )
    ]


def _box_at(extents: np.ndarray, centre: np.ndarray) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=extents, transform=trimesh.transformations.translation_matrix(centre)
    )


def _l_part(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    length = _log_uniform(rng, 0.05, MAX_SIZE_M)
    leg = length * rng.uniform(0.35, 1.0)
    width = max(length * rng.uniform(0.1, 0.35), MIN_SIZE_M / 2)
    depth = max(length * rng.uniform(0.05, 0.35), MIN_THICKNESS_M * 2)
    # Bar along x from 0..length, leg along y on top of the bar's first cell: disjoint.
    bar = _box_at(np.array([length, width, depth]), np.array([length / 2, width / 2, 0.0]))
    leg_box = _box_at(
        np.array([width, leg, depth]), np.array([width / 2, width + leg / 2, 0.0])
    )
    return [bar, leg_box]


def _t_part(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    length = _log_uniform(rng, 0.05, MAX_SIZE_M)
    stem = length * rng.uniform(0.4, 1.0)
    width = max(length * rng.uniform(0.1, 0.3), MIN_SIZE_M / 2)
    depth = max(length * rng.uniform(0.05, 0.3), MIN_THICKNESS_M * 2)
    bar = _box_at(np.array([length, width, depth]), np.array([0.0, width / 2, 0.0]))
    stem_box = _box_at(np.array([width, stem, depth]), np.array([0.0, width + stem / 2, 0.0]))
    return [bar, stem_box]


def _tool(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A handle (cylinder along x) with a head (box or disc) at one end, not overlapping."""
    handle_len = rng.uniform(0.06, 0.20)
    handle_r = rng.uniform(0.005, 0.018)
    rot_y = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    handle = trimesh.creation.cylinder(
        radius=handle_r, height=handle_len, sections=ROUND_SECTIONS,
        transform=trimesh.transformations.translation_matrix([handle_len / 2, 0, 0]) @ rot_y,
    )
    head_len = rng.uniform(0.015, 0.06)
    head_w = rng.uniform(2.5, 6.0) * handle_r
    if rng.random() < 0.5:
        head_h = max(rng.uniform(1.0, 2.5) * handle_r, MIN_THICKNESS_M)
        head = _box_at(
            np.array([head_len, head_w, head_h]), np.array([handle_len + head_len / 2, 0, 0])
        )
    else:
        head = trimesh.creation.cylinder(
            radius=head_w / 2, height=head_len, sections=ROUND_SECTIONS,
            transform=trimesh.transformations.translation_matrix(
                [handle_len + head_len / 2, 0, 0]
            ) @ rot_y,
        )
    return [handle, head]


def _convex_hull(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    size = _log_uniform(rng, 0.03, 0.25)
    semi = size / 2 * np.array([1.0, rng.uniform(0.3, 1.0), rng.uniform(0.2, 1.0)])
    count = int(rng.integers(8, 40))
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * rng.uniform(0.6, 1.0, size=(count, 1)) * semi
    return [trimesh.convex.convex_hull(points)]


def _bevelled_box(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    extents = _box_extents(rng)
    bevel = rng.uniform(0.05, 0.3) * extents.min()
    half = extents / 2
    corners = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                s = np.array([sx, sy, sz], np.float64)
                corner = s * half
                for axis in range(3):
                    p = corner.copy()
                    p[axis] -= s[axis] * bevel
                    corners.append(p)
    return [trimesh.convex.convex_hull(np.array(corners))]


def _dented_box(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    extents = _box_extents(rng)
    box = trimesh.creation.box(extents=extents)
    vertices, faces = trimesh.remesh.subdivide_to_size(
        box.vertices, box.faces, max_edge=float(extents.max() * DENT_EDGE_FRACTION)
    )
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    vertices = mesh.vertices.copy()
    half = extents / 2
    for _ in range(int(rng.integers(1, 4))):
        axis = int(rng.integers(3))
        sign = rng.choice([-1.0, 1.0])
        centre = rng.uniform(-0.6, 0.6, size=3) * half
        centre[axis] = sign * half[axis]
        radius = rng.uniform(0.15, 0.45) * min(extents[(axis + 1) % 3], extents[(axis + 2) % 3])
        dent_depth = min(rng.uniform(0.05, 0.25) * radius, 0.3 * extents[axis])
        on_face = np.abs(vertices[:, axis] - sign * half[axis]) < 1e-9
        rho = np.linalg.norm(np.delete(vertices - centre, axis, axis=1), axis=1)
        inside = on_face & (rho < radius)
        profile = (1.0 - (rho[inside] / radius) ** 2) ** 2
        vertices[inside, axis] -= sign * dent_depth * profile
    return [trimesh.Trimesh(vertices, mesh.faces, process=False)]


#: Procedural families by name.
FAMILIES: dict[str, Builder] = {
    "box": _box,
    "plate": _plate,
    "cylinder": _cylinder,
    "ellipsoid": _ellipsoid,
    "capsule": _capsule,
    "bottle": _bottle,
    "ring": _ring,
    "l_part": _l_part,
    "t_part": _t_part,
    "tool": _tool,
    "convex_hull": _convex_hull,
    "bevelled_box": _bevelled_box,
    "dented_box": _dented_box,
}


def object_rng(catalog_seed: int, family: str, index: int) -> np.random.Generator:
    """The generator that defines object ``<family>-<index>`` (stable across runs)."""
    family_key = zlib.crc32(family.encode("utf-8"))
    return np.random.default_rng([catalog_seed, family_key, index])


def procedural_object_id(family: str, index: int) -> str:
    return f"{family}-{index:04d}"


def make_procedural(family: str, index: int, catalog_seed: int) -> ObjectAsset:
    """Build procedural object ``<family>-<index>``; scaled down if over ``MAX_SIZE_M``."""
    if family not in FAMILIES:
        raise KeyError(f"unknown procedural family {family!r}; known: {sorted(FAMILIES)}")
    rng = object_rng(catalog_seed, family, index)
    parts = FAMILIES[family](rng)
    joined_extent = np.ptp(np.vstack([p.vertices for p in parts]), axis=0).max()
    if joined_extent > MAX_SIZE_M:
        for p in parts:
            p.apply_scale(MAX_SIZE_M / joined_extent)
    return asset_from_parts(procedural_object_id(family, index), family, parts)
