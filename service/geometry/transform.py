"""Rigid transforms: validation of ``camera_to_base`` and application to points/directions.

``T_base_cam`` is the 4x4 homogeneous transform with ``p_base = T_base_cam @ p_cam``
(API.md, thesis eq. 2.2/2.3).
"""

from __future__ import annotations

import numpy as np

from service.errors import InvalidFieldError

#: Largest |R^T R - I| entry accepted as "orthonormal" (calibration files often carry
#: 5-6 significant digits, so exact orthonormality cannot be demanded).
ORTHONORMAL_TOL = 1.0e-3
#: Largest deviation of the last row from [0, 0, 0, 1].
LAST_ROW_TOL = 1.0e-9
#: Tolerance of ``is_identity``.
IDENTITY_TOL = 1.0e-9
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def validate_rigid(T: object, field: str = "camera_to_base") -> np.ndarray:
    """Check that ``T`` is a proper rigid transform and return it as (4, 4) float64.

    Checks, in order: shape 4x4, every entry finite, last row [0, 0, 0, 1], rotation
    block orthonormal within ``ORTHONORMAL_TOL`` (no scale or shear), det(R) = +1 (no
    reflection). Each failure raises ``InvalidFieldError(field=field)`` saying why.
    The returned matrix has its rotation block snapped to the nearest rotation (SVD),
    so that directions keep unit length after ``transform_directions``.
    """
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(f"must be a 4x4 matrix of numbers ({exc})", field=field) from exc
    if M.shape != (4, 4):
        raise InvalidFieldError(f"must be a 4x4 matrix, got shape {M.shape}", field=field)
    if not np.all(np.isfinite(M)):
        raise InvalidFieldError("every entry must be finite (found NaN or inf)", field=field)
    if np.max(np.abs(M[3] - _LAST_ROW)) > LAST_ROW_TOL:
        raise InvalidFieldError(
            f"last row must be [0, 0, 0, 1], got {M[3].tolist()}", field=field
        )
    R = M[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHONORMAL_TOL:
        raise InvalidFieldError(
            f"rotation block is not orthonormal (scale or shear; max |R^T R - I| = {err:.3g})",
            field=field,
        )
    det = float(np.linalg.det(R))
    if det < 0:
        raise InvalidFieldError(f"rotation block is a reflection (det = {det:.0f})", field=field)
    U, _, Vt = np.linalg.svd(R)
    M[:3, :3] = U @ Vt
    return M


def is_identity(T: np.ndarray, tol: float = IDENTITY_TOL) -> bool:
    """True when ``T`` (4, 4) equals the identity within ``tol`` entry-wise."""
    return bool(np.max(np.abs(np.asarray(T, dtype=np.float64) - np.eye(4))) <= tol)


def _rotate(R: np.ndarray, vectors: np.ndarray, t: np.ndarray | None) -> np.ndarray:
    # Column by column rather than ``vectors @ R.T``: a (N, 3) x (3, 3) product goes to
    # BLAS, whose thread pool costs more than the arithmetic for this shape (and much
    # more on a busy machine).
    dtype = vectors.dtype if vectors.dtype.kind == "f" else np.float64
    v = vectors.astype(dtype, copy=False).reshape(-1, 3)
    out = np.empty(v.shape, dtype=dtype)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    for i in range(3):
        row = R[i].astype(dtype)
        np.multiply(x, row[0], out=out[:, i])
        out[:, i] += y * row[1]
        out[:, i] += z * row[2]
        if t is not None:
            out[:, i] += t[i]
    return out.reshape(vectors.shape)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply the rigid ``T`` (4, 4) to points (N, 3): ``R p + t``; keeps a float dtype."""
    points = np.asarray(points)
    T = np.asarray(T, dtype=np.float64)
    return _rotate(T[:3, :3], points, T[:3, 3])


def transform_directions(T: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Rotate directions (N, 3) by the rotation block of ``T`` only (no translation)."""
    directions = np.asarray(directions)
    T = np.asarray(T, dtype=np.float64)
    return _rotate(T[:3, :3], directions, None)


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, float64."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out
