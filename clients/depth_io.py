"""Read depth images from disk (16-bit PNG/TIFF, float TIFF, NPY) and convert to metres."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from service.schemas import DEFAULT_DEPTH_SCALE

PathLike = str | os.PathLike[str]

#: Pillow modes that hold 16-bit unsigned depth.
UINT16_MODES = frozenset({"I;16", "I;16L", "I;16B", "I;16N"})
#: Pillow mode of 32-bit integer images (some 16-bit PNG readers give this).
INT32_MODE = "I"
#: Pillow mode of 32-bit float images (float TIFF, metres).
FLOAT_MODE = "F"
NPY_SUFFIX = ".npy"


def read_depth(path: PathLike) -> np.ndarray:
    """A depth image (H, W): uint16 units from PNG/TIFF/NPY, float32 metres from float files.

    Raises:
        ValueError: the file is not single-channel 16-bit or float depth (8-bit and
            colour images are rejected rather than misread as depth).
    """
    file = Path(path)
    if file.suffix.lower() == NPY_SUFFIX:
        depth = np.load(file, allow_pickle=False)
    else:
        with Image.open(file) as image:
            mode = image.mode
            if mode in UINT16_MODES:
                depth = np.asarray(image).astype(np.uint16)
            elif mode == INT32_MODE:
                depth = np.asarray(image)
            elif mode == FLOAT_MODE:
                depth = np.asarray(image, dtype=np.float32)
            else:
                raise ValueError(f"{file}: image mode {mode!r} is not 16-bit or float depth")
    if depth.ndim != 2:
        raise ValueError(f"{file}: depth must be 2-D, got shape {depth.shape}")
    if depth.dtype.kind in "iu" and depth.dtype != np.uint16:
        if depth.min() < 0 or depth.max() > np.iinfo(np.uint16).max:
            raise ValueError(f"{file}: integer depth does not fit 16 bits")
        depth = depth.astype(np.uint16)
    elif depth.dtype.kind == "f":
        depth = depth.astype(np.float32)
    elif depth.dtype != np.uint16:
        raise ValueError(f"{file}: depth dtype {depth.dtype} is neither integer nor float")
    return depth


def read_mask(path: PathLike) -> np.ndarray:
    """An ROI mask (H, W) bool from any image (nonzero = may be grasped) or an NPY file."""
    file = Path(path)
    if file.suffix.lower() == NPY_SUFFIX:
        mask = np.load(file, allow_pickle=False)
    else:
        with Image.open(file) as image:
            mask = np.asarray(image)
    if mask.ndim == 3:
        mask = mask.any(axis=2)
    if mask.ndim != 2:
        raise ValueError(f"{file}: mask must be 2-D, got shape {mask.shape}")
    return mask != 0


def depth_to_metres(depth: np.ndarray, scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """(H, W) float32 metres with NaN for no reading (0, negative, NaN, inf).

    ``scale`` is metres per unit for integer depth; float depth is taken as metres.
    """
    if depth.dtype.kind == "f":
        depth_m = depth.astype(np.float32, copy=True)
    else:
        depth_m = depth.astype(np.float32) * np.float32(scale)
    depth_m[~np.isfinite(depth_m) | (depth_m <= 0)] = np.nan
    return depth_m
