"""Vectorised suction model: seal, wrench, collision, quality (METHOD.md §7).

One implementation for two users: the analytic policy scores candidates on the
observed cloud, the dataset labeller scores dense samples of true meshes. Both hand in
a *surface* (anything with ``neighbourhoods`` and ``sample_spacing_m``, e.g.
``SurfaceIndex`` over points or ``DepthSurface`` over a depth image) and batches of
contacts; every step is batched over all (candidate, point) pairs. The passes over
the pairs (the seal's ring, the cup body's collision) and the depth image's window
gather are compiled loops (numba): one pass each instead of a dozen array passes, the
same values (the tests keep the array formulations as references).

The suction frame of a candidate has its origin at the contact and z' = -approach
(pointing out of the surface, into the cup); rho is the distance from the z' axis.

- Seal (SuctionNet-1Billion): a cup of radius r. Any point with rho < r higher than
  ``intrusion_m`` (z' > 5 mm) fails the seal at once. Ring points have |rho - r| < band
  (1 mm); the ring is cut into 72 angular bins, each bin's vertex sits at its ideal
  position on the circle at height h = max z' of its points, and every bin needs a
  point. deform = min over ring edges of ideal / real edge length; fit =
  exp(-1e5 * Var(h)); seal = fit * deform.
- Wrench: a unit mass at the centre of mass, gravity g = 9.8 along the given gravity
  direction; torque about the contact, rotated into the suction frame (directions
  only, no translation); the bending torque is the larger of its components about x'
  and y'; wrench = 1 - min(max|tau| / (k * r * pi), 1), k = 15.6.
- Collision: the cup body, a cylinder of radius r from 1 cm to 10 cm behind the
  contact along -approach, must contain no point of the obstacles.
- quality = seal * wrench * (1 - collision).

On a sampled surface (a depth image) the ring is only as dense as the samples. The
surface reports its sample spacing; where that exceeds the ring's bin size the band is
widened to cover one sample and runs of empty bins shorter than the spacing are filled
by interpolation around the ring (a gap longer than the spacing is a real hole, and
fails). A surface with no reported spacing (dense mesh samples) gets the model exactly
as stated: 1 mm band, every bin needs a point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from service.compiled import compiled
from service.geometry.camera import CameraIntrinsics, pixel_rays, project, ray_planes
from service.types import DEFAULT_CUP_RADIUS_M


@dataclass(frozen=True)
class SuctionModelParams:
    """Constants of the suction model (METHOD.md §7); metres, seconds, kilograms."""

    num_bins: int = 72
    ring_band_m: float = 0.001
    intrusion_m: float = 0.005
    fit_coefficient: float = 1.0e5
    wrench_k: float = 15.6
    gravity_m_s2: float = 9.8
    mass_kg: float = 1.0
    collision_near_m: float = 0.01
    collision_far_m: float = 0.10
    #: Points with |z'| above this multiple of the cup radius take no part in the seal
    #: (higher ones are the collision check's, lower ones are another surface).
    seal_height_window: float = 1.0
    #: Where the surface reports a spacing: band half-width >= this times the spacing,
    #: and empty-bin runs up to this times the spacing (as arc length) are bridged.
    spacing_band_factor: float = 0.75
    spacing_gap_factor: float = 1.5


#: A query radius in metres: one for every centre, or one per centre ((M,) float64).
Radius = float | np.ndarray


class Surface(Protocol):
    """What the seal and collision checks need of a surface."""

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray]:
        """All points within ``radius_m`` (one radius, or one per centre (M,)) of each
        centre (M, 3), as flat pairs: (owner (K,) int64 index of the centre, points
        (K, 3) float), same frame."""
        ...

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray | None:
        """Typical distance between the samples a ``radius_m`` query around each centre
        (M, 3) returns, (M,) metres; None for a surface sampled densely enough for the
        model as stated."""
        ...

    def view_stretch(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
        """(M,) how much farther apart than ``sample_spacing_m`` says the samples lie
        down the surface's slope at each centre, from 1 to ``MAX_VIEW_STRETCH``: a depth
        image samples a surface seen at view angle a 1 / cos(a) sparser down its slope
        than across it. Asked only where ``sample_spacing_m`` gives a spacing."""
        ...


#: Ball queries over fewer centres than this run on one thread: starting worker
#: threads costs more than it saves for a few hundred queries.
PARALLEL_QUERY_MIN = 2048


class SurfaceIndex:
    """A point set (dense mesh samples, or any cloud) behind a KD-tree."""

    def __init__(self, points_m: np.ndarray, spacing_m: float | None = None) -> None:
        self.points_m = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
        self.tree = cKDTree(self.points_m)
        self._spacing_m = spacing_m

    def __len__(self) -> int:
        return int(self.points_m.shape[0])

    def neighbour_rows(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray]:
        """Flat pairs (owner (K,) index of the centre, row (K,) index of the point)."""
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
        if len(self) == 0 or len(centres) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        workers = -1 if len(centres) >= PARALLEL_QUERY_MIN else 1
        lists = self.tree.query_ball_point(
            centres, r=np.asarray(radius_m, dtype=np.float64), workers=workers,
            return_sorted=False
        )
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        if counts.sum() == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        rows = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if len(x)])
        owner = np.repeat(np.arange(len(centres), dtype=np.int64), counts)
        return owner, rows

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray]:
        owner, rows = self.neighbour_rows(centres_m, radius_m)
        return owner, self.points_m[rows]

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray | None:
        if self._spacing_m is None:
            return None
        return np.full(len(centres_m), self._spacing_m)

    def view_stretch(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
        # A point set is taken as sampled evenly: its spacing holds in every direction.
        return np.ones(len(centres_m))


#: Half-width in pixels of the window whose share of readings sets the sample spacing
#: of ``DepthSurface`` (a sparse sensor's pattern, not a single hole), and the least
#: share counted.
DENSITY_WINDOW_PX = 8
MIN_DENSITY = 0.1
#: Half-width (in samples) of the image window DepthSurface gathers per centre; wider
#: windows are strided so the cost per candidate stays bounded.
DEPTH_WINDOW_SAMPLES = 16
#: A surface seen obliquely is sampled sparser down its slope, by 1 / cos(view angle);
#: counted up to this factor (a view angle of 60 degrees). Steeper readings are taken as
#: they are: an edge's, or a wall's seen edge-on, not a face a cup is put on.
MAX_VIEW_STRETCH = 2.0
#: The readings a view angle is taken from lie on one plane with the centre when none is
#: further from it than this share of their distance to the centre.
VIEW_PLANARITY = 0.2


def squared_radius(radius_m: Radius, dtype: np.dtype) -> float | np.ndarray:
    """``radius_m`` squared, to compare squared distances of ``dtype`` against: a single
    radius squared in float64 (numpy compares it in ``dtype``), one per centre (M,)
    squared the same way and cast to ``dtype``, so a centre's limit is the same whether
    it was asked alone or with others."""
    if np.ndim(radius_m) == 0:
        return float(radius_m) * float(radius_m)
    r = np.asarray(radius_m, dtype=np.float64)
    return (r * r).astype(dtype)


def _window_offsets(n: int) -> np.ndarray:
    """(P, 2) integer (du, dv) of a disc of half-width ``n`` samples."""
    dv, du = np.mgrid[-n : n + 1, -n : n + 1]
    disc = du * du + dv * dv <= (n + 1) ** 2
    return np.stack([du[disc], dv[disc]], axis=1)



@compiled
def _gather_window(uv: np.ndarray, stride: np.ndarray, offsets: np.ndarray,
                   depth_flat: np.ndarray, rays_x: np.ndarray, rays_y: np.ndarray,
                   width: int, height: int, centres: np.ndarray, limits: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``DepthSurface.gather``'s pass over each centre's window: the samples at
    ``uv + offset * stride`` (inside the image, with a reading) within ``limits``
    (M,) float32 squared distance of their centre, centre by centre in offset order.
    float32 arithmetic throughout, as the image's points are."""
    num, count = uv.shape[0], offsets.shape[0]
    owner = np.empty(num * count, dtype=np.int64)
    points = np.empty((num * count, 3), dtype=np.float32)
    dist_sq = np.empty(num * count, dtype=np.float32)
    k = 0
    for m in range(num):
        cx, cy, cz, limit = centres[m, 0], centres[m, 1], centres[m, 2], limits[m]
        for o in range(count):
            col = uv[m, 0] + offsets[o, 0] * stride[m]
            row = uv[m, 1] + offsets[o, 1] * stride[m]
            if col < 0 or col >= width or row < 0 or row >= height:
                continue
            flat = row * width + col
            z = depth_flat[flat]
            x = rays_x[flat] * z
            y = rays_y[flat] * z
            dx, dy, dz = x - cx, y - cy, z - cz
            d = dx * dx + dy * dy + dz * dz
            if d <= limit:  # False for a missing reading (NaN)
                owner[k] = m
                points[k, 0], points[k, 1], points[k, 2] = x, y, z
                dist_sq[k] = d
                k += 1
    return owner[:k].copy(), points[:k].copy(), dist_sq[:k].copy()


class DepthSurface:
    """The observed surface of a depth image, queried through the image grid.

    A 3-D ball around a visible point projects inside a pixel window of half-size
    radius * f / (z - radius), so the ball query gathers that window (strided when
    large) instead of building a KD-tree over every reading. Camera frame, metres.

    With ``stride`` s > 1 the surface is every s-th reading along rows and columns (a
    grid such as the scene model's): the same queries over far fewer samples.
    ``window_samples`` bounds the gathered window's half-width in samples; wider
    windows are strided. ``nan_invalid``: ``depth_m`` is float32 with NaN wherever
    there is no reading (and no ``valid_mask``), used as it is without a copy.
    """

    def __init__(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        valid_mask: np.ndarray | None = None,
        *,
        stride: int = 1,
        window_samples: int = DEPTH_WINDOW_SAMPLES,
        nan_invalid: bool = False,
    ) -> None:
        depth = np.asarray(depth_m)[::stride, ::stride]
        if nan_invalid and valid_mask is None and depth.dtype == np.float32:
            # The caller's depth already holds NaN wherever there is no reading.
            self.depth_m = np.ascontiguousarray(depth)
        else:
            depth = depth.astype(np.float32, copy=False)
            if valid_mask is None:
                with np.errstate(invalid="ignore"):
                    valid_mask = np.isfinite(depth) & (depth > 0)
            else:
                valid_mask = np.asarray(valid_mask)[::stride, ::stride]
            self.depth_m = np.where(valid_mask, depth, np.float32(np.nan))
        self.intrinsics = intrinsics
        self.stride = int(stride)
        self.window_samples = int(window_samples)
        self.rays = pixel_rays(intrinsics)[::stride, ::stride]
        self._focal = min(intrinsics.fx, intrinsics.fy) / stride
        self._offsets = _window_offsets(self.window_samples)
        self._depth_flat = self.depth_m.reshape(-1)
        # The rays' x and y, each contiguous (z is 1): gathered per window pixel.
        self._rays_x, self._rays_y = ray_planes(intrinsics, stride)

    def _half_windows(self, centres: np.ndarray, radius_m: Radius) -> np.ndarray:
        z = np.maximum(centres[:, 2] - radius_m, 1e-3)
        return np.ceil(radius_m * self._focal / z)

    def _strides(self, centres: np.ndarray, radius_m: Radius) -> np.ndarray:
        half = self._half_windows(centres, radius_m)
        return np.maximum(1, np.ceil(half / self.window_samples)).astype(np.int64)

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray]:
        owner, points, _ = self.gather(centres_m, radius_m)
        return owner, points

    def gather(
        self, centres_m: np.ndarray, radius_m: Radius
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``neighbourhoods`` with each point's squared distance to its centre:
        (owner (K,) int64, points (K, 3) float32, squared distances (K,) float32). Each
        centre's window and its stride follow its own radius, so what a centre gathers
        does not depend on the other centres of the query."""
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
        if len(centres) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        uv = np.rint(project(centres, self.intrinsics) / self.stride)
        ok = np.all(np.isfinite(uv), axis=1)
        # A centre behind the camera gets a window far off the image: no neighbours.
        uv = np.where(ok[:, None], uv, -(10**6)).astype(np.int64)
        stride = self._strides(centres, radius_m)
        # Only the offsets some centre needs: the window shrinks with the query radius.
        half = int(min(self.window_samples, np.max(np.ceil(
            self._half_windows(centres, radius_m) / stride))))
        offsets = self._offsets[np.max(np.abs(self._offsets), axis=1) <= half]
        offsets = offsets[np.sum(offsets.astype(np.int64) ** 2, axis=1) <= (half + 1) ** 2]
        height, width = self.depth_m.shape
        limit = squared_radius(radius_m, np.dtype(np.float32))
        limits = np.broadcast_to(np.asarray(limit, dtype=np.float32), (len(centres),))
        return _gather_window(uv, stride, np.ascontiguousarray(offsets, dtype=np.int64),
                              self._depth_flat, self._rays_x, self._rays_y, width, height,
                              centres.astype(np.float32), np.ascontiguousarray(limits))

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray | None:
        # One pixel at depth z spans z / f; strided windows sample every stride-th pixel;
        # where only a share of the pixels hold a reading (a sensor whose depth is
        # registered into a larger image leaves every other row empty, say) the readings
        # lie 1 / sqrt(share) further apart.
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
        spacing = centres[:, 2] / self._focal * self._strides(centres, radius_m)
        return spacing / np.sqrt(self.reading_density(centres))

    def _centre_samples(self, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) int64 (column, row) of each centre (M, 3) in the strided image, (0, 0)
        where it does not project; and (M,) bool where it does."""
        uv = np.rint(project(centres, self.intrinsics) / self.stride)
        ok = np.all(np.isfinite(uv), axis=1)
        return np.where(ok[:, None], uv, 0).astype(np.int64), ok

    def view_stretch(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
        # 1 / cos of the angle between each centre's viewing ray and the surface's normal
        # there, from the readings half a ``radius_m`` window to either side along the
        # image's rows and columns; 1 where one of them is missing, where they and the
        # centre do not lie on one plane (an edge or a step, not a slope) or where the
        # angle passes 60 degrees (``MAX_VIEW_STRETCH``).
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
        if len(centres) == 0:
            return np.ones(0)
        uv, ok = self._centre_samples(centres)
        height, width = self.depth_m.shape
        reach = np.maximum(1, np.floor(self._half_windows(centres, radius_m) / 2)
                           ).astype(np.int64)
        # The four readings (+u, -u, +v, -v) as (4, M) arrays of x, y and z.
        du = np.array([[1], [-1], [0], [0]]) * reach
        dv = np.array([[0], [0], [1], [-1]]) * reach
        flat = (np.clip(uv[:, 1] + dv, 0, height - 1) * width
                + np.clip(uv[:, 0] + du, 0, width - 1))
        z = self._depth_flat[flat].astype(np.float64)
        x = self._rays_x[flat] * z
        y = self._rays_y[flat] * z
        # normal = (end +u - end -u) x (end +v - end -v), per component.
        ax, ay, az = x[0] - x[1], y[0] - y[1], z[0] - z[1]
        bx, by, bz = x[2] - x[3], y[2] - y[3], z[2] - z[3]
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        cx, cy, cz = centres[:, 0], centres[:, 1], centres[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            # |cos| of the normal against the viewing ray (the centre's direction).
            cos = np.abs(nx * cx + ny * cy + nz * cz) / (
                length * np.sqrt(cx * cx + cy * cy + cz * cz))
            ex, ey, ez = x - cx, y - cy, z - cz
            off_plane = np.max(np.abs(nx * ex + ny * ey + nz * ez), axis=0) / length
            reach_m = np.mean(np.sqrt(ex * ex + ey * ey + ez * ez), axis=0)
            planar = off_plane <= VIEW_PLANARITY * reach_m
            known = (ok & (length > 0) & planar & np.isfinite(cos)
                     & (cos >= 1.0 / MAX_VIEW_STRETCH))
        return np.where(known, 1.0 / np.where(known, cos, 1.0), 1.0)

    def reading_density(self, centres_m: np.ndarray) -> np.ndarray:
        """(M,) share of the pixels holding a reading in the (2n+1)^2 window around
        each centre's pixel (n = ``DENSITY_WINDOW_PX``), at least ``MIN_DENSITY``."""
        centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
        if len(centres) == 0:
            return np.ones(0)
        uv, ok = self._centre_samples(centres)
        n = max(1, DENSITY_WINDOW_PX // self.stride)
        steps = np.arange(-n, n + 1)
        height, width = self.depth_m.shape
        rows = np.clip(uv[:, 1:2] + steps[None, :], 0, height - 1)  # (M, 2n+1)
        cols = np.clip(uv[:, 0:1] + steps[None, :], 0, width - 1)
        window = np.isfinite(self.depth_m[rows[:, :, None], cols[:, None, :]])
        share = window.reshape(len(centres), -1).mean(axis=1)
        return np.where(ok, np.maximum(share, MIN_DENSITY), 1.0)


@dataclass(frozen=True)
class SuctionScores:
    """Per-candidate scores, each (M,) float64 in [0, 1] (collision: 1.0 = collides)."""

    seal: np.ndarray
    wrench: np.ndarray
    collision: np.ndarray
    quality: np.ndarray


def suction_frames(approaches: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rows x', y', z' of each suction frame; z' = -approach (unit)."""
    z = -np.asarray(approaches, dtype=np.float64).reshape(-1, 3)
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    ref = np.zeros_like(z)
    use_y = np.abs(z[:, 0]) > 0.9
    ref[~use_y, 0] = 1.0
    ref[use_y, 1] = 1.0
    x = ref - np.sum(ref * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def seal_spacing_radius(cup_radius_m: float, params: SuctionModelParams) -> float:
    """The radius ``seal_scores`` asks a surface's sample spacing at: the ring's reach
    within the height window."""
    return math.hypot(cup_radius_m + params.ring_band_m, params.seal_height_window * cup_radius_m)


def ring_band_m(spacing: np.ndarray, stretch: float | np.ndarray, params: SuctionModelParams
                ) -> np.ndarray:
    """(M,) half-width of the seal's ring band where the surface reports a sample
    ``spacing`` (M,) and its ``view_stretch`` (M,): wide enough that samples lying
    ``spacing * stretch`` apart down an oblique surface's slope fall in it all round."""
    return np.maximum(params.ring_band_m, params.spacing_band_factor
                      * np.asarray(spacing, dtype=np.float64) * np.asarray(stretch))


def seal_query_radius_m(spacing: np.ndarray | None, cup_radius_m: float,
                        params: SuctionModelParams, stretch: np.ndarray | None = None
                        ) -> Radius:
    """The radius ``seal_scores`` gathers a surface at, given the sample spacing it reads
    at its contacts (``seal_spacing_radius``) and their ``view_stretch`` (None: 1): each
    contact's ring band within the height window, one radius per contact (M,) where the
    surface reports a spacing (a contact is gathered as widely as its own band needs,
    whatever the other contacts need)."""
    height = params.seal_height_window * cup_radius_m
    if spacing is None:
        return math.hypot(cup_radius_m + params.ring_band_m, height)
    band = ring_band_m(spacing, 1.0 if stretch is None else stretch, params)
    return np.hypot(cup_radius_m + band, height)


def seal_scores(
    surface: Surface,
    contacts_m: np.ndarray,
    approaches: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
    params: SuctionModelParams = SuctionModelParams(),
    *,
    frames: np.ndarray | None = None,
) -> np.ndarray:
    """Seal score (M,) in [0, 1] of suction cups at ``contacts_m`` (M, 3) travelling
    along ``approaches`` (M, 3, unit), on ``surface`` (same frame, metres)."""
    contacts = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3)
    num = len(contacts)
    if num == 0:
        return np.zeros(0)
    frames = suction_frames(approaches) if frames is None else frames
    spacing_radius = seal_spacing_radius(cup_radius_m, params)
    spacing = surface.sample_spacing_m(contacts, spacing_radius)
    seal, gaps = _ring_seal(surface, contacts, frames, cup_radius_m, params, spacing)
    if spacing is not None and np.any(gaps):
        # A ring with gaps on a surface seen obliquely: its readings lie farther apart
        # down the slope than across it, where the spacing is measured. It is read
        # again with a band as wide as that needs; the gaps bridged stay those of the
        # spacing (an edge's gap is not bridged for being seen obliquely).
        redo = np.flatnonzero(gaps)
        stretch = surface.view_stretch(contacts[redo], spacing_radius)
        wider = stretch > 1.0 + 1e-6
        redo, stretch = redo[wider], stretch[wider]
        if len(redo):
            seal[redo] = _ring_seal(surface, contacts[redo], frames[redo], cup_radius_m,
                                    params, np.asarray(spacing)[redo], stretch)[0]
    return seal


def _ring_seal(
    surface: Surface, contacts: np.ndarray, frames: np.ndarray, cup_radius_m: float,
    params: SuctionModelParams, spacing: np.ndarray | None,
    stretch: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(seal (M,), gaps (M,) bool: the ring had gaps too long to bridge, and nothing
    intruded) of ``seal_scores`` with the ring band of ``spacing`` (None: the surface
    is dense) widened by ``stretch`` (None: 1)."""
    num = len(contacts)
    r = float(cup_radius_m)
    bins = params.num_bins
    height_window = params.seal_height_window * r
    bin_arc = 2 * math.pi * r / bins
    if spacing is None:
        band = np.full(num, params.ring_band_m)
        max_gap = np.zeros(num, dtype=np.int64)
    else:
        spacing = np.asarray(spacing, dtype=np.float64)
        band = ring_band_m(spacing, 1.0 if stretch is None else stretch, params)
        max_gap = np.floor(params.spacing_gap_factor * spacing / bin_arc).astype(np.int64)
    query_radius = seal_query_radius_m(spacing, r, params, stretch)
    owner, points = surface.neighbourhoods(contacts, query_radius)
    heights, intruded = _ring_heights(
        np.asarray(owner, dtype=np.int64), np.asarray(points),
        np.ascontiguousarray(contacts, dtype=np.float64),
        np.ascontiguousarray(frames, dtype=np.float64), np.asarray(band, dtype=np.float64),
        r, height_window, float(params.intrusion_m), bins)
    chord = 2 * r * math.sin(math.pi / bins)
    return _ring_quality(heights, intruded, max_gap, chord, float(params.fit_coefficient))


@compiled
def _ring_heights(owner: np.ndarray, points: np.ndarray, contacts: np.ndarray,
                  frames: np.ndarray, band: np.ndarray, r: float, height_window: float,
                  intrusion: float, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """One pass over the (contact, point) pairs: (M, B) the highest z' of each ring
    bin's points (-inf: none), (M,) bool a point inside the ring rose above
    ``intrusion``. ``owner`` (K,) is each pair's contact, ``points`` (K, 3)."""
    num = contacts.shape[0]
    heights = np.full((num, bins), -np.inf)
    intruded = np.zeros(num, dtype=np.bool_)
    for k in range(owner.shape[0]):
        m = owner[k]
        d0 = np.float64(points[k, 0]) - contacts[m, 0]
        d1 = np.float64(points[k, 1]) - contacts[m, 1]
        d2 = np.float64(points[k, 2]) - contacts[m, 2]
        # Height along the cup's axis and distance from it; the angle only on the ring.
        zp = d0 * frames[m, 2, 0] + d1 * frames[m, 2, 1] + d2 * frames[m, 2, 2]
        if not abs(zp) <= height_window:
            continue
        rho = math.sqrt(max(d0 * d0 + d1 * d1 + d2 * d2 - zp * zp, 0.0))
        if rho < r and zp > intrusion:
            intruded[m] = True
        if abs(rho - r) < band[m]:
            angle = math.atan2(
                d0 * frames[m, 1, 0] + d1 * frames[m, 1, 1] + d2 * frames[m, 1, 2],
                d0 * frames[m, 0, 0] + d1 * frames[m, 0, 1] + d2 * frames[m, 0, 2])
            b = int(math.floor((angle + math.pi) / (2 * math.pi) * bins)) % bins
            if zp > heights[m, b]:
                heights[m, b] = zp
    return heights, intruded


@compiled
def _ring_quality(heights: np.ndarray, intruded: np.ndarray, max_gap: np.ndarray,
                  chord: float, fit_coefficient: float) -> tuple[np.ndarray, np.ndarray]:
    """(seal (M,), gaps (M,) bool) of the rings' bin heights (M, B) (-inf: empty):
    runs of empty bins no longer than ``max_gap`` (M,) are bridged by linear
    interpolation around the ring; a longer run (or an empty ring) fails the seal and,
    where nothing ``intruded``, counts as gaps. deform = chord / the longest ring edge,
    fit = exp(-fit_coefficient * Var(h))."""
    num, bins = heights.shape
    seal = np.zeros(num)
    gaps = np.zeros(num, dtype=np.bool_)
    filled = np.empty(bins)
    for m in range(num):
        h = heights[m]
        first = -1
        for b in range(bins):
            if h[b] > -np.inf:
                first = b
                break
        ok = first >= 0
        if ok:
            longest = 0
            prev = first  # position along the unrolled ring
            for s in range(1, bins + 1):
                b = (first + s) % bins
                if h[b] > -np.inf:
                    gap = first + s - prev - 1
                    longest = max(longest, gap)
                    lo = h[prev % bins]
                    for t in range(1, gap + 1):
                        filled[(prev + t) % bins] = lo + (h[b] - lo) * (t / (gap + 1))
                    filled[b] = h[b]
                    prev = first + s
            ok = longest <= max_gap[m]
        if intruded[m]:
            continue
        if not ok:
            gaps[m] = True
            continue
        steepest = 0.0
        mean = 0.0
        for b in range(bins):
            step = filled[(b + 1) % bins] - filled[b]
            steepest = max(steepest, step * step)
            mean += filled[b]
        mean /= bins
        var = 0.0
        for b in range(bins):
            var += (filled[b] - mean) ** 2
        var /= bins
        seal[m] = math.exp(-fit_coefficient * var) * (chord / math.sqrt(chord * chord + steepest))
    return seal, gaps


def wrench_scores(
    contacts_m: np.ndarray,
    approaches: np.ndarray,
    com_m: np.ndarray,
    gravity: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
    params: SuctionModelParams = SuctionModelParams(),
    *,
    frames: np.ndarray | None = None,
) -> np.ndarray:
    """Wrench score (M,) in [0, 1]: how well the cup resists the bending torque of a
    unit mass at ``com_m`` (M, 3) under gravity along ``gravity`` (3,) (a direction in
    the contacts' frame, e.g. base -z)."""
    contacts = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3)
    if len(contacts) == 0:
        return np.zeros(0)
    frames = suction_frames(approaches) if frames is None else frames
    g = np.asarray(gravity, dtype=np.float64).reshape(3)
    g = g / np.linalg.norm(g)
    force = params.mass_kg * params.gravity_m_s2 * g
    lever = np.asarray(com_m, dtype=np.float64).reshape(-1, 3) - contacts
    torque = np.cross(lever, force)
    local = np.einsum("mij,mj->mi", frames, torque)
    bending = np.max(np.abs(local[:, :2]), axis=1)
    limit = params.wrench_k * cup_radius_m * math.pi
    return 1.0 - np.minimum(bending / limit, 1.0)


def collision_mask(
    obstacles: Surface,
    contacts_m: np.ndarray,
    approaches: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
    params: SuctionModelParams = SuctionModelParams(),
    *,
    frames: np.ndarray | None = None,
) -> np.ndarray:
    """(M,) bool: the cup body (radius r, from ``collision_near_m`` to
    ``collision_far_m`` behind the contact) contains a point of ``obstacles``."""
    contacts = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3)
    num = len(contacts)
    if num == 0:
        return np.zeros(0, dtype=bool)
    frames = suction_frames(approaches) if frames is None else frames
    near, far = params.collision_near_m, params.collision_far_m
    centres = contacts + frames[:, 2] * (near + far) / 2
    radius = math.hypot((far - near) / 2, cup_radius_m)
    owner, points = obstacles.neighbourhoods(centres, radius)
    return _cup_hits(np.asarray(owner, dtype=np.int64), np.asarray(points),
                     np.ascontiguousarray(contacts), np.ascontiguousarray(frames, dtype=np.float64),
                     float(near), float(far), float(cup_radius_m) ** 2)


@compiled
def _cup_hits(owner: np.ndarray, points: np.ndarray, contacts: np.ndarray, frames: np.ndarray,
              near: float, far: float, radius_sq: float) -> np.ndarray:
    """(M,) bool: some (contact, point) pair's point lies in its contact's cup body,
    ``near`` to ``far`` along z' and within the radius of the z' axis."""
    hit = np.zeros(contacts.shape[0], dtype=np.bool_)
    for k in range(owner.shape[0]):
        m = owner[k]
        if hit[m]:
            continue
        d0 = np.float64(points[k, 0]) - contacts[m, 0]
        d1 = np.float64(points[k, 1]) - contacts[m, 1]
        d2 = np.float64(points[k, 2]) - contacts[m, 2]
        z = frames[m, 2, 0] * d0 + frames[m, 2, 1] * d1 + frames[m, 2, 2] * d2
        if z < near or z > far:
            continue
        x = frames[m, 0, 0] * d0 + frames[m, 0, 1] * d1 + frames[m, 0, 2] * d2
        y = frames[m, 1, 0] * d0 + frames[m, 1, 1] * d1 + frames[m, 1, 2] * d2
        if x * x + y * y < radius_sq:
            hit[m] = True
    return hit


#: Candidates scored per batch: bounds the memory of the (candidate, point) pairs.
SCORE_CHUNK = 64


def score_suction(
    surface: Surface,
    contacts_m: np.ndarray,
    approaches: np.ndarray,
    com_m: np.ndarray,
    gravity: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
    *,
    obstacles: Surface | None = None,
    params: SuctionModelParams = SuctionModelParams(),
    chunk: int = SCORE_CHUNK,
) -> SuctionScores:
    """Seal, wrench, collision and quality of M suction candidates.

    Args:
        surface: the surface the cup seals on (dense mesh samples, or the observed depth).
        contacts_m: (M, 3) contact points on the surface, metres.
        approaches: (M, 3) unit directions the cup travels along (about -normal).
        com_m: (M, 3) centre of mass of the object each contact would lift.
        gravity: (3,) direction of gravity in the same frame (base: [0, 0, -1]).
        cup_radius_m: suction cup radius r.
        obstacles: what the cup body must not hit; defaults to ``surface``.
        params: model constants.
        chunk: candidates per batch.
    """
    contacts = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3)
    approaches = np.asarray(approaches, dtype=np.float64).reshape(-1, 3)
    com = np.asarray(com_m, dtype=np.float64).reshape(-1, 3)
    obstacles = surface if obstacles is None else obstacles
    seal, wrench, collision = [], [], []
    for start in range(0, len(contacts), chunk):
        part = slice(start, start + chunk)
        frames = suction_frames(approaches[part])
        seal.append(
            seal_scores(
                surface, contacts[part], approaches[part], cup_radius_m, params, frames=frames
            )
        )
        wrench.append(
            wrench_scores(
                contacts[part], approaches[part], com[part], gravity, cup_radius_m, params,
                frames=frames,
            )
        )
        collision.append(
            collision_mask(obstacles, contacts[part], approaches[part], cup_radius_m, params,
                           frames=frames)
        )
    if not seal:
        empty = np.zeros(0)
        return SuctionScores(empty, empty, empty, empty)
    seal_a, wrench_a = np.concatenate(seal), np.concatenate(wrench)
    coll_a = np.concatenate(collision).astype(np.float64)
    return SuctionScores(seal_a, wrench_a, coll_a, seal_a * wrench_a * (1.0 - coll_a))
