"""The tool frame of a suction grasp (API.md) and its quaternion.

Tool frame: +z = approach (the direction the cup travels); +x = the normalised
component of the reference frame's +x orthogonal to +z, or of its +y when
|approach . x| > 0.999; +y = z x x. Quaternions are [x, y, z, w] (ROS order), unit,
with w >= 0.
"""

from __future__ import annotations

import numpy as np

#: Above this |approach . x| the reference +x is too close to the approach to define
#: the tool's +x, and the reference +y is used instead (API.md).
PARALLEL_LIMIT = 0.999
#: Default distance of the pre-grasp point back along the approach, metres.
DEFAULT_STANDOFF_M = 0.05


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def tool_rotations(approaches: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotation matrices whose columns are the tool's x, y, z axes,
    expressed in the frame of ``approaches`` (M, 3) (base, or camera)."""
    z = _unit(np.asarray(approaches, dtype=np.float64).reshape(-1, 3))
    ref = np.zeros_like(z)
    parallel = np.abs(z[:, 0]) > PARALLEL_LIMIT
    ref[~parallel, 0] = 1.0
    ref[parallel, 1] = 1.0
    x = _unit(ref - np.sum(ref * z, axis=1, keepdims=True) * z)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (M, 3, 3) -> unit quaternions (M, 4) [x, y, z, w], w >= 0.

    Shepperd's method: the largest of the four squared components is computed from the
    trace and the others from off-diagonal sums, which keeps it well conditioned.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    squares = np.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22],
        axis=1,
    )
    best = np.argmax(squares, axis=1)
    q = np.empty((len(R), 4))
    s = np.sqrt(np.maximum(squares[np.arange(len(R)), best], 1e-300)) * 2  # 4 * |component|
    d = {
        "xy": R[:, 0, 1] + R[:, 1, 0],
        "xz": R[:, 0, 2] + R[:, 2, 0],
        "yz": R[:, 1, 2] + R[:, 2, 1],
        "zy": R[:, 2, 1] - R[:, 1, 2],
        "xz_": R[:, 0, 2] - R[:, 2, 0],
        "yx": R[:, 1, 0] - R[:, 0, 1],
    }
    cases = [
        np.stack([s / 4, d["xy"] / s, d["xz"] / s, d["zy"] / s], 1),
        np.stack([d["xy"] / s, s / 4, d["yz"] / s, d["xz_"] / s], 1),
        np.stack([d["xz"] / s, d["yz"] / s, s / 4, d["yx"] / s], 1),
        np.stack([d["zy"] / s, d["xz_"] / s, d["yx"] / s, s / 4], 1),
    ]
    for k, case in enumerate(cases):
        q[best == k] = case[best == k]
    q = _unit(q)
    return np.where(q[:, 3:4] < 0, -q, q)


def quaternion_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions (M, 4) [x, y, z, w] -> rotation matrices (M, 3, 3)."""
    x, y, z, w = _unit(np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1),
        ],
        axis=1,
    )


def grasp_quaternions(approaches: np.ndarray) -> np.ndarray:
    """Tool-frame quaternions (M, 4) [x, y, z, w] of grasps with these approaches."""
    return rotation_to_quaternion(tool_rotations(approaches))


def pregrasp_position(
    position_m: np.ndarray, approach: np.ndarray, standoff_m: float = DEFAULT_STANDOFF_M
) -> np.ndarray:
    """The point ``standoff_m`` back along the approach from the contact: where the cup
    waits before moving in along the approach. Shapes (3,) or (M, 3), metres."""
    approach = _unit(np.asarray(approach, dtype=np.float64))
    return np.asarray(position_m, dtype=np.float64) - standoff_m * approach
