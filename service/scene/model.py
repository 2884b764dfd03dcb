"""The scene model: support, "up", region of interest and object instances of one frame.

One pure function, ``build_scene(cloud, params)``, computed once per request by the
predictor and handed unchanged to whichever policy runs, to candidate verification and
to the evaluation. Steps 1 to 5 and each cloud row's instance are computed at once;
the per-instance part of step 6 and the observed surfaces on first use
(``Scene.complete``), so that the learned policy can build them while its network
runs. It works on a strided copy of the depth image (the "grid"), where neighbours are
known from the image structure, so no KD-tree over the cloud is needed:

1. Grid points and normals: every ``stride``-th reading, back-projected; normals by
   central differences, invalid across depth discontinuities.
2. Support: RANSAC over the grid points. Hypotheses are planes facing the camera with
   almost nothing below them; with ``camera_to_base`` known they must be within
   ``support_max_tilt_deg`` of base +z and the largest wins; without it, among the
   planes holding at least half of the largest one's points, the one whose normal points
   most toward image-up wins (a table seen obliquely beats the wall behind it).
3. Up: base +z when extrinsics are given (with a warning when the support's normal
   disagrees by more than ``up_disagreement_deg``); else the support's normal; else the
   camera's -y. Both fallbacks say so in a warning.
4. Region of interest: points between ``min_height_m`` and ``max_height_m`` above the
   support, whose foot on the support lies inside the support's observed extent (the
   convex hull of its inliers, shrunk by ``extent_margin_m``): walls, background, a tote
   rim and things hanging over the scene are not candidates. With no support in view but
   up known from extrinsics, a container's walls (steep planes with almost nothing
   behind them) and what lies behind them are left out instead.
5. Instances: 4-connected components of the ROI grid, linked where two neighbours are
   close in 3-D and their normals do not meet at a concave crease (two objects touching,
   an object against a wall) -- convex edges, such as a box's, keep one object whole.
6. Per instance: its cloud rows, an estimated centre of mass (the visible surface
   extruded down to the support, on a grid in the support plane), its extent, and
   whether the image border cuts it. An instance the sensor read little of (at least
   ``UNSEEN_HOLE_FRACTION`` of its cells next to missing depth: a shiny or dark
   surface) also gets the centre of the holes it borders and the other such fragments
   across them, each hole cell a column up to the fragments' top (``hole_com_cam_m``):
   what is missing there is most likely the rest of the same object. Where the frame's
   readings come in a lattice (a sensor whose depth is registered into a larger image
   leaves every fourth or fifth pixel row and column unread), "missing" is what the
   observed surface's hole filling leaves unread: a grid row in step with the lattice
   reads nothing, though the object there was read.

The steps that are one pass over many cells or pixels (the grid's normals, RANSAC's
votes, the components' links and labels, the flat-instance ring, the pixel-to-instance
lookup, the observed surface's smoothing) are compiled loops (numba), each written to
give what its array formulation gave, bit for bit (the tests keep those formulations
as references).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cache, cached_property

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from service.compiled import compiled
from service.geometry.camera import strided_rays, valid_depth_mask
from service.geometry.plane import Plane, fit_plane_lstsq
from service.geometry.preprocess import Cloud
from service.geometry.transform import transform_points
from service.scene.components import connected_labels
from service.scoring.suction import DepthSurface

WARN_UP_FROM_PLANE = (
    "camera_to_base not given: answering in the camera frame, with gravity taken "
    "against the normal of the dominant support plane"
)
WARN_UP_FROM_CAMERA = (
    "camera_to_base not given and no dominant support plane found: answering in the "
    "camera frame, with gravity assumed along the camera's +y (image down)"
)
WARN_NO_SUPPORT = (
    "no support plane (table or bin floor) in view: every surface is a candidate and "
    "centres of mass are estimated from what is visible"
)
WARN_NOTHING_ON_SUPPORT = (
    "nothing stands on the support plane within the height band: the plane itself is "
    "taken as the object"
)

_CAMERA_UP = np.array([0.0, -1.0, 0.0])
#: An instance with at least this share of its grid cells next to missing depth
#: (``Instance.hole_fraction``) is one the sensor read little of (``Instance.unseen``).
#: Chosen on the transfer evaluation's tuning scenes: of the learned answers whose best
#: grasp lies on such an object, a third succeed; of the others, 89 %.
UNSEEN_HOLE_FRACTION = 0.4
#: Support inliers the extent's convex hull is computed from at most.
HULL_SUBSAMPLE = 1500
#: Points tested against the hull's faces per block (bounds the (block, faces) matrix).
CONTAINS_BLOCK = 65536
#: Grazing-angle cap of the link reach: up to 1 / 0.25 = 4 times the straight-on reach.
MIN_SLANT_COS = 0.25
_BASE_UP = np.array([0.0, 0.0, 1.0])
#: Half-width in grid cells of the obstacle windows a collision query gathers before it
#: strides: a cup body about 5 cm across, 25 cm from the camera, at the default grid.
OBSTACLE_WINDOW_SAMPLES = 32


@dataclass(frozen=True)
class SceneParams:
    """Knobs of the scene model; metres and degrees."""

    #: Grid spacing in pixels at 640 columns; scaled with the image width.
    stride_px_at_640: int = 4
    support_distance_m: float = 0.006
    support_max_tilt_deg: float = 30.0
    support_min_fraction: float = 0.08
    #: A plane with more than this fraction of the frame beneath it is not a support.
    support_max_below_fraction: float = 0.05
    #: With extrinsics the tilt limit already says "floor"; what lies below it may be
    #: more (a shelf seen from outside shows the level beneath).
    support_max_below_fraction_up_known: float = 0.15
    ransac_iterations: int = 256
    ransac_subsample: int = 2000
    #: Without extrinsics, planes with at least this share of the best one's inliers
    #: compete on how much their normal points toward image-up.
    support_compete_fraction: float = 0.5
    up_disagreement_deg: float = 20.0
    #: Height band of the region of interest above the support.
    min_height_m: float = 0.008
    max_height_m: float = 0.35
    #: A point's foot must lie this far inside the support's observed extent.
    extent_margin_m: float = 0.03
    #: Neighbours are linked when closer than this many grid spacings (or the floor).
    link_spacings: float = 2.5
    link_min_m: float = 0.01
    #: A crease concave by more than this angle separates two segments.
    concave_tolerance_deg: float = 20.0
    #: Depth jump between central-difference neighbours that invalidates a normal.
    discontinuity_m: float = 0.015
    #: Bin walls: steep planes (more than ``wall_min_tilt_deg`` from up) holding at least
    #: ``wall_min_fraction`` of the valid cells, rising at least ``wall_min_rise_m`` from
    #: near the support over at least ``wall_min_span_m``; their points and everything
    #: behind them (seen from the camera) are not candidates. Up to ``max_walls``.
    wall_min_tilt_deg: float = 50.0
    wall_min_fraction: float = 0.02
    wall_min_rise_m: float = 0.05
    wall_min_span_m: float = 0.15
    wall_distance_m: float = 0.012
    #: A wall has at most ``support_max_below_fraction`` of the support's inliers behind
    #: it (a box's side face has the table behind it too). One spanning at least
    #: ``wall_spanning_fraction`` of the support's extent along itself (a shelf bin's
    #: divider, front to back) may have up to ``wall_spanning_max_behind_fraction``: the
    #: next bin's floor, level with this one's, seen past the divider's front edge.
    wall_spanning_fraction: float = 0.6
    wall_spanning_max_behind_fraction: float = 0.10
    max_walls: int = 4
    wall_ransac_iterations: int = 128
    #: With no support in view but up known from extrinsics (a shelf bin whose floor the
    #: sensor does not read), a container's walls are the steep planes with the scene in
    #: front of them: at most ``floorless_wall_max_behind_fraction`` of the valid cells
    #: behind (the next bin, seen past a divider) and at least
    #: ``floorless_wall_min_front_fraction`` in front.
    floorless_wall_max_behind_fraction: float = 0.15
    floorless_wall_min_front_fraction: float = 0.25
    #: Neighbours whose normals are unknown (next to a hole or an edge) are linked only
    #: when closer than this many grid spacings.
    link_spacings_unknown: float = 1.5
    #: An instance with a cell this close to the image border (share of the image size)
    #: is cut by it.
    border_band_fraction: float = 0.03
    #: Cells above the support closer than this belong to the same thing when deciding
    #: what the image border cuts.
    cut_link_m: float = 0.02
    #: Holes up to this many cells wide (minus one) are bridged between close cells.
    hole_bridge_cells: int = 4
    #: The observed surface the cup is judged on is averaged over a (2r+1)^2 pixel
    #: window (r = this) where the window holds no edge (depth span under the step).
    surface_smoothing_px: int = 1
    smoothing_max_step_m: float = 0.008
    #: A pixel with no reading is filled with the mean of its window's readings where
    #: at least this many of them agree (``smoothed_depth``); None: holes stay holes.
    hole_fill_min_readings: int | None = 3
    #: A frame whose readings come in a lattice (depth registered into a larger image:
    #: every fourth or fifth pixel row and column unread between readings) leaves at
    #: least this share of its pixels between two readings unread, along its rows or its
    #: columns; a camera's own dropouts leave a few per cent (the real frames: the
    #: shelf's 42 to 54 %, the others under 0.3 %; the evaluation's 420 scenes per sensor
    #: model: 5.6 % at most with the second, 1.2 % with the training ones). There, what
    #: the observed surface's hole filling closes counts as read for an instance's
    #: outline and holes (``Instance.hole_fraction``).
    lattice_unread_share: float = 0.15
    #: Components with fewer grid cells are noise, not objects.
    min_instance_cells: int = 20
    #: An instance must rise this much above the cells around it (a ring this many cells
    #: wide): a bin floor sagging or ridged past ``min_height_m`` is not an object.
    min_prominence_m: float = 0.008
    prominence_ring_cells: int = 2
    #: Cell of the support-plane raster used for the extruded centre of mass.
    com_cell_m: float = 0.005
    #: The centre of mass is this blend of the footprint box's centre (1) and the
    #: extruded visible surface's (0).
    com_box_weight: float = 0.0
    #: A fragment group with its holes (``Instance.hole_com_cam_m``) wider than this on
    #: the support is not one object's missing part (a hole opening onto the background).
    hole_group_max_extent_m: float = 0.3
    ransac_seed: int = 0


@dataclass(frozen=True)
class Instance:
    """One object of the scene (class-agnostic).

    ``rows`` (K,) int64 rows of the cloud; ``com_cam_m`` / ``com_base_m`` (3,) float64
    estimated centre of mass; ``extent_m`` (3,) float64 width and depth on the support
    and height above it; ``cut_by_border``: the image border crops it; ``num_cells``
    grid cells it covers; ``hole_fraction``: share of its cells next to missing depth
    (in a lattice frame, next to what the hole filling leaves unread);
    ``group_com_cam_m`` the centre of mass of it and the instances it touches.
    """

    id: int
    rows: np.ndarray
    com_cam_m: np.ndarray
    com_base_m: np.ndarray
    extent_m: np.ndarray
    cut_by_border: bool
    num_cells: int
    hole_fraction: float
    #: Centre of mass of this instance together with every instance touching it (the
    #: same as ``com_cam_m`` when it touches none): where the centre would be if the
    #: segmentation had split one object.
    group_com_cam_m: np.ndarray | None = None
    #: For an ``unseen`` instance, the centre of mass of it, the holes it borders (none
    #: touching the image border) and the other unseen instances bordering them, each
    #: hole cell a column up to the fragments' top: where the centre would be if the
    #: holes were the rest of the object. None otherwise, or where that is wider than
    #: ``SceneParams.hole_group_max_extent_m``.
    hole_com_cam_m: np.ndarray | None = None
    #: With ``hole_com_cam_m``: the point over that centre at the group's top (its
    #: highest fragment), where a cup coming down would meet the object; and the
    #: group's index (-1: none), the same for every instance of one group.
    hole_top_cam_m: np.ndarray | None = None
    hole_group: int = -1

    @property
    def unseen(self) -> bool:
        """The sensor read little of it: ``hole_fraction`` >= ``UNSEEN_HOLE_FRACTION``."""
        return self.hole_fraction >= UNSEEN_HOLE_FRACTION


@dataclass(frozen=True)
class InstanceCentres:
    """Each instance's estimated centre of mass and extent, row k for instance k:
    ``com_cam_m`` / ``com_base_m`` (num, 3) float64, ``extent_m`` (num, 3) float64 (as
    ``Instance``). The first part of the per-instance model, built on its own: what the
    network's object context needs (``service.scene.context``), so a policy can build it
    before the network and the rest while the network runs."""

    com_cam_m: np.ndarray
    com_base_m: np.ndarray
    extent_m: np.ndarray


@dataclass(frozen=True)
class SceneObjects:
    """The per-instance part of a scene: ``instances``; ``obstacles``, every grid
    reading queried through the grid for collision checks; ``surface``, the observed
    surface the cup is judged on."""

    instances: tuple[Instance, ...]
    obstacles: DepthSurface | None
    surface: DepthSurface | None


@dataclass(frozen=True)
class Scene:
    """What ``build_scene`` found in one frame. Per-row arrays are over the cloud's rows.

    ``up_cam`` (3,) unit, camera frame, against gravity; ``up_source`` "extrinsics",
    "support" or "camera"; ``support`` the support plane in the camera frame (normal
    along up) or None; ``height_m`` (N,) float32 height above the support (NaN without
    one); ``roi`` (N,) bool; ``instance_labels`` (N,) int64 (-1: not on an object);
    ``grid_labels`` (h, w) int64 instance of each grid cell (-1 none) with
    ``grid_stride`` its pixel spacing; ``warnings``. ``instances``, ``obstacles`` and
    ``surface`` are the per-instance part, built on first use or by ``complete``.
    """

    up_cam: np.ndarray
    up_source: str
    support: Plane | None
    height_m: np.ndarray
    roi: np.ndarray
    instance_labels: np.ndarray
    grid_labels: np.ndarray
    grid_stride: int
    warnings: tuple[str, ...]
    #: Lowest height above the support of the region of interest; None where the ROI
    #: has no floor (no support, or the support itself taken as the object).
    roi_min_height_m: float | None = None
    #: Builds the per-instance part on first use (``complete``); None: no instances,
    #: no surfaces (the probe ``build_scene`` makes for its own lookups).
    objects_builder: Callable[[], SceneObjects] | None = field(
        default=None, repr=False, compare=False)
    #: Builds ``centres`` on first use (``objects_builder`` uses it too); None: none.
    centres_builder: Callable[[], InstanceCentres] | None = field(
        default=None, repr=False, compare=False)

    @cached_property
    def centres(self) -> InstanceCentres:
        """Every instance's estimated centre of mass and extent (``InstanceCentres``),
        without the rest of the per-instance part."""
        if self.centres_builder is None:
            return InstanceCentres(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
        return self.centres_builder()

    @cached_property
    def _objects(self) -> SceneObjects:
        if self.objects_builder is None:
            return SceneObjects((), None, None)
        return self.objects_builder()

    @property
    def instances(self) -> tuple[Instance, ...]:
        return self._objects.instances

    @property
    def obstacles(self) -> DepthSurface | None:
        """Every grid reading (raw, not smoothed) queried through the grid, for
        collision checks."""
        return self._objects.obstacles

    @property
    def surface(self) -> DepthSurface | None:
        """The observed surface (full-resolution depth) the cup is judged on."""
        return self._objects.surface

    def complete(self) -> Scene:
        """Build the per-instance part now (it is built on first use otherwise): each
        instance's rows, centre of mass, extent and border cut, and the obstacle and
        observed surfaces. What the candidates are drawn from (``candidate_rows``,
        ``instance_labels``, ``height_m``, ``up_cam``) is known without it, so a policy
        can start its network on them and complete the scene while the network runs.
        Returns the scene."""
        _ = self._objects
        return self

    @property
    def gravity_cam(self) -> np.ndarray:
        return -self.up_cam

    def above_floor(self, points_cam_m: np.ndarray) -> np.ndarray:
        """(M,) bool: camera-frame points (M, 3) above the region of interest's floor
        (``roi_min_height_m`` over the support; all True where it has none): on a thing
        standing on the support, not on the support beside it."""
        points = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
        if self.support is None or self.roi_min_height_m is None:
            return np.ones(len(points), dtype=bool)
        return self.support.signed_distance(points) > self.roi_min_height_m

    def candidate_rows(self, min_rows: int = 1) -> np.ndarray:
        """Cloud rows a policy draws its candidates from: the instances' rows; where
        they are fewer than ``min_rows``, the region of interest's (a thing too broken
        up by holes to make an instance is still above the support, the table beside
        it is not); where those are too, none."""
        for pool in (self.instance_labels >= 0, self.roi):
            rows = np.flatnonzero(pool)
            if len(rows) >= min_rows:
                return rows
        return np.zeros(0, dtype=np.int64)

    def instance_at_pixels(self, pixels_uv: np.ndarray) -> np.ndarray:
        """(M,) int64 instance id at each pixel (M, 2): that of the nearest of the four
        surrounding grid cells that has one (-1: none), so a pixel on an object's rim
        is not given the background just past it."""
        uv = np.ascontiguousarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
        return _instance_at(uv, np.ascontiguousarray(self.grid_labels, dtype=np.int64),
                            float(self.grid_stride))


@compiled
def _instance_at(uv: np.ndarray, labels: np.ndarray, stride: float) -> np.ndarray:
    """``Scene.instance_at_pixels`` over the grid's ``labels`` (h, w): the nearest cell's
    label; where it has none but a cell of its 8-neighbourhood has one, the label of
    the nearest of the four cells around the pixel that has one (the first on ties,
    floor before ceiling, column before row)."""
    h, w = labels.shape
    out = np.full(uv.shape[0], -1, dtype=np.int64)
    for i in range(uv.shape[0]):
        if not (np.isfinite(uv[i, 0]) and np.isfinite(uv[i, 1])):
            continue
        gu, gv = uv[i, 0] / stride, uv[i, 1] / stride
        # Clipped as floats: a pixel far off the image must not overflow an integer.
        col = int(min(max(np.rint(gu), 0.0), w - 1.0))
        row = int(min(max(np.rint(gv), 0.0), h - 1.0))
        best = labels[row, col]
        if best < 0:
            near = False
            for r in range(max(row - 1, 0), min(row + 2, h)):
                for c in range(max(col - 1, 0), min(col + 2, w)):
                    near = near or labels[r, c] >= 0
            if near:
                best_d = np.inf
                for cu in (np.floor(gu), np.ceil(gu)):
                    for cv in (np.floor(gv), np.ceil(gv)):
                        lab = labels[int(min(max(cv, 0.0), h - 1.0)),
                                     int(min(max(cu, 0.0), w - 1.0))]
                        du, dv = cu - gu, cv - gv
                        d = du * du + dv * dv
                        if lab >= 0 and d < best_d:
                            best, best_d = lab, d
        out[i] = best
    return out


@dataclass(frozen=True)
class _Grid:
    points: np.ndarray  # (h, w, 3) float64, NaN where no reading
    valid: np.ndarray  # (h, w) bool
    normals: np.ndarray  # (h, w, 3) float64 toward the camera, 0 where invalid
    normal_ok: np.ndarray  # (h, w) bool
    stride: int


def _distance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Euclidean distance along the last axis (NaN where either point is missing)."""
    d = p - q
    return np.sqrt(np.einsum("...i,...i->...", d, d))


def grid_stride(width: int, params: SceneParams) -> int:
    return max(1, int(round(params.stride_px_at_640 * width / 640.0)))


def _grid(cloud: Cloud, params: SceneParams) -> _Grid:
    assert cloud.depth_m is not None and cloud.intrinsics is not None
    s = grid_stride(cloud.intrinsics.width, params)
    depth = np.asarray(cloud.depth_m)[::s, ::s].astype(np.float64)
    valid = (np.asarray(cloud.valid_mask)[::s, ::s] if cloud.valid_mask is not None
             else np.isfinite(depth) & (depth > 0))
    z = np.where(valid, depth, np.nan)
    points = strided_rays(cloud.intrinsics, s) * z[..., None]
    normals, ok = _grid_normals(points, z, float(params.discontinuity_m))
    return _Grid(points, valid, normals, ok, s)


@compiled
def _grid_normals(points: np.ndarray, z: np.ndarray, discontinuity_m: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """((h, w, 3) unit normals toward the camera, 0 where unknown; (h, w) bool known)
    of the grid's points (h, w, 3) (NaN where no reading), depths ``z`` (h, w): the
    cross product of the central differences along the row and the column, known where
    it is finite and non-zero and no neighbour's depth steps by more than
    ``discontinuity_m`` (the border cells, lacking a neighbour, are unknown)."""
    h, w = z.shape
    normals = np.zeros((h, w, 3))
    ok = np.zeros((h, w), dtype=np.bool_)
    for i in range(1, h - 1):
        for j in range(1, w - 1):
            # Every neighbour's depth within the step (False for a missing one).
            zc = z[i, j]
            if not (abs(z[i, j + 1] - zc) <= discontinuity_m
                    and abs(zc - z[i, j - 1]) <= discontinuity_m
                    and abs(z[i + 1, j] - zc) <= discontinuity_m
                    and abs(zc - z[i - 1, j]) <= discontinuity_m):
                continue
            a0 = points[i, j + 1, 0] - points[i, j - 1, 0]
            a1 = points[i, j + 1, 1] - points[i, j - 1, 1]
            a2 = points[i, j + 1, 2] - points[i, j - 1, 2]
            b0 = points[i + 1, j, 0] - points[i - 1, j, 0]
            b1 = points[i + 1, j, 1] - points[i - 1, j, 1]
            b2 = points[i + 1, j, 2] - points[i - 1, j, 2]
            n0 = a1 * b2 - a2 * b1
            n1 = a2 * b0 - a0 * b2
            n2 = a0 * b1 - a1 * b0
            if not (np.isfinite(n0) and np.isfinite(n1) and np.isfinite(n2)):
                continue
            norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if not norm > 0:
                continue
            n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
            # Toward the camera at the origin.
            sign = -1.0 if (n0 * points[i, j, 0] + n1 * points[i, j, 1]
                            + n2 * points[i, j, 2]) > 0 else 1.0
            normals[i, j, 0], normals[i, j, 1], normals[i, j, 2] = n0 * sign, n1 * sign, n2 * sign
            ok[i, j] = True
    return normals, ok


@compiled
def _plane_votes(dist: np.ndarray, within: float, below: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per hypothesis (column of the (points, hypotheses) signed distances ``dist``):
    (points within ``within`` of it, points below ``below``), int64, in one pass over
    the matrix (compared in its dtype)."""
    num, count = dist.shape
    inside = np.zeros(count, dtype=np.int64)
    under = np.zeros(count, dtype=np.int64)
    for i in range(num):
        row = dist[i]
        for k in range(count):
            v = row[k]
            if abs(v) <= within:
                inside[k] += 1
            if v < below:
                under[k] += 1
    return inside, under


def _find_support(
    points: np.ndarray, up_cam: np.ndarray | None, params: SceneParams
) -> Plane | None:
    """Support plane of camera-frame points (N, 3) (see the module docstring), its
    normal oriented toward the camera, or None."""
    num = len(points)
    if num < 3:
        return None
    rng = np.random.default_rng(params.ransac_seed)
    sub = points if num <= params.ransac_subsample else points[
        rng.choice(num, params.ransac_subsample, replace=False)]
    triples = sub[rng.integers(0, len(sub), size=(params.ransac_iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    if not np.any(ok):
        return None
    normals = normals[ok] / norm[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[ok, 0])
    # Toward the camera at the origin: n . 0 + d > 0.
    sign = np.where(offsets < 0, -1.0, 1.0)
    normals, offsets = normals * sign[:, None], offsets * sign
    # Hypotheses are scored in float32 (a tenth of a micrometre at a metre; the winner
    # is refitted in float64 below).
    dist = (sub.astype(np.float32) @ normals.T.astype(np.float32)
            + offsets.astype(np.float32))
    tau = params.support_distance_m
    counts, below_counts = _plane_votes(dist, dist.dtype.type(tau), dist.dtype.type(-3.0 * tau))
    below = below_counts / len(sub)
    max_below = (params.support_max_below_fraction if up_cam is None
                 else params.support_max_below_fraction_up_known)
    eligible = (below <= max_below) & (
        counts >= params.support_min_fraction * len(sub))
    if up_cam is not None:
        cos_tilt = normals @ up_cam
        eligible &= cos_tilt >= math.cos(math.radians(params.support_max_tilt_deg))
    if not np.any(eligible):
        return None
    cand = np.flatnonzero(eligible)
    if up_cam is None:
        strong = cand[counts[cand] >= params.support_compete_fraction * counts[cand].max()]
        # Ties of image-up alignment (within ~3 degrees) go to the larger plane.
        align = np.round(normals[strong] @ _CAMERA_UP, 1)
        best = int(strong[np.lexsort((-counts[strong], -align))[0]])
    else:
        best = int(cand[np.argmax(counts[cand])])
    inliers = np.abs(points @ normals[best] + offsets[best]) <= tau
    if inliers.sum() < 3:
        return None
    normal, offset = fit_plane_lstsq(points[inliers])
    if offset < 0:
        normal, offset = -normal, -offset
    inliers = np.abs(points @ normal + offset) <= tau
    return Plane(normal=normal, offset=float(offset), inliers=inliers)


def _plane_basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, up: an orthonormal frame with the last axis along ``up``."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - (ref @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


class _Extent:
    """The support's observed extent: the convex hull of its inliers in plane coords."""

    def __init__(self, inliers_2d: np.ndarray, margin_m: float) -> None:
        self.equations: np.ndarray | None = None
        self.margin_m = margin_m
        if len(inliers_2d) > HULL_SUBSAMPLE:
            # The hull of a regular subsample: the extent to within a grid cell or two.
            inliers_2d = inliers_2d[:: len(inliers_2d) // HULL_SUBSAMPLE + 1]
        if len(inliers_2d) >= 3:
            try:
                self.equations = ConvexHull(inliers_2d).equations
            except QhullError:
                self.equations = None

    def contains(self, points_2d: np.ndarray) -> np.ndarray:
        inside = np.ones(len(points_2d), dtype=bool)
        if self.equations is None:
            return inside
        p = np.asarray(points_2d, dtype=np.float32)
        normals = np.ascontiguousarray(self.equations[:, :2].T, dtype=np.float32)
        offsets = self.equations[:, 2].astype(np.float32)
        # The farthest-out half-plane of each point, a block of rows at a time (the
        # hull has a few tens of faces).
        for start in range(0, len(p), CONTAINS_BLOCK):
            block = p[start:start + CONTAINS_BLOCK] @ normals + offsets
            inside[start:start + CONTAINS_BLOCK] = block.max(axis=1) <= -self.margin_m
        return inside


def _steep_planes(
    points: np.ndarray, up: np.ndarray, num_valid: int, params: SceneParams,
    rng: np.random.Generator,
) -> Iterator[tuple[np.ndarray, float, np.ndarray]]:
    """Steep planes (more than ``wall_min_tilt_deg`` from ``up``) among points (M, 3),
    largest first: up to ``max_walls`` (unit normal toward the camera, offset, (M,) bool
    inliers), each holding at least ``wall_min_fraction`` of the ``num_valid`` cells.
    A plane's inliers are not tried again, whether the caller takes it or not."""
    active = np.ones(len(points), dtype=bool)
    max_cos = math.cos(math.radians(params.wall_min_tilt_deg))
    for _ in range(params.max_walls):
        pool = np.flatnonzero(active)
        if len(pool) < max(3, params.wall_min_fraction * num_valid):
            return
        sub = pool if len(pool) <= params.ransac_subsample else rng.choice(
            pool, params.ransac_subsample, replace=False)
        tri = points[sub[rng.integers(0, len(sub), size=(params.wall_ransac_iterations, 3))]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-12
        n = n[ok] / norm[ok, None]
        d = -np.einsum("ij,ij->i", n, tri[ok, 0])
        steep = np.abs(n @ up) <= max_cos
        if not np.any(steep):
            return
        n, d = n[steep], d[steep]
        wall = params.wall_distance_m
        counts = _plane_votes(points[sub] @ n.T + d, wall, -math.inf)[0]
        best = int(np.argmax(counts))
        inl = active & (np.abs(points @ n[best] + d[best]) <= params.wall_distance_m)
        if inl.sum() < params.wall_min_fraction * num_valid:
            return
        normal, offset = fit_plane_lstsq(points[inl])
        if offset < 0:
            normal, offset = -normal, -offset
        inl = active & (np.abs(points @ normal + offset) <= params.wall_distance_m)
        active &= ~inl
        if abs(float(normal @ up)) <= max_cos:
            yield normal, float(offset), inl


def _walls(
    points: np.ndarray, heights: np.ndarray, up: np.ndarray, num_valid: int,
    support_points: np.ndarray, params: SceneParams, rng: np.random.Generator,
) -> list[tuple[np.ndarray, float]]:
    """Bin walls among ROI points (M, 3) with their heights (M,): up to ``max_walls``
    (unit normal toward the camera, offset) pairs (see ``SceneParams``). A wall has the
    support (``support_points``, its inliers) in front of it: a box's side face, with
    table behind it too, is not one; a plane spanning most of the support's extent may
    have a little of it behind (``wall_spanning_fraction``)."""
    walls: list[tuple[np.ndarray, float]] = []
    for normal, offset, inl in _steep_planes(points, up, num_valid, params, rng):
        h = heights[inl]
        direction = np.cross(up, normal)
        along = points[inl] @ direction
        if (len(h) and h.min() <= 2 * params.min_height_m + params.wall_distance_m
                and np.ptp(h) >= params.wall_min_rise_m
                and np.ptp(along) >= params.wall_min_span_m
                and _support_behind_allowed(support_points, normal, offset, np.ptp(along),
                                            direction, params)):
            walls.append((normal, offset))
    return walls


def _floorless_walls(
    points: np.ndarray, up: np.ndarray, params: SceneParams, rng: np.random.Generator,
) -> list[tuple[np.ndarray, float]]:
    """A container's walls where no support is in view (see ``SceneParams``): among the
    valid grid points (M, 3), steep planes rising ``wall_min_rise_m`` over
    ``wall_min_span_m`` with at most ``floorless_wall_max_behind_fraction`` of the
    other points behind them and at least ``floorless_wall_min_front_fraction`` in
    front (a lone face filling the view is an object, not a wall)."""
    walls: list[tuple[np.ndarray, float]] = []
    for normal, offset, inl in _steep_planes(points, up, len(points), params, rng):
        on = points[inl]
        dist = points[~inl] @ normal + offset
        behind = float(np.count_nonzero(dist < -params.wall_distance_m)) / len(points)
        front = float(np.count_nonzero(dist > params.wall_distance_m)) / len(points)
        if (np.ptp(on @ up) >= params.wall_min_rise_m
                and np.ptp(on @ np.cross(up, normal)) >= params.wall_min_span_m
                and behind <= params.floorless_wall_max_behind_fraction
                and front >= params.floorless_wall_min_front_fraction):
            walls.append((normal, offset))
    return walls


def _support_behind_allowed(support_points: np.ndarray, normal: np.ndarray, offset: float,
                            span_m: float, direction: np.ndarray, params: SceneParams) -> bool:
    """Whether little enough of the support's inliers lies behind a steep plane for it to
    be a wall: ``support_max_below_fraction``, or ``wall_spanning_max_behind_fraction``
    for a plane whose span along ``direction`` covers ``wall_spanning_fraction`` of the
    support's (see ``SceneParams``)."""
    if not len(support_points):
        return False
    behind = float(np.mean(support_points @ normal + offset < -params.wall_distance_m))
    if behind <= params.support_max_below_fraction:
        return True
    spanning = span_m >= params.wall_spanning_fraction * np.ptp(support_points @ direction)
    return bool(spanning and behind <= params.wall_spanning_max_behind_fraction)


@compiled
def _nan_min(a: float, b: float) -> float:
    """``np.minimum`` of two floats: NaN if either is."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a <= b else b


@compiled
def _component_links(points: np.ndarray, normals: np.ndarray, normal_ok: np.ndarray,
                     link: np.ndarray, slant: np.ndarray, roi: np.ndarray, hole: np.ndarray,
                     link_spacings: float, link_spacings_unknown: float, sin_tol: float,
                     min_slant: float, hole_bridge_cells: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The edges (cell a, cell b) of the scene grid's components (flat cell ids; per-cell
    ``points``, ``normals`` (h*w, 3), ``normal_ok``, ``link`` and ``slant`` (h*w,)):
    ROI neighbours along a row or a column within their link distance, stretched on a
    slanted surface where both normals are known and refused at a concave crease
    ((n_b - n_a) . (p_b - p_a) < 0 beyond the tolerance), within the unknown-normal
    share of it otherwise; and ROI cells k = 2 .. ``hole_bridge_cells`` apart with
    nothing but missing depth between them, within k link distances."""
    h, w = roi.shape
    cap = 2 * h * w * max(1, hole_bridge_cells)
    out_a = np.empty(cap, dtype=np.int64)
    out_b = np.empty(cap, dtype=np.int64)
    count = 0
    for axis in range(2):  # along rows, then along columns
        step = 1 if axis == 0 else w
        for i in range(h if axis == 0 else h - 1):
            for j in range(w - 1 if axis == 0 else w):
                if not (roi[i, j] and (roi[i, j + 1] if axis == 0 else roi[i + 1, j])):
                    continue
                ia = i * w + j
                ib = ia + step
                d0 = points[ib, 0] - points[ia, 0]
                d1 = points[ib, 1] - points[ia, 1]
                d2 = points[ib, 2] - points[ia, 2]
                dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                base = _nan_min(link[ia], link[ib])
                if normal_ok[ia] and normal_ok[ib]:
                    scale = dist if dist > 0 else 1.0
                    convexity = ((normals[ib, 0] - normals[ia, 0]) * (d0 / scale)
                                 + (normals[ib, 1] - normals[ia, 1]) * (d1 / scale)
                                 + (normals[ib, 2] - normals[ia, 2]) * (d2 / scale))
                    # On a surface seen at a grazing angle neighbouring cells lie further
                    # apart.
                    cos_view = _nan_min(slant[ia], slant[ib])
                    reach = base / (cos_view if cos_view >= min_slant or math.isnan(cos_view)
                                    else min_slant)
                    linked = dist <= reach and convexity >= -sin_tol
                else:
                    linked = (dist <= base
                              and dist <= link_spacings_unknown * base / link_spacings)
                if linked:
                    out_a[count], out_b[count] = ia, ib
                    count += 1
    for k in range(2, hole_bridge_cells + 1):
        for axis in (0, 1):  # down the columns, then along the rows (the array order)
            for i in range(h - k if axis == 0 else h):
                for j in range(w if axis == 0 else w - k):
                    i2, j2 = (i + k, j) if axis == 0 else (i, j + k)
                    if not (roi[i, j] and roi[i2, j2]):
                        continue
                    between = True
                    for t in range(1, k):
                        if not (hole[i + t, j] if axis == 0 else hole[i, j + t]):
                            between = False
                            break
                    if not between:
                        continue
                    ia, ib = i * w + j, i2 * w + j2
                    d0 = points[ib, 0] - points[ia, 0]
                    d1 = points[ib, 1] - points[ia, 1]
                    d2 = points[ib, 2] - points[ia, 2]
                    if math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) <= k * _nan_min(link[ia],
                                                                              link[ib]):
                        out_a[count], out_b[count] = ia, ib
                        count += 1
    return out_a[:count].copy(), out_b[:count].copy()


def _components(grid: _Grid, roi: np.ndarray, params: SceneParams, focal: float) -> np.ndarray:
    """(h, w) int64 component label of each ROI cell, -1 elsewhere."""
    h, w = roi.shape
    z = grid.points[..., 2]
    link = np.maximum(params.link_min_m, params.link_spacings * z * grid.stride / focal)
    sin_tol = math.sin(math.radians(params.concave_tolerance_deg))
    # Per-cell values as flat tables, the slant (|view . normal|) on the ROI cells only:
    # links are computed on the ROI's neighbour pairs alone, a fraction of the grid.
    points = grid.points.reshape(-1, 3)
    normals = grid.normals.reshape(-1, 3)
    normal_ok = grid.normal_ok.reshape(-1)
    link_flat = link.reshape(-1)
    slant = np.zeros(h * w)
    cells = np.flatnonzero(roi.reshape(-1))
    view = -points[cells] / _distance(points[cells], np.zeros(3))[:, None]
    slant[cells] = np.abs(np.einsum("ij,ij->i", view, normals[cells]))
    ends_a, ends_b = _component_links(
        points, normals, normal_ok, link_flat, slant, np.ascontiguousarray(roi),
        np.ascontiguousarray(~grid.valid), float(params.link_spacings),
        float(params.link_spacings_unknown), sin_tol, MIN_SLANT_COS,
        int(params.hole_bridge_cells))
    labels = connected_labels(h * w, ends_a, ends_b).reshape(h, w)
    out = np.full((h, w), -1, dtype=np.int64)
    roi_labels = labels[roi]
    uniq, inverse, counts = np.unique(roi_labels, return_inverse=True, return_counts=True)
    big = counts >= params.min_instance_cells
    # Instance ids 0..K-1, largest first: a stable, readable order.
    order = np.argsort(-counts[big], kind="stable")
    new_id = np.full(len(uniq), -1, dtype=np.int64)
    new_id[np.flatnonzero(big)[order]] = np.arange(int(big.sum()))
    out[roi] = new_id[inverse.reshape(-1)]
    return out


@compiled
def _within_steps(mask: np.ndarray, steps: int) -> np.ndarray:
    """(h, w) bool: cells at most ``steps`` 4-neighbour steps from a True cell of
    ``mask`` (h, w) (``scipy.ndimage.binary_dilation(mask, iterations=steps)``), by the
    city-block distance in two sweeps."""
    h, w = mask.shape
    far = h + w + 1
    dist = np.empty((h, w), dtype=np.int64)
    for i in range(h):
        for j in range(w):
            if mask[i, j]:
                dist[i, j] = 0
            else:
                best = far
                if i > 0:
                    best = min(best, dist[i - 1, j] + 1)
                if j > 0:
                    best = min(best, dist[i, j - 1] + 1)
                dist[i, j] = best
    out = np.empty((h, w), dtype=np.bool_)
    for i in range(h - 1, -1, -1):
        for j in range(w - 1, -1, -1):
            best = dist[i, j]
            if i < h - 1:
                best = min(best, dist[i + 1, j] + 1)
            if j < w - 1:
                best = min(best, dist[i, j + 1] + 1)
            dist[i, j] = best
            out[i, j] = best <= steps
    return out


def _drop_flat(labels: np.ndarray, heights: np.ndarray, valid: np.ndarray,
               params: SceneParams) -> np.ndarray:
    """``labels`` without the instances that rise less than ``min_prominence_m`` above
    the cells around them (``prominence_ring_cells`` wide, valid, on no instance): a
    bin floor that sags or ridges past the height band's floor, not an object. An
    instance's top is the 90th percentile of its cells' heights: a few high cells at its
    edge (a neighbour's side read there) do not lift a floor ridge. The others keep
    their order, renumbered 0..K-1."""
    num = int(labels.max()) + 1 if labels.size else 0
    if num == 0:
        return labels
    keep = np.ones(num, dtype=bool)
    free = valid & (labels < 0)
    reach = params.prominence_ring_cells
    h, w = labels.shape
    for k, box in enumerate(ndimage.find_objects(labels + 1)[:num]):
        if box is None:
            continue
        rows = slice(max(0, box[0].start - reach), min(h, box[0].stop + reach))
        cols = slice(max(0, box[1].start - reach), min(w, box[1].stop + reach))
        mine = labels[rows, cols] == k
        ring = _within_steps(mine, reach) & free[rows, cols]
        if ring.any():
            top = float(np.percentile(heights[rows, cols][mine], 90))
            keep[k] = top - float(np.median(heights[rows, cols][ring])) >= params.min_prominence_m
    if keep.all():
        return labels
    new_id = np.where(keep, np.cumsum(keep) - 1, -1)
    return np.where(labels >= 0, new_id[np.maximum(labels, 0)], -1)


@compiled
def _cells_apart(points: np.ndarray, i: int, j: int, i2: int, j2: int) -> float:
    """Distance between the points (h, w, 3) of cells (i, j) and (i2, j2), NaN where
    either is missing (``_distance``'s sum, in its order)."""
    d0 = points[i2, j2, 0] - points[i, j, 0]
    d1 = points[i2, j2, 1] - points[i, j, 1]
    d2 = points[i2, j2, 2] - points[i, j, 2]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


#: Steps to the neighbours each cell is paired with (each pair once): along a row and a
#: column; and, for 8-neighbours, the two diagonals.
_STEPS_4 = np.array([[0, 1], [1, 0]], dtype=np.int64)
_STEPS_8 = np.array([[0, 1], [1, 0], [1, 1], [1, -1]], dtype=np.int64)


@compiled
def _near_pairs(points: np.ndarray, keys: np.ndarray, steps: np.ndarray, limit_m: float,
                distinct: bool) -> tuple[np.ndarray, np.ndarray]:
    """(key a, key b) of every pair of cells ``steps`` (S, 2) apart whose keys (h, w)
    are both >= 0 (and differ, when ``distinct``) and whose points (h, w, 3) lie within
    ``limit_m`` (never for a missing point)."""
    h, w = keys.shape
    out_a = np.empty(steps.shape[0] * h * w, dtype=np.int64)
    out_b = np.empty(steps.shape[0] * h * w, dtype=np.int64)
    count = 0
    for i in range(h):
        for j in range(w):
            ka = keys[i, j]
            if ka < 0:
                continue
            for s in range(steps.shape[0]):
                i2, j2 = i + steps[s, 0], j + steps[s, 1]
                if i2 >= h or j2 < 0 or j2 >= w:
                    continue
                kb = keys[i2, j2]
                if kb < 0 or (distinct and kb == ka):
                    continue
                if _cells_apart(points, i, j, i2, j2) <= limit_m:
                    out_a[count], out_b[count] = ka, kb
                    count += 1
    return out_a[:count].copy(), out_b[:count].copy()


def _close_neighbours(points: np.ndarray, mask: np.ndarray, limit_m: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The edges (flat cell ids a, b) between ``mask`` cells that neighbour along a row
    or a column and whose points (h, w, 3) lie within ``limit_m``."""
    ids = np.where(mask, np.arange(mask.size).reshape(mask.shape), -1)
    return _near_pairs(points, ids, _STEPS_4, float(limit_m), False)


def _touching_instances(points: np.ndarray, labels: np.ndarray, link_m: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The edges (instance a, instance b) of every pair of 8-neighbouring cells (h, w)
    of two different instances whose points (h, w, 3) lie within ``link_m``."""
    return _near_pairs(points, np.ascontiguousarray(labels, dtype=np.int64), _STEPS_8,
                       float(link_m), True)

def _cut_by_border(grid: _Grid, above: np.ndarray, steep: np.ndarray, labels: np.ndarray,
                   border: np.ndarray, num: int, params: SceneParams) -> np.ndarray:
    """(num,) bool: instances that are part of something the image border cuts.

    ``above`` (h, w) marks every cell above the support, before the wall, extent and
    height limits: a thing reaching out of the image (a robot's own hardware
    at the bottom of the view, say) is cut even where the limits trimmed the part of it
    that touches the border. Cells of ``above`` are linked to neighbours closer than
    ``cut_link_m``, except through steep cells (``steep``: a bin's walls, which would join
    everything in the bin to the rim the border cuts); an instance is cut when its
    cells' component reaches ``border``."""
    above = above & ~steep
    h, w = above.shape
    ends_a, ends_b = _close_neighbours(grid.points, np.ascontiguousarray(above),
                                       float(params.cut_link_m))
    comp = connected_labels(h * w, ends_a, ends_b).reshape(h, w)
    reach = np.zeros(int(comp.max()) + 1, dtype=bool)
    reach[comp[above & border]] = True
    on = labels >= 0
    cut = np.zeros(num, dtype=bool)
    cut[labels[on][reach[comp[on]]]] = True
    return cut


def _touch_groups(grid: _Grid, labels: np.ndarray, num: int, link_m: float) -> np.ndarray:
    """(num,) group of each instance: instances with neighbouring cells (8-neighbours)
    closer than ``link_m`` in 3-D are in one group."""
    if num == 0:
        return np.zeros(0, dtype=np.int64)
    ends_a, ends_b = _touching_instances(grid.points, np.ascontiguousarray(labels),
                                         float(link_m))
    return connected_labels(num, ends_a, ends_b)


def _hole_coms(unread: np.ndarray, labels: np.ndarray, num: int, unseen: np.ndarray,
               heights: np.ndarray, local: np.ndarray, rays: np.ndarray,
               support: Plane, basis: np.ndarray, border: np.ndarray,
               params: SceneParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per instance (num,): the centre of mass (plane coords e1, e2, height; (num, 3))
    of each ``unseen`` instance with the holes it borders (4-connected ``unread`` (h, w)
    cells, none touching ``border``) and the other unseen instances bordering them,
    the group's top height (num,) and its group (num,) int64; NaN and -1 for the others
    and where the group is wider than ``hole_group_max_extent_m``. A hole cell stands
    for a column up to the group's top, placed where its pixel's ray is at half that
    height above the support: where along the column the ray meets the object is not
    known (a lid at the top, an unread side lower down), and at the top every side
    pixel seen obliquely would land toward the camera."""
    out = np.full((num, 3), np.nan)
    out_top = np.full(num, np.nan)
    out_group = np.full(num, -1, dtype=np.int64)
    holes, count = ndimage.label(unread)
    if count == 0:
        return out, out_top, out_group
    # Holes touching the border open onto what the image does not show.
    open_holes = np.unique(holes[border & (holes > 0)])
    closed = np.ones(count + 1, dtype=bool)
    closed[0] = False
    closed[open_holes] = False
    # Graph nodes: instances 0..num-1, then holes num..num+count-1; an edge per
    # fragment cell next to a closed hole's cell.
    nodes = num + count
    fragment = labels >= 0
    fragment[fragment] = unseen[labels[fragment]]
    closed_cell = closed[holes]
    keys = []
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        for x, y in ((a, b), (b, a)):
            sel = fragment[x] & closed_cell[y]
            keys.append(labels[x][sel].astype(np.int64) * nodes + num + holes[y][sel] - 1)
    edges = np.unique(np.concatenate(keys))
    if len(edges) == 0:
        return out, out_top, out_group
    ends = (edges // nodes, edges % nodes)
    group = connected_labels(nodes, ends[0], ends[1])
    linked = np.zeros(nodes, dtype=bool)
    linked[ends[0]] = True
    linked[ends[1]] = True
    groups = np.unique(group[linked])
    ng = len(groups)
    dense = np.full(nodes, -1, dtype=np.int64)
    dense[linked] = np.searchsorted(groups, group[linked])
    lab_flat = labels.reshape(-1)
    hole_flat = holes.reshape(-1)
    on = np.flatnonzero(lab_flat >= 0)
    on = on[linked[lab_flat[on]]]
    gap = np.flatnonzero(hole_flat > 0)
    gap = gap[linked[num + hole_flat[gap] - 1]]
    on_owner = dense[lab_flat[on]]
    gap_owner = dense[num + hole_flat[gap] - 1]
    flat_h = heights.reshape(-1)
    top = np.zeros(ng)
    np.maximum.at(top, on_owner, np.maximum(flat_h[on], 0.0))
    # Each hole cell's ray at half its group's top: n . (t r) + d = top / 2.
    r = rays.reshape(-1, 3)[gap]
    level = top[gap_owner]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (0.5 * level - support.offset) / (r @ support.normal)
    fine = np.isfinite(t) & (t > 0)
    pts = np.concatenate([local[on], (r[fine] * t[fine, None]) @ basis.T])
    hts = np.concatenate([flat_h[on], level[fine]])
    owner = np.concatenate([on_owner, gap_owner[fine]])
    com = _extruded_com(pts, hts, owner, ng, params.com_cell_m)
    wide = np.zeros(ng, dtype=bool)
    for axis in range(2):
        lo = np.full(ng, np.inf)
        hi = np.full(ng, -np.inf)
        np.minimum.at(lo, owner, pts[:, axis])
        np.maximum.at(hi, owner, pts[:, axis])
        wide |= hi - lo > params.hole_group_max_extent_m
    members = np.flatnonzero(linked[:num])
    where = dense[members]
    keep = ~wide[where]
    out[members[keep]] = com[where[keep]]
    out_top[members[keep]] = top[where[keep]]
    out_group[members[keep]] = where[keep]
    return out, out_top, out_group


#: Every this many pixel lines are sampled for ``_reads_in_a_lattice``.
LATTICE_SAMPLE_LINES = 8


def _reads_in_a_lattice(cloud: Cloud, min_share: float) -> bool:
    """Whether the frame's readings come in a lattice: at least ``min_share`` of the
    pixels with a reading on both sides (above and below, or left and right) have
    none themselves (every ``LATTICE_SAMPLE_LINES``-th column, or row, sampled)."""
    assert cloud.depth_m is not None
    valid = (np.asarray(cloud.valid_mask) if cloud.valid_mask is not None
             else valid_depth_mask(np.asarray(cloud.depth_m)))
    for lines in (valid[:, ::LATTICE_SAMPLE_LINES], valid[::LATTICE_SAMPLE_LINES].T):
        between = lines[:-2] & lines[2:]
        count = np.count_nonzero(between)
        if count and np.count_nonzero(between & ~lines[1:-1]) >= min_share * count:
            return True
    return False


def _footprint_box(
    local_xy: np.ndarray, heights: np.ndarray, labels: np.ndarray, num: int
) -> np.ndarray:
    """(num, 3) centre of each labelled point set's footprint box (plane coords e1, e2;
    the rectangle along the footprint's principal axes) and half its top height: the
    centre of mass of a box or a cylinder, standing or lying, seen from any side, where
    the visible surface alone leans toward the faces the camera sees."""
    out = np.zeros((num, 3))
    for k in range(num):
        xy = local_xy[labels == k]
        if len(xy) < 3:
            out[k, :2] = xy.mean(axis=0) if len(xy) else 0.0
            continue
        mid = xy.mean(axis=0)
        _, vecs = np.linalg.eigh(np.cov((xy - mid).T))
        uv = (xy - mid) @ vecs
        centre = (uv.min(axis=0) + uv.max(axis=0)) / 2
        out[k, :2] = mid + vecs @ centre
        out[k, 2] = max(float(np.max(heights[labels == k])), 0.0) / 2
    return out


def _extruded_com(
    local: np.ndarray, heights: np.ndarray, labels: np.ndarray, num: int, cell_m: float
) -> np.ndarray:
    """(num, 3) centre of mass (plane coords e1, e2, height) of each labelled point set,
    the visible surface extruded down to the support: on a ``cell_m`` raster, each cell
    is a column up to its highest point."""
    com = np.zeros((num, 3))
    if num == 0 or len(labels) == 0:
        return com
    ij = np.floor(local[:, :2] / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    span = ij.max(axis=0) + 1
    key = (labels * span[0] + ij[:, 0]) * span[1] + ij[:, 1]
    uniq, inverse = np.unique(key, return_inverse=True)
    top = np.zeros(len(uniq))
    np.maximum.at(top, inverse, np.maximum(heights, 0.0))
    owner = uniq // (span[0] * span[1])
    cell_xy = np.zeros((len(uniq), 2))
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    for k in range(2):
        cell_xy[:, k] = np.bincount(inverse, local[:, k], minlength=len(uniq)) / counts
    weight = np.maximum(top, 1e-4)
    total = np.bincount(owner, weight, minlength=num)
    safe = np.where(total > 0, total, 1.0)
    for k in range(2):
        com[:, k] = np.bincount(owner, weight * cell_xy[:, k], minlength=num) / safe
    com[:, 2] = np.bincount(owner, weight * top / 2.0, minlength=num) / safe
    return com


def smoothed_depth(depth_m: np.ndarray, valid: np.ndarray | None, radius_px: int,
                   max_step_m: float, fill_min_readings: int | None = None) -> np.ndarray:
    """(H, W) float32 depth averaged over a (2r+1)^2 window where every reading of the
    window is valid and their standard deviation is within half ``max_step_m`` (a flat
    or gently curved surface); the raw reading elsewhere (edges, holes). Cuts the
    sensor's pixel noise, which the seal's fit term reads as a rough surface, without
    blurring edges.

    A pixel with no reading whose window holds at least ``fill_min_readings`` readings
    (None: no filling) that agree in the same way gets their mean: a sensor whose
    depth is registered into a larger image (every other row empty) or a few dropouts
    leave a surface the cup's ring can be read on, while a hole at an edge, where the
    readings disagree, stays a hole. NaN where no reading remains."""
    depth = np.asarray(depth_m, dtype=np.float32)
    ok = valid if valid is not None else np.isfinite(depth) & (depth > 0)
    if radius_px <= 0:
        return np.where(ok, depth, np.nan).astype(np.float32)
    # Window sums about a reference depth (the median of every 16th reading: any depth
    # near the surface's), so that the float32 sums keep sub-millimetre precision.
    ref = float(np.median(depth[ok][::16])) if ok.any() else 0.0
    fill_min = -1.0 if fill_min_readings is None else float(max(1, fill_min_readings))
    return _smooth_windows(depth, np.ascontiguousarray(ok), int(radius_px), np.float32(ref),
                           np.float32((max_step_m / 2) ** 2), np.float32(fill_min - 1e-3),
                           fill_min_readings is not None)


@compiled
def _row_sums(src: np.ndarray, dst: np.ndarray, radius_px: int) -> None:
    """``dst[j]`` = the sum of ``src`` over columns j - r .. j + r in order, the edge
    values repeated outside the row."""
    w = src.shape[0]
    for j in range(w):
        dst[j] = src[min(max(j - radius_px, 0), w - 1)]
    for k in range(1, 2 * radius_px + 1):
        # Interior columns read a contiguous shifted run; the edges clamp.
        lo = min(max(radius_px - k, 0), w)
        hi = max(min(w + radius_px - k, w), lo)
        for j in range(lo):
            dst[j] += src[min(max(j - radius_px + k, 0), w - 1)]
        for j in range(lo, hi):
            dst[j] += src[j - radius_px + k]
        for j in range(hi, w):
            dst[j] += src[min(max(j - radius_px + k, 0), w - 1)]


@compiled
def _column_means(rows: np.ndarray, i: int, radius_px: int, dst: np.ndarray) -> None:
    """``dst`` = the mean of row sums ``rows`` (H, W) over rows i - r .. i + r (added in
    order, the edge rows repeated outside the image)."""
    h = rows.shape[0]
    first = rows[min(max(i - radius_px, 0), h - 1)]
    for j in range(dst.shape[0]):
        dst[j] = first[j]
    for k in range(1, 2 * radius_px + 1):
        src = rows[min(max(i - radius_px + k, 0), h - 1)]
        for j in range(dst.shape[0]):
            dst[j] += src[j]
    area = np.float32((2 * radius_px + 1) ** 2)
    for j in range(dst.shape[0]):
        dst[j] /= area


@compiled
def _smooth_windows(depth: np.ndarray, ok: np.ndarray, radius_px: int, ref: np.float32,
                    max_var: np.float32, fill_min: np.float32, fill: bool) -> np.ndarray:
    """``smoothed_depth``'s window statistics and choice per pixel, in float32 about
    ``ref``: the window means (``_row_sums`` then ``_column_means``) of the readings'
    mask, their depths and squares, taken a row at a time."""
    h, w = depth.shape
    zc = np.empty(w, dtype=np.float32)
    zc2 = np.empty(w, dtype=np.float32)
    okf = np.empty(w, dtype=np.float32)
    rows_n = np.empty((h, w), dtype=np.float32)
    rows_t = np.empty((h, w), dtype=np.float32)
    rows_s = np.empty((h, w), dtype=np.float32)
    for i in range(h):
        d, good_row = depth[i], ok[i]
        for j in range(w):
            z = d[j] - ref if good_row[j] else np.float32(0.0)
            zc[j] = z
            zc2[j] = z * z
            okf[j] = np.float32(1.0) if good_row[j] else np.float32(0.0)
        _row_sums(okf, rows_n[i], radius_px)
        _row_sums(zc, rows_t[i], radius_px)
        _row_sums(zc2, rows_s[i], radius_px)
    out = np.empty((h, w), dtype=np.float32)
    n_row = np.empty(w, dtype=np.float32)
    t_row = np.empty(w, dtype=np.float32)
    s_row = np.empty(w, dtype=np.float32)
    side = np.float32(2 * radius_px + 1)
    whole = np.float32(1.0 - 1e-3)
    tiny = np.float32(1e-6)
    nan = np.float32(np.nan)
    for i in range(h):
        _column_means(rows_n, i, radius_px, n_row)
        _column_means(rows_t, i, radius_px, t_row)
        _column_means(rows_s, i, radius_px, s_row)
        # Row views: the loop over a row compiles to selects, not branches.
        o, d, good_row = out[i], depth[i], ok[i]
        for j in range(w):
            n = n_row[j]
            share = max(n, tiny)
            mean = t_row[j] / share
            var = s_row[j] / share - mean * mean
            # A window holding an edge varies by far more than the step allows.
            agree = var <= max_var
            good = good_row[j]
            use = agree & ((good & (n > whole))
                           | (fill & ~good & (n * side * side >= fill_min)))
            raw = d[j] if good else nan
            o[j] = mean + ref if use else raw
    return out


#: Pixels around the instances' bounding box that the smoothing also covers (a cup's
#: footprint, refinement and collision reach beyond the instance's own cells).
SMOOTHING_MARGIN_PX = 24


def _observed_surface(cloud: Cloud, labels: np.ndarray, stride: int, params: SceneParams
                      ) -> np.ndarray:
    """The depth the cup is judged on: ``smoothed_depth`` over the instances' bounding
    box (plus a margin), the raw reading elsewhere."""
    assert cloud.depth_m is not None
    depth = np.asarray(cloud.depth_m, dtype=np.float32)
    valid = (cloud.valid_mask if cloud.valid_mask is not None
             else np.isfinite(depth) & (depth > 0))
    out = np.where(valid, depth, np.float32(np.nan))  # float32 already: no copy
    rows, cols = np.nonzero(labels >= 0)
    if params.surface_smoothing_px <= 0 or len(rows) == 0:
        return out
    h, w = depth.shape
    m = SMOOTHING_MARGIN_PX
    r0, r1 = max(0, rows.min() * stride - m), min(h, (rows.max() + 1) * stride + m)
    c0, c1 = max(0, cols.min() * stride - m), min(w, (cols.max() + 1) * stride + m)
    out[r0:r1, c0:c1] = smoothed_depth(depth[r0:r1, c0:c1], valid[r0:r1, c0:c1],
                                       params.surface_smoothing_px,
                                       params.smoothing_max_step_m,
                                       params.hole_fill_min_readings)
    return out


def complete_scene(scene: Scene, timings: dict[str, float]) -> Scene:
    """``scene.complete()``, its milliseconds added to ``timings["scene"]``: the scene
    stage of an answer covers both parts of the scene model, wherever the second is
    built."""
    start = time.perf_counter()
    scene.complete()
    timings["scene"] = timings.get("scene", 0.0) + (time.perf_counter() - start) * 1e3
    return scene


def build_scene(cloud: Cloud, params: SceneParams | None = None) -> Scene:
    """The scene model of one preprocessed frame (see the module docstring).

    ``cloud`` must carry its full-resolution ``depth_m``, ``valid_mask`` and
    ``intrinsics`` (as ``preprocess`` gives it). Never raises on a partial scene: no
    support, an object filling the view or a tilted camera give a scene with warnings.
    """
    params = params or SceneParams()
    if cloud.depth_m is None or cloud.intrinsics is None:
        raise ValueError("the scene model needs the cloud's depth image and intrinsics")
    grid = _grid(cloud, params)
    focal = min(cloud.intrinsics.fx, cloud.intrinsics.fy)
    grid_pts = grid.points[grid.valid]
    warnings: list[str] = []
    extrinsic_up = None if cloud.frame == "camera" else cloud.T_base_cam[:3, :3].T @ _BASE_UP
    support = _find_support(grid_pts, extrinsic_up, params)
    if extrinsic_up is not None:
        up, source = extrinsic_up / np.linalg.norm(extrinsic_up), "extrinsics"
        if support is None:
            # No support within the tilt limit: say whether a plane disagreeing with the
            # given base +z was seen, since that points at a wrong camera_to_base.
            tilted = _find_support(grid_pts, None, params)
            if tilted is not None:
                angle = math.degrees(math.acos(float(np.clip(tilted.normal @ up, -1, 1))))
                if angle > params.up_disagreement_deg:
                    warnings.append(
                        f"the dominant plane's normal is {angle:.0f} degrees from "
                        "camera_to_base's +z: check the extrinsics")
        else:
            angle = math.degrees(math.acos(float(np.clip(support.normal @ up, -1, 1))))
            if angle > params.up_disagreement_deg:
                warnings.append(f"the support plane's normal is {angle:.0f} degrees from "
                                "camera_to_base's +z: check the extrinsics")
    elif support is not None:
        up, source = support.normal.copy(), "support"
        warnings.append(WARN_UP_FROM_PLANE)
    else:
        up, source = _CAMERA_UP.copy(), "camera"
        warnings.append(WARN_UP_FROM_CAMERA)
    if support is not None and support.normal @ up < 0:
        support = Plane(-support.normal, -support.offset, support.inliers)

    basis = _plane_basis(up)
    walls: list[tuple[np.ndarray, float]] = []
    h, w = grid.valid.shape
    flat_pts = np.nan_to_num(grid.points.reshape(-1, 3))
    local = flat_pts @ basis.T
    if support is not None:
        heights = (flat_pts @ support.normal + support.offset).reshape(h, w)
        inl = np.zeros(h * w, dtype=bool)
        inl[np.flatnonzero(grid.valid.reshape(-1))[support.inliers]] = True
        extent = _Extent(local[inl, :2], params.extent_margin_m)
        with np.errstate(invalid="ignore"):
            band = grid.valid & (heights <= params.max_height_m)
            above = grid.valid & (heights > params.min_height_m)

        def over_extent(cells: np.ndarray) -> np.ndarray:
            out = np.zeros(h * w, dtype=bool)
            out[cells.reshape(-1)] = extent.contains(local[cells.reshape(-1), :2])
            return out.reshape(h, w)

        roi = over_extent(band & above)
        if roi.sum() < params.min_instance_cells:
            warnings.append(WARN_NOTHING_ON_SUPPORT)
            roi = over_extent(band)
            heights = np.where(roi, np.maximum(heights, 0.0) + params.min_height_m, heights)
        else:
            walls = _walls(grid.points[roi], heights[roi], up, int(grid.valid.sum()),
                           flat_pts[inl], params, np.random.default_rng(params.ransac_seed))
    else:
        warnings.append(WARN_NO_SUPPORT)
        # Heights against the lowest visible point along up: the extrusion then goes down
        # to the lowest thing seen.
        along = local[:, 2].reshape(h, w)
        floor = np.nanmin(np.where(grid.valid, along, np.nan)) if grid.valid.any() else 0.0
        heights = along - floor
        roi = grid.valid.copy()
        if source == "extrinsics":
            walls = _floorless_walls(grid_pts, up, params,
                                     np.random.default_rng(params.ransac_seed))
        above = roi.copy()
        extent = None
    for normal, offset in walls:
        # On the wall, or behind it as the camera sees it: outside the container.
        roi &= ~((flat_pts @ normal + offset).reshape(h, w) <= params.wall_distance_m)
    grid_labels = _components(grid, roi, params, focal)
    if support is not None:
        grid_labels = _drop_flat(grid_labels, heights, grid.valid, params)
    num = int(grid_labels.max()) + 1 if grid_labels.size else 0

    # Cloud rows: height and ROI from the points themselves, instances from the grid.
    pts = np.asarray(cloud.points_cam_m, dtype=np.float64)
    # The ROI's floor above the support: none without one, or where the support itself
    # is taken as the object. Rows here, refinement tries later (``Scene.above_floor``).
    floor_m = (params.min_height_m if support is not None
               and WARN_NOTHING_ON_SUPPORT not in warnings else None)
    if support is not None:
        row_height = (pts @ support.normal + support.offset).astype(np.float32)
        row_roi = row_height <= params.max_height_m
        if floor_m is not None:
            row_roi &= row_height > floor_m
        if extent is not None:
            idx = np.flatnonzero(row_roi)
            row_roi[idx] = extent.contains(pts[idx] @ basis[:2].T)
    else:
        row_height = np.full(len(pts), np.nan, dtype=np.float32)
        row_roi = np.ones(len(pts), dtype=bool)
    for normal, offset in walls:
        row_roi &= pts @ normal + offset > params.wall_distance_m
    probe = Scene(up, source, support, row_height, row_roi, np.zeros(0, np.int64),
                  grid_labels, grid.stride, ())
    # Instances only for the rows in the region of interest (the others are on none).
    row_labels = np.full(len(pts), -1, dtype=np.int64)
    in_roi = np.flatnonzero(row_roi)
    if len(in_roi):
        row_labels[in_roi] = probe.instance_at_pixels(cloud.pixels_uv[in_roi])

    lab_flat = grid_labels.reshape(-1)
    on = lab_flat >= 0
    lift = -support.offset if support is not None else (floor if grid.valid.any() else 0.0)

    def to_cam(c: np.ndarray) -> np.ndarray:
        # Height above the support -> a position: n . p + d = height with n = up.
        return (np.column_stack([c[:, :2], c[:, 2] + lift]) @ basis if num
                else np.zeros((0, 3)))

    @cache
    def centres() -> tuple[InstanceCentres, np.ndarray]:
        """Per instance: centre of mass and extent (and the centres in plane coords),
        once for ``Scene.centres`` and the rest of the per-instance part."""
        com_local = _extruded_com(local[on], heights.reshape(-1)[on], lab_flat[on], num,
                                  params.com_cell_m)
        if params.com_box_weight > 0:
            box = _footprint_box(local[on, :2], heights.reshape(-1)[on], lab_flat[on], num)
            com_local = (1 - params.com_box_weight) * com_local + params.com_box_weight * box
        com_cam = to_cam(com_local)
        com_base = transform_points(cloud.T_base_cam, com_cam) if num else com_cam
        # Per instance, the span of its cells across up and its top: one sort by label.
        spans = np.zeros((num, 3))
        if num and np.any(on):
            by_label = np.flatnonzero(on)[np.argsort(lab_flat[on], kind="stable")]
            labels_sorted = lab_flat[by_label]
            starts = np.flatnonzero(np.r_[True, labels_sorted[1:] != labels_sorted[:-1]])
            present = labels_sorted[starts]
            for axis in range(2):
                values = np.ascontiguousarray(local[by_label, axis])
                spans[present, axis] = (np.maximum.reduceat(values, starts)
                                        - np.minimum.reduceat(values, starts))
            spans[present, 2] = np.maximum.reduceat(heights.reshape(-1)[by_label], starts)
        return InstanceCentres(com_cam.astype(np.float64),
                               np.asarray(com_base, dtype=np.float64), spans), com_local

    def objects() -> SceneObjects:
        """Per instance: centre of mass, extent, border, holes; the surfaces."""
        known, com_local = centres()
        groups = _touch_groups(grid, grid_labels, num, params.cut_link_m)
        group_local = com_local
        if num and groups.max() + 1 < num:
            group_com = _extruded_com(local[on], heights.reshape(-1)[on],
                                      groups[lab_flat[on]], int(groups.max()) + 1,
                                      params.com_cell_m)
            group_local = group_com[groups]
        group_cam = to_cam(group_local)
        # The border band: the ROI's extent margin can keep a cut thing's last cells off
        # the very edge of the image.
        band = max(1, int(math.ceil(params.border_band_fraction * max(h, w))))
        border = np.zeros((h, w), dtype=bool)
        border[:band, :] = border[-band:, :] = border[:, :band] = border[:, -band:] = True
        steep = grid.normal_ok & (np.abs(np.einsum("hwi,i->hw", grid.normals, up))
                                  < math.cos(math.radians(params.wall_min_tilt_deg)))
        cut = _cut_by_border(grid, above, steep, grid_labels, border, num, params)
        cells = np.bincount(lab_flat[on], minlength=num)
        observed = _observed_surface(cloud, grid_labels, grid.stride, params)
        inval = ~grid.valid
        if _reads_in_a_lattice(cloud, params.lattice_unread_share):
            # The lattice's unread lines are no holes in the objects: a grid row in step
            # with them reads nothing, the observed surface's hole filling closes them.
            inval = ~np.isfinite(observed[::grid.stride, ::grid.stride])
        hole_next = np.zeros((h, w), dtype=bool)
        hole_next[:, :-1] |= inval[:, 1:]
        hole_next[:, 1:] |= inval[:, :-1]
        hole_next[:-1, :] |= inval[1:, :]
        hole_next[1:, :] |= inval[:-1, :]
        holes = np.bincount(lab_flat[on & hole_next.reshape(-1)], minlength=num)
        hole_fraction = holes / np.maximum(cells, 1)
        unseen = hole_fraction >= UNSEEN_HOLE_FRACTION  # Instance.unseen, before them
        hole_cam = hole_top_cam = np.full((num, 3), np.nan)
        hole_group = np.full(num, -1, dtype=np.int64)
        if support is not None and np.any(unseen) and cloud.intrinsics is not None:
            hole_local, hole_top, hole_group = _hole_coms(
                inval, grid_labels, num, unseen, heights, local,
                strided_rays(cloud.intrinsics, grid.stride), support, basis, border, params)
            found = hole_group >= 0
            hole_cam = np.where(found[:, None], to_cam(np.nan_to_num(hole_local)), np.nan)
            over_centre = np.column_stack([hole_local[:, :2], hole_top])
            hole_top_cam = np.where(found[:, None], to_cam(np.nan_to_num(over_centre)),
                                    np.nan)
        rows_sorted = np.argsort(row_labels, kind="stable")
        bounds = np.searchsorted(row_labels[rows_sorted], np.arange(num + 1))
        instances = tuple(
            Instance(
                id=k,
                rows=rows_sorted[bounds[k]:bounds[k + 1]].astype(np.int64),
                com_cam_m=known.com_cam_m[k].copy(),
                com_base_m=known.com_base_m[k].copy(),
                extent_m=known.extent_m[k].copy(),
                cut_by_border=bool(cut[k]),
                num_cells=int(cells[k]),
                hole_fraction=float(hole_fraction[k]),
                group_com_cam_m=group_cam[k].astype(np.float64),
                hole_com_cam_m=hole_cam[k].copy() if hole_group[k] >= 0 else None,
                hole_top_cam_m=hole_top_cam[k].copy() if hole_group[k] >= 0 else None,
                hole_group=int(hole_group[k]),
            )
            for k in range(num))
        assert cloud.depth_m is not None and cloud.intrinsics is not None
        return SceneObjects(
            instances=instances,
            obstacles=DepthSurface(cloud.depth_m, cloud.intrinsics, cloud.valid_mask,
                                   stride=grid.stride,
                                   window_samples=OBSTACLE_WINDOW_SAMPLES),
            surface=DepthSurface(observed, cloud.intrinsics, nan_invalid=True),
        )

    return Scene(
        up_cam=up.astype(np.float64),
        up_source=source,
        support=support,
        height_m=row_height,
        roi=row_roi,
        instance_labels=row_labels.astype(np.int64),
        grid_labels=grid_labels,
        grid_stride=grid.stride,
        warnings=tuple(warnings),
        roi_min_height_m=floor_m,
        objects_builder=objects,
        centres_builder=lambda: centres()[0],
    )
