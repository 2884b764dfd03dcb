"""Scenes: objects resting on a table or in a bin, and the camera that looks at them.

Physics-free settling: an object is given one of its quasi-static stable poses
(``ObjectAsset.stable_poses``) and a random yaw, then dropped straight down (-z base)
until it first touches the support or an object already placed. The contact is found by
ray casting in both directions between dense surface samples of the falling object and
of the scene below it, so objects rest on each other without interpenetration (up to
the sample spacing, ``DROP_SAMPLE_SPACING_M``). An object that lands on another must
pass the static stability test: its centre of mass over the convex hull of its contact
points (``supported``); otherwise the drop is retried elsewhere. The pose itself stays the
stable pose on a flat surface (no tilting onto the object below).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from model_export.objects.asset import ObjectAsset
from model_export.objects.catalog import ObjectCatalog
from model_export.render.raycast import NO_HIT, Raycaster
from model_export.scenes.cameras import SENSOR_PRESETS, SensorPreset, random_camera_pose
from service.geometry.camera import CameraIntrinsics

#: Table slab: size (x, y) and thickness, metres.
TABLE_SIZE_M = (1.6, 1.2)
TABLE_THICKNESS_M = 0.04
#: Table top height in the base frame, metres (robot base on, below or above the table).
TABLE_HEIGHT_RANGE_M = (-0.15, 0.15)
#: Scene centre in the base frame (x in front of the robot, y to the side), metres.
SCENE_CENTRE_X_RANGE_M = (0.35, 0.70)
SCENE_CENTRE_Y_RANGE_M = (-0.30, 0.30)
#: Clutter objects are dropped within this radius of the centre on a table, metres.
CLUTTER_RADIUS_RANGE_M = (0.08, 0.20)
#: Objects per clutter scene (issue 3: 2 to 8).
CLUTTER_OBJECTS_RANGE = (2, 8)
#: Bin drops stay this fraction of the bin's half-extents from its centre.
BIN_INTERIOR_FRACTION = 0.6
#: Spacing of the surface samples used to find drop contacts, metres.
DROP_SAMPLE_SPACING_M = 0.004
#: Upper bound on drop samples per mesh (keeps big meshes cheap).
MAX_DROP_SAMPLES = 6000
#: Samples within this height of the first contact count as contacts (metres).
SUPPORT_CONTACT_TOL_M = 0.002
#: The centre of mass may overhang the contact hull by this much (metres).
SUPPORT_MARGIN_M = 0.003
#: Start height of a drop above everything already in the scene, metres.
DROP_CLEARANCE_M = 0.05
#: Tries per clutter object before giving up on it.
PLACEMENT_TRIES = 6
#: Objects whose top ends up this high above the support are rejected (towers).
MAX_STACK_HEIGHT_M = 0.40
#: Workspace box margin around the objects (x, y), metres, drawn per scene.
WORKSPACE_MARGIN_RANGE_M = (0.01, 0.08)
#: Workspace box: below the support top and above the tallest object, metres.
WORKSPACE_BELOW_M = 0.02
WORKSPACE_ABOVE_M = 0.10
#: Share of drawn objects that are real meshes (when the split has any).
REAL_MESH_SHARE = 0.25
#: Kinds of scene.
KINDS = ("single", "clutter", "mixed")
#: In "mixed" runs: share of single-object scenes, and of clutter scenes in a bin.
MIXED_SINGLE_FRACTION = 0.3
BIN_FRACTION = 0.5


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return R


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, spacing_m: float, max_count: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Area-uniform random points (K, 3) on a triangle mesh, about one per spacing^2
    (at most ``max_count``), plus every vertex. Same frame and units as ``vertices``."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    count = int(min(max_count, max(1, total / spacing_m**2)))
    if total <= 0:
        return np.asarray(vertices, np.float64)
    chosen = rng.choice(len(faces), size=count, p=area / total)
    a, b = rng.random(count), rng.random(count)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[chosen]
    pts = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    return np.vstack([pts, vertices])


@dataclass(eq=False)
class PlacedObject:
    """An object instance: ``T_base_obj`` (4, 4) places the asset in the base frame."""

    asset: ObjectAsset
    T_base_obj: np.ndarray

    @property
    def vertices_base_m(self) -> np.ndarray:
        R, t = self.T_base_obj[:3, :3], self.T_base_obj[:3, 3]
        return self.asset.vertices_m @ R.T + t

    @property
    def com_base_m(self) -> np.ndarray:
        return self.T_base_obj[:3, :3] @ self.asset.com_m + self.T_base_obj[:3, 3]


@dataclass(eq=False)
class Scene:
    """Everything needed to render and label one scene (base frame, metres).

    ``objects[i]`` has instance id i; ``supports`` are (vertices, faces) meshes of the
    table (and bin), instance id -1. ``mesh_list()`` gives objects then supports, the
    geometry order of ``Raycaster`` built by ``raycaster()``.
    """

    scene_id: str
    kind: str
    support: str
    objects: list[PlacedObject]
    supports: list[tuple[np.ndarray, np.ndarray]]
    support_top_z_m: float
    preset: SensorPreset
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray
    workspace_base_m: tuple[np.ndarray, np.ndarray]
    _raycaster: Raycaster | None = field(default=None, repr=False)

    def mesh_list(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(o.vertices_base_m, o.asset.faces) for o in self.objects] + list(self.supports)

    def raycaster(self) -> Raycaster:
        if self._raycaster is None:
            self._raycaster = Raycaster(self.mesh_list())
        return self._raycaster

    def instance_of_geometry(self, geometry: np.ndarray) -> np.ndarray:
        """Geometry index -> instance id (objects 0..n-1; supports and misses -1), int16."""
        g = np.asarray(geometry)
        return np.where((g >= 0) & (g < len(self.objects)), g, -1).astype(np.int16)


def compose_scene(
    objects: list[tuple[ObjectAsset, np.ndarray]],
    intrinsics: CameraIntrinsics,
    T_base_cam: np.ndarray,
    table_top_z_m: float = 0.0,
    table_centre_xy: np.ndarray | None = None,
    preset: SensorPreset = SENSOR_PRESETS[0],
    scene_id: str = "composed",
) -> Scene:
    """A scene of given objects at given poses ``T_base_obj`` (4, 4) on a table, seen by
    a given camera (for tests and hand-made scenes; no settling is done)."""
    placed = [PlacedObject(a, np.asarray(T, np.float64)) for a, T in objects]
    centre = (
        np.mean([p.T_base_obj[:2, 3] for p in placed], axis=0)
        if table_centre_xy is None else np.asarray(table_centre_xy, np.float64)
    )
    verts = np.vstack([p.vertices_base_m for p in placed])
    margin = WORKSPACE_MARGIN_RANGE_M[1]
    workspace = (
        np.array([*(verts[:, :2].min(axis=0) - margin), table_top_z_m - WORKSPACE_BELOW_M]),
        np.array([*(verts[:, :2].max(axis=0) + margin), verts[:, 2].max() + WORKSPACE_ABOVE_M]),
    )
    return Scene(
        scene_id=scene_id, kind="single" if len(placed) == 1 else "clutter", support="table",
        objects=placed, supports=[table_mesh(centre, table_top_z_m)],
        support_top_z_m=float(table_top_z_m), preset=preset, intrinsics=intrinsics,
        T_base_cam=np.asarray(T_base_cam, np.float64), workspace_base_m=workspace,
    )


def table_mesh(centre_xy: np.ndarray, top_z: float) -> tuple[np.ndarray, np.ndarray]:
    """A box slab with its top face at ``top_z`` (base frame), centred at ``centre_xy``."""
    hx, hy = TABLE_SIZE_M[0] / 2, TABLE_SIZE_M[1] / 2
    z0, z1 = top_z - TABLE_THICKNESS_M, top_z
    corners = np.array(
        [[x, y, z] for z in (z0, z1) for y in (-hy, hy) for x in (-hx, hx)], np.float64
    )
    corners[:, :2] += centre_xy
    faces = np.array(
        [
            [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
            [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],
        ],
        np.int32,
    )
    return corners, faces


class _Dropper:
    """Drops objects one by one onto what is already there (see module docstring)."""

    def __init__(self, supports: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator):
        self.rng = rng
        self.num_supports = len(supports)
        self.meshes = list(supports)
        self.samples = [
            sample_surface(v, f, DROP_SAMPLE_SPACING_M, MAX_DROP_SAMPLES, rng) for v, f in supports
        ]

    def drop(self, vertices_m: np.ndarray, faces: np.ndarray, local_samples: np.ndarray,
             T_start: np.ndarray) -> tuple[float, np.ndarray, bool] | None:
        """Drop the object at ``T_start`` straight down.

        Returns None if it never lands, else (fall distance in metres, (K, 2) xy of the
        contact samples after the fall, whether every contact is on the first support
        (the table or bin, where the stable pose alone guarantees it stays put)).
        """
        R, t = T_start[:3, :3], T_start[:3, 3]
        verts = vertices_m @ R.T + t
        own = local_samples @ R.T + t
        down = np.tile([0.0, 0.0, -1.0], (len(own), 1))
        hits = Raycaster(self.meshes).cast(own, down)
        ok = hits.geometry != NO_HIT
        fall = float(np.min(hits.t[ok], initial=np.inf))
        lo, hi = verts[:, :2].min(axis=0), verts[:, :2].max(axis=0)
        below = np.vstack(self.samples)
        owner = np.concatenate([np.full(len(x), k) for k, x in enumerate(self.samples)])
        inside = np.all((below[:, :2] >= lo) & (below[:, :2] <= hi), axis=1)
        up_t = np.full(len(below), np.inf)
        if np.any(inside):
            up = np.tile([0.0, 0.0, 1.0], (int(inside.sum()), 1))
            hits_up = Raycaster([(verts, faces)]).cast(below[inside], up)
            up_t[inside] = np.where(hits_up.geometry != NO_HIT, hits_up.t, np.inf)
            fall = min(fall, float(up_t.min()))
        if not np.isfinite(fall):
            return None
        near_own = ok & (hits.t <= fall + SUPPORT_CONTACT_TOL_M)
        near_below = up_t <= fall + SUPPORT_CONTACT_TOL_M
        contacts = np.vstack([own[near_own, :2], below[near_below, :2]])
        on_support = bool(
            np.all(hits.geometry[near_own] < self.num_supports)
            and np.all(owner[near_below] < self.num_supports)
        )
        return fall, contacts, on_support

    def add(self, vertices_m: np.ndarray, faces: np.ndarray, local_samples: np.ndarray,
            T: np.ndarray) -> None:
        R, t = T[:3, :3], T[:3, 3]
        self.meshes.append((vertices_m @ R.T + t, faces))
        self.samples.append(local_samples @ R.T + t)

    def top_z(self) -> float:
        return float(max(v[:, 2].max() for v, _ in self.meshes))


def supported(com_xy: np.ndarray, contacts_xy: np.ndarray,
              margin_m: float = SUPPORT_MARGIN_M) -> bool:
    """Whether the centre of mass (2,) lies over the convex hull of the contact points
    (K, 2), within ``margin_m``: the static stability test of a resting body."""
    pts = np.asarray(contacts_xy, np.float64)
    if len(pts) == 0:
        return False
    p = np.asarray(com_xy, np.float64)
    if len(pts) >= 3:
        try:
            hull = ConvexHull(pts)
        except QhullError:
            hull = None
        if hull is not None:
            # Facet equations: n . x + d <= 0 inside, with unit outward normals n.
            return bool(np.all(hull.equations[:, :2] @ p + hull.equations[:, 2] <= margin_m))
    # Collinear or tiny contact sets: distance to the nearest contact point.
    return bool(np.min(np.linalg.norm(pts - p, axis=1)) <= margin_m)


def draw_objects(pool: list[str], count: int, rng: np.random.Generator) -> list[str]:
    """``count`` object ids from ``pool`` with replacement; a real mesh (an id with a
    "/") with probability ``REAL_MESH_SHARE`` when the pool has any, so the few real
    objects are not drowned by the hundreds of procedural ones."""
    real = [o for o in pool if "/" in o]
    procedural = [o for o in pool if "/" not in o]
    out = []
    for _ in range(count):
        source = real if real and (not procedural or rng.random() < REAL_MESH_SHARE) else procedural
        out.append(source[int(rng.integers(len(source)))])
    return out


def _resting_pose(asset: ObjectAsset, rng: np.random.Generator) -> np.ndarray:
    """A stable pose (drawn by probability) with a random yaw: (4, 4), lowest point z = 0."""
    transforms, probs = asset.stable_poses()
    k = int(rng.choice(len(probs), p=probs))
    return _rot_z(rng.uniform(0, 2 * np.pi)) @ transforms[k]


def _place_objects(
    object_ids: list[str],
    catalog: ObjectCatalog,
    dropper: _Dropper,
    centre_xy: np.ndarray,
    spread_xy: np.ndarray,
    support_z: float,
    rng: np.random.Generator,
) -> list[PlacedObject]:
    placed: list[PlacedObject] = []
    for object_id in object_ids:
        asset = catalog.get(object_id)
        local = sample_surface(
            asset.vertices_m, asset.faces, DROP_SAMPLE_SPACING_M, MAX_DROP_SAMPLES, rng
        )
        for _ in range(PLACEMENT_TRIES):
            pose = _resting_pose(asset, rng)
            # Keep the centre of mass over the chosen spot.
            com_xy = (pose[:3, :3] @ asset.com_m + pose[:3, 3])[:2]
            xy = centre_xy + rng.uniform(-1.0, 1.0, 2) * spread_xy - com_xy
            z0 = dropper.top_z() + DROP_CLEARANCE_M
            T = _translation(np.array([xy[0], xy[1], z0])) @ pose
            landed = dropper.drop(asset.vertices_m, asset.faces, local, T)
            if landed is None:
                continue
            fall, contacts_xy, on_support = landed
            T = _translation(np.array([0.0, 0.0, -fall])) @ T
            com = T[:3, :3] @ asset.com_m + T[:3, 3]
            if not on_support and not supported(com[:2], contacts_xy):
                continue
            top = (asset.vertices_m @ T[:3, :3].T + T[:3, 3])[:, 2].max()
            if top - support_z > MAX_STACK_HEIGHT_M:
                continue
            dropper.add(asset.vertices_m, asset.faces, local, T)
            placed.append(PlacedObject(asset, T))
            break
    return placed


def _workspace(objects: list[PlacedObject], support_z: float, rng: np.random.Generator):
    verts = np.vstack([o.vertices_base_m for o in objects])
    margin = rng.uniform(*WORKSPACE_MARGIN_RANGE_M)
    lo = np.array([*(verts[:, :2].min(axis=0) - margin), support_z - WORKSPACE_BELOW_M])
    hi = np.array([*(verts[:, :2].max(axis=0) + margin), verts[:, 2].max() + WORKSPACE_ABOVE_M])
    return lo, hi


def make_scene(
    scene_id: str,
    kind: str,
    pool: list[str],
    catalog: ObjectCatalog,
    rng: np.random.Generator,
    presets: tuple[SensorPreset, ...] = SENSOR_PRESETS,
    clutter_objects: tuple[int, int] = CLUTTER_OBJECTS_RANGE,
) -> Scene:
    """A random scene of ``kind`` ("single", "clutter" or "mixed") from objects in ``pool``.

    Draws, in order: the concrete kind and support, table height and scene centre, the
    objects (with replacement from ``pool``; ``clutter_objects`` is the inclusive range
    of their number in clutter), their drops, the sensor and the camera (at the
    sensor's working distance). A clutter scene keeps at least one object even if
    others could not be placed.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "mixed":
        kind = "single" if rng.random() < MIXED_SINGLE_FRACTION else "clutter"
    support = "table"
    if kind == "clutter" and catalog.has_bin and rng.random() < BIN_FRACTION:
        support = "bin"
    table_z = rng.uniform(*TABLE_HEIGHT_RANGE_M)
    centre_xy = np.array(
        [rng.uniform(*SCENE_CENTRE_X_RANGE_M), rng.uniform(*SCENE_CENTRE_Y_RANGE_M)]
    )
    supports = [table_mesh(centre_xy, table_z)]
    if kind == "single":
        object_ids = draw_objects(pool, 1, rng)
        spread = np.zeros(2)
    else:
        n = int(rng.integers(clutter_objects[0], clutter_objects[1] + 1))
        object_ids = draw_objects(pool, n, rng)
        spread = np.full(2, rng.uniform(*CLUTTER_RADIUS_RANGE_M))
    if support == "bin":
        tote = catalog.bin()
        T_bin = _translation(
            np.array([centre_xy[0], centre_xy[1], table_z - tote.vertices_m[:, 2].min()])
        ) @ _rot_z(rng.uniform(0, 2 * np.pi))
        supports.append((tote.vertices_m @ T_bin[:3, :3].T + T_bin[:3, 3], tote.faces))
        half = BIN_INTERIOR_FRACTION * tote.extents_m[:2] / 2
        # Drops land in a base-aligned square of half-size h = min(half): its corners are
        # h * sqrt(2) from the centre, inside the bin's short half-extent for any yaw.
        spread = np.full(2, half.min())
    dropper = _Dropper(supports, rng)
    objects = _place_objects(object_ids, catalog, dropper, centre_xy, spread, table_z, rng)
    if not objects:
        raise RuntimeError(f"{scene_id}: no object could be placed")
    preset = presets[int(rng.integers(len(presets)))]
    intrinsics = preset.intrinsics(rng)
    target = np.array([*centre_xy, table_z + 0.5 * (dropper.top_z() - table_z)])
    if support == "bin":
        target[2] = table_z + 0.05
    T_base_cam = random_camera_pose(target, rng, distance_range_m=preset.working_distance_m)
    return Scene(
        scene_id=scene_id,
        kind=kind,
        support=support,
        objects=objects,
        supports=supports,
        support_top_z_m=float(table_z),
        preset=preset,
        intrinsics=intrinsics,
        T_base_cam=T_base_cam,
        workspace_base_m=_workspace(objects, table_z, rng),
    )
