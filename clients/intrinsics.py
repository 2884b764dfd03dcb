"""Pinhole intrinsics from the formats cameras and robots actually hand out.

Every function returns :class:`service.schemas.Intrinsics` (pixels:
K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], width, height). Distortion is not
part of the wire contract: the depth image is assumed rectified (a RealSense depth
stream is), and non-zero distortion coefficients are logged.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from service.schemas import Intrinsics

logger = logging.getLogger(__name__)

#: Size of the flattened 3x3 K of a CameraInfo message.
K_SIZE = 9
K_SHAPE = (3, 3)
#: Tolerance for the fixed entries of K (the zeros and the 1).
K_FIXED_ENTRY_TOL = 1e-6

PathLike = str | os.PathLike[str]


def from_matrix(K: Any, width: int, height: int) -> Intrinsics:
    """Intrinsics from a 3x3 K matrix (array-like, pixels) and the image size.

    Raises:
        ValueError: K is not 3x3 or its fixed entries are not [0, ., .], [0, 0, 1].
    """
    matrix = np.asarray(K, dtype=np.float64)
    if matrix.size == K_SIZE and matrix.shape != K_SHAPE:
        matrix = matrix.reshape(K_SHAPE)
    if matrix.shape != K_SHAPE:
        raise ValueError(f"K must be 3x3, got shape {matrix.shape}")
    fixed = np.array([matrix[1, 0], matrix[2, 0], matrix[2, 1], matrix[2, 2] - 1.0])
    if not np.all(np.abs(fixed) <= K_FIXED_ENTRY_TOL):
        raise ValueError(
            f"K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {matrix.tolist()}"
        )
    return Intrinsics(
        fx=float(matrix[0, 0]),
        fy=float(matrix[1, 1]),
        cx=float(matrix[0, 2]),
        cy=float(matrix[1, 2]),
        skew=float(matrix[0, 1]),
        width=int(width),
        height=int(height),
    )


def from_realsense(intrinsics: Any) -> Intrinsics:
    """Intrinsics from a ``pyrealsense2.intrinsics`` (or any object with its attributes).

    Reads ``fx, fy, ppx, ppy, width, height``; pyrealsense2 itself is not needed.
    """
    try:
        values = {n: getattr(intrinsics, n) for n in ("fx", "fy", "ppx", "ppy", "width", "height")}
    except AttributeError as exc:
        raise TypeError(f"not a RealSense intrinsics object: {exc}") from exc
    coeffs = getattr(intrinsics, "coeffs", None)
    if coeffs is not None and np.any(np.asarray(coeffs, dtype=np.float64) != 0):
        logger.info(
            "ignoring RealSense distortion coefficients %s (depth is rectified)", list(coeffs)
        )
    return Intrinsics(
        fx=float(values["fx"]),
        fy=float(values["fy"]),
        cx=float(values["ppx"]),
        cy=float(values["ppy"]),
        width=int(values["width"]),
        height=int(values["height"]),
    )


def _field(source: Any, *names: str) -> Any:
    for name in names:
        if isinstance(source, Mapping):
            if name in source:
                return source[name]
        elif hasattr(source, name):
            return getattr(source, name)
    return None


def _read_text(source: PathLike) -> str:
    return Path(source).read_text(encoding="utf-8")


def _load_mapping(source: Any) -> Any:
    """A mapping as is; YAML/JSON text parsed; otherwise a path whose file is parsed."""
    if isinstance(source, Mapping):
        return source
    if isinstance(source, os.PathLike):
        return yaml.safe_load(_read_text(source))
    if isinstance(source, str):
        parsed = yaml.safe_load(source)
        if isinstance(parsed, Mapping):
            return parsed
        return yaml.safe_load(_read_text(source))
    return source


def from_camera_info(source: Any) -> Intrinsics:
    """Intrinsics from a ROS ``sensor_msgs/CameraInfo``.

    Args:
        source: the message as a dict (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d`` field
            names, ``width``, ``height``), a message object with those attributes, or
            YAML text / a YAML file path in either the message layout or the
            ``camera_calibration_parsers`` layout (``camera_matrix: {rows, cols, data}``,
            ``image_width``, ``image_height``).
    """
    message = _load_mapping(source)
    if message is None or isinstance(message, str | bytes | list):
        raise ValueError("CameraInfo source is not a mapping or message object")
    camera_matrix = _field(message, "camera_matrix")
    if camera_matrix is not None:
        data = _field(camera_matrix, "data")
        width = _field(message, "image_width", "width")
        height = _field(message, "image_height", "height")
    else:
        data = _field(message, "K", "k")
        width = _field(message, "width", "image_width")
        height = _field(message, "height", "image_height")
    if data is None:
        raise ValueError("CameraInfo has no K / k / camera_matrix.data")
    if width is None or height is None:
        raise ValueError("CameraInfo has no width/height (image_width/image_height)")
    distortion = _field(message, "D", "d")
    if distortion is None:
        distortion = _field(_field(message, "distortion_coefficients") or {}, "data")
    if distortion is not None and np.any(np.asarray(distortion, dtype=np.float64) != 0):
        logger.info("ignoring CameraInfo distortion %s (depth assumed rectified)", list(distortion))
    return from_matrix(np.asarray(data, dtype=np.float64).reshape(-1), int(width), int(height))


def from_mapping(source: Mapping[str, Any]) -> Intrinsics:
    """Intrinsics from a mapping in the wire layout, a CameraInfo, or RealSense names."""
    if "fx" in source and ("cx" in source or "ppx" in source):
        return Intrinsics(
            fx=float(source["fx"]),
            fy=float(source["fy"]),
            cx=float(source.get("cx", source.get("ppx"))),
            cy=float(source.get("cy", source.get("ppy"))),
            skew=float(source.get("skew", 0.0)),
            width=int(source["width"]),
            height=int(source["height"]),
        )
    if "intrinsics" in source and isinstance(source["intrinsics"], Mapping):
        return from_mapping(source["intrinsics"])
    return from_camera_info(source)


def from_text_file(path: PathLike, width: int, height: int) -> Intrinsics:
    """Intrinsics from a whitespace-separated 3x3 K text file and the image size."""
    return from_matrix(np.loadtxt(Path(path), dtype=np.float64), width, height)


def load_intrinsics(
    path: PathLike, width: int | None = None, height: int | None = None
) -> Intrinsics:
    """Intrinsics from a file of any supported layout, detected from its content.

    YAML or JSON (the wire layout ``{fx, fy, cx, cy, width, height}``, a CameraInfo,
    a calibration-parser file) carries its own size; a plain 3x3 K text file needs
    ``width`` and ``height`` (the CLI takes them from the depth image). When both are
    known they must agree.
    """
    text = _read_text(path)
    try:
        parsed = yaml.safe_load(text)
    except yaml.YAMLError:
        parsed = None
    if isinstance(parsed, Mapping):
        intrinsics = from_mapping(parsed)
    else:
        if width is None or height is None:
            raise ValueError(f"{path}: a 3x3 K text file needs the image width and height")
        intrinsics = from_text_file(path, width, height)
    if (
        width is not None
        and height is not None
        and (intrinsics.width, intrinsics.height) != (width, height)
    ):
        raise ValueError(
            f"{path}: intrinsics are for {intrinsics.width}x{intrinsics.height}, "
            f"the image is {width}x{height}"
        )
    return intrinsics
