"""The ``camera_to_base`` transform from calibration files.

The result is always T_base_cam: a (4, 4) float64 homogeneous matrix with
p_base = T_base_cam @ p_camera, metres. Rigidity is checked by the service (422);
this module checks shape and finiteness so a broken file fails before sending.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from clients.types import quaternion_to_matrix

HOMOGENEOUS_SHAPE = (4, 4)
HOMOGENEOUS_SIZE = 16
#: Mapping keys under which calibration files keep the matrix itself.
MATRIX_KEYS = ("camera_to_base", "T_base_cam", "matrix", "transform", "T", "data")
#: Keys of a translation + quaternion [x, y, z, w] layout (tf / hand-eye tools).
TRANSLATION_KEYS = ("translation", "position")
ROTATION_KEYS = ("rotation", "quaternion", "orientation")

PathLike = str | os.PathLike[str]


def _xyz(value: Any) -> list[float]:
    if isinstance(value, Mapping):
        return [float(value[k]) for k in ("x", "y", "z")]
    return [float(v) for v in value]


def _xyzw(value: Any) -> list[float]:
    if isinstance(value, Mapping):
        return [float(value[k]) for k in ("x", "y", "z", "w")]
    return [float(v) for v in value]


def from_translation_quaternion(translation_m: Any, quaternion_xyzw: Any) -> np.ndarray:
    """T (4, 4) float64 from a translation [x, y, z] (metres) and a quaternion [x, y, z, w]."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(np.asarray(_xyzw(quaternion_xyzw)))
    T[:3, 3] = _xyz(translation_m)
    return T


def as_matrix(value: Any) -> np.ndarray:
    """T (4, 4) float64 from a nested list, 16 numbers, or a mapping holding either.

    Mappings may hold the matrix under one of ``MATRIX_KEYS`` (also as
    ``{rows, cols, data}``), or a translation with a quaternion [x, y, z, w]
    (``translation``/``position`` and ``rotation``/``quaternion``/``orientation``).
    """
    if isinstance(value, Mapping):
        for key in MATRIX_KEYS:
            if key in value:
                return as_matrix(value[key])
        translation = next((value[k] for k in TRANSLATION_KEYS if k in value), None)
        rotation = next((value[k] for k in ROTATION_KEYS if k in value), None)
        if translation is not None and rotation is not None:
            return from_translation_quaternion(translation, rotation)
        raise ValueError(f"no 4x4 matrix or translation + rotation in keys {sorted(value)}")
    matrix = np.asarray(value, dtype=np.float64)
    if matrix.size == HOMOGENEOUS_SIZE:
        matrix = matrix.reshape(HOMOGENEOUS_SHAPE)
    if matrix.shape != HOMOGENEOUS_SHAPE:
        raise ValueError(f"camera_to_base must be 4x4, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError("camera_to_base must be finite")
    return matrix


def load_extrinsics(path: PathLike) -> np.ndarray:
    """T_base_cam (4, 4) float64 from a 4x4 text file, or a JSON/YAML file (see as_matrix)."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        parsed = yaml.safe_load(text)
    except yaml.YAMLError:
        parsed = None
    if isinstance(parsed, Mapping | list):
        return as_matrix(parsed)
    return as_matrix(np.loadtxt(Path(path), dtype=np.float64))
