"""Draw ranked grasps on a false-colour depth image, with Pillow.

Each grasp gets a numbered marker at its contact pixel and an arrow along its
approach: the grasp is taken into the camera frame with the inverse of
``camera_to_base`` and the arrow's tail (a point back along the approach) is
projected with the intrinsics, so a grasp from the side shows a long arrow and one
straight along the optical axis almost none. Marker and arrow colours run from red
(score 0) through yellow to green (score 1).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from clients.depth_io import depth_to_metres
from clients.types import PredictResult
from service.schemas import DEFAULT_DEPTH_SCALE, Intrinsics

PathLike = str | os.PathLike[str]
RGB = tuple[int, int, int]

#: Depth colours from near to far (light to dark blue), so that the warm score
#: colours of the markers stand out everywhere.
DEPTH_PALETTE: tuple[RGB, ...] = ((236, 246, 255), (120, 180, 225), (40, 90, 160), (12, 22, 64))
#: Colour of pixels without a depth reading.
NO_DEPTH_RGB: RGB = (0, 0, 0)
#: Score colours at 0, 0.5 and 1.
SCORE_PALETTE: tuple[RGB, ...] = ((220, 40, 30), (245, 200, 25), (40, 190, 70))
OUTLINE_RGB: RGB = (0, 0, 0)
LABEL_RGB: RGB = (255, 255, 255)

#: Percentiles of the valid depth mapped to the ends of the palette (robust to outliers).
DEPTH_PERCENTILES = (2.0, 98.0)
#: Metres back along the approach where the arrow starts.
ARROW_LENGTH_M = 0.08
#: Arrow head: length in pixels and half-angle.
ARROW_HEAD_PX = 7.0
ARROW_HEAD_HALF_ANGLE_RAD = math.radians(25.0)
#: Arrows shorter than this outside the marker are not drawn (approach along the view ray).
MIN_ARROW_PX = 2.0
ARROW_WIDTH_PX = 2
#: Marker radius as a fraction of the shorter image side, with a floor in pixels.
MARKER_RADIUS_FRACTION = 1.0 / 80.0
MIN_MARKER_RADIUS_PX = 4
LABEL_STROKE_PX = 2


def _palette_lookup(t: np.ndarray, palette: Sequence[RGB]) -> np.ndarray:
    """Colours (..., 3) uint8 for positions ``t`` in [0, 1] along a piecewise-linear palette."""
    stops = np.linspace(0.0, 1.0, len(palette))
    colours = np.asarray(palette, dtype=np.float64)
    t = np.clip(t, 0.0, 1.0)
    channels = [np.interp(t, stops, colours[:, c]) for c in range(3)]
    return np.rint(np.stack(channels, axis=-1)).astype(np.uint8)


def score_colour(score: float) -> RGB:
    """The marker colour of a score in [0, 1]: red, yellow, green."""
    r, g, b = _palette_lookup(np.asarray(score, dtype=np.float64), SCORE_PALETTE).tolist()
    return int(r), int(g), int(b)


def colorize_depth(depth_m: np.ndarray) -> np.ndarray:
    """False-colour (H, W, 3) uint8 of a (H, W) depth in metres (NaN = no reading, black)."""
    valid = np.isfinite(depth_m)
    rgb = np.empty((*depth_m.shape, 3), dtype=np.uint8)
    rgb[:] = NO_DEPTH_RGB
    if not valid.any():
        return rgb
    near, far = np.percentile(depth_m[valid], DEPTH_PERCENTILES)
    span = far - near if far > near else 1.0
    rgb[valid] = _palette_lookup((depth_m[valid] - near) / span, DEPTH_PALETTE)
    return rgb


def project_points(points_cam_m: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) pixels [u, v] of (N, 3) camera-frame points (metres, z > 0), with skew."""
    x, y, z = points_cam_m[:, 0], points_cam_m[:, 1], points_cam_m[:, 2]
    u = intrinsics.fx * x / z + intrinsics.skew * y / z + intrinsics.cx
    v = intrinsics.fy * y / z + intrinsics.cy
    return np.stack([u, v], axis=1)


def _to_camera(result: PredictResult, camera_to_base: Any) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) metres and approaches (N, 3) in the camera frame."""
    positions, approaches = result.positions, result.approaches
    if result.frame != "base" or camera_to_base is None:
        return positions, approaches
    T_base_cam = np.asarray(camera_to_base, dtype=np.float64)
    R, t = T_base_cam[:3, :3], T_base_cam[:3, 3]
    # Inverse of a rigid transform: p_cam = R^T (p_base - t); directions rotate only.
    return (positions - t) @ R, approaches @ R


def _draw_arrow(
    draw: ImageDraw.ImageDraw,
    tail: np.ndarray,
    contact: np.ndarray,
    colour: RGB,
    stop_short_px: float,
) -> None:
    """An arrow from ``tail`` towards ``contact``, its head ``stop_short_px`` before it."""
    direction = contact - tail
    length = float(np.hypot(*direction))
    if not np.isfinite(length) or length < MIN_ARROW_PX + stop_short_px:
        return
    unit = direction / length
    head = contact - unit * stop_short_px
    back = -unit * ARROW_HEAD_PX
    wings = []
    for sign in (1.0, -1.0):
        c, s = (
            math.cos(sign * ARROW_HEAD_HALF_ANGLE_RAD),
            math.sin(sign * ARROW_HEAD_HALF_ANGLE_RAD),
        )
        wings.append(head + np.array([c * back[0] - s * back[1], s * back[0] + c * back[1]]))
    segments = [(tail, head), *((head, wing) for wing in wings)]
    # A dark halo under the coloured stroke keeps the arrow visible on any depth colour.
    for fill, width in ((OUTLINE_RGB, ARROW_WIDTH_PX + 2), (colour, ARROW_WIDTH_PX)):
        for start, end in segments:
            draw.line([tuple(start), tuple(end)], fill=fill, width=width)


def render_overlay(
    depth: np.ndarray,
    result: PredictResult,
    intrinsics: Intrinsics,
    camera_to_base: Any = None,
    *,
    scale: float = DEFAULT_DEPTH_SCALE,
) -> Image.Image:
    """The grasps drawn over the false-colour depth image.

    Args:
        depth: (H, W) depth as sent (uint16 with ``scale`` metres per unit, or float metres).
        result: the prediction.
        intrinsics: the intrinsics of ``depth``.
        camera_to_base: the (4, 4) T_base_cam of the request, used to bring base-frame
            grasps back into the camera frame for the approach arrows.
        scale: metres per unit of integer depth.

    Returns:
        An RGB image of the depth's size; the best grasp is drawn last (on top).
    """
    image = Image.fromarray(colorize_depth(depth_to_metres(np.asarray(depth), scale)))
    draw = ImageDraw.Draw(image)
    radius = max(MIN_MARKER_RADIUS_PX, round(min(image.size) * MARKER_RADIUS_FRACTION))

    positions_cam, approaches_cam = _to_camera(result, camera_to_base)
    tails_cam = positions_cam - ARROW_LENGTH_M * approaches_cam
    in_front = (positions_cam[:, 2] > 0) & (tails_cam[:, 2] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        arrow_offsets = project_points(tails_cam, intrinsics) - project_points(
            positions_cam, intrinsics
        )

    for index in reversed(range(len(result))):
        grasp = result.grasps[index]
        colour = score_colour(grasp.score)
        centre = np.asarray(grasp.pixel[:2], dtype=np.float64)
        if in_front[index]:
            _draw_arrow(draw, centre + arrow_offsets[index], centre, colour, radius)
        u, v = centre
        draw.ellipse(
            [u - radius, v - radius, u + radius, v + radius],
            fill=colour,
            outline=OUTLINE_RGB,
            width=1,
        )
        draw.text(
            (u + radius + 1, v - radius - 1),
            str(grasp.rank),
            fill=LABEL_RGB,
            stroke_width=LABEL_STROKE_PX,
            stroke_fill=OUTLINE_RGB,
        )
    return image


def save_overlay(
    path: PathLike,
    depth: np.ndarray,
    result: PredictResult,
    intrinsics: Intrinsics,
    camera_to_base: Any = None,
    *,
    scale: float = DEFAULT_DEPTH_SCALE,
) -> None:
    """Render :func:`render_overlay` and write it to ``path`` (format from the suffix)."""
    render_overlay(depth, result, intrinsics, camera_to_base, scale=scale).save(path)
