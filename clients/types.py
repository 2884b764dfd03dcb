"""Domain result types of the client SDK, with numpy accessors over the wire schemas."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from service.schemas import Grasp, ModelRef, PredictResponse

#: Width of a quaternion [x, y, z, w].
QUATERNION_SIZE = 4


def quaternion_to_matrix(quaternion_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) float64 of a quaternion [x, y, z, w] (normalised first)."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q)
    if q.shape != (QUATERNION_SIZE,) or not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"quaternion must be 4 finite numbers, not all zero; got {q!r}")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def grasp_pose_matrix(grasp: Grasp) -> np.ndarray:
    """Tool pose (4, 4) float64 of a grasp in the response's frame: T_frame_tool.

    The rotation is the tool frame of the API contract (+z along the approach), the
    translation the contact point in metres.
    """
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(np.asarray(grasp.quaternion))
    pose[:3, 3] = grasp.position
    return pose


@dataclass(frozen=True)
class PredictResult:
    """Ranked grasps of one prediction, best first.

    ``response`` is the parsed wire response; the array properties stack the grasps'
    fields in rank order (row i is ``grasps[i]``), in the frame named by ``frame``
    (``"base"`` or ``"camera"``), metres for positions.
    """

    response: PredictResponse

    @property
    def grasps(self) -> list[Grasp]:
        """The ranked grasps, best first (the fallback order)."""
        return self.response.grasps

    @property
    def best(self) -> Grasp | None:
        """The top-ranked grasp, or ``None`` when no graspable surface was found."""
        return self.response.grasps[0] if self.response.grasps else None

    @property
    def frame(self) -> str:
        return self.response.frame

    @property
    def request_id(self) -> str:
        return self.response.request_id

    @property
    def model(self) -> ModelRef:
        return self.response.model

    @property
    def policy(self) -> str | None:
        return self.response.policy

    @property
    def warnings(self) -> list[str]:
        return self.response.warnings

    @property
    def timings_ms(self) -> dict[str, float]:
        return self.response.timings_ms

    @property
    def num_points(self) -> int | None:
        return self.response.num_points

    def __len__(self) -> int:
        return len(self.response.grasps)

    def __iter__(self) -> Iterator[Grasp]:
        return iter(self.response.grasps)

    def __getitem__(self, index: int) -> Grasp:
        return self.response.grasps[index]

    def _stack(self, field: str, width: int) -> np.ndarray:
        rows = [getattr(g, field) for g in self.response.grasps]
        if not rows:
            return np.zeros((0, width), dtype=np.float64)
        return np.asarray(rows, dtype=np.float64).reshape(len(rows), width)

    @property
    def scores(self) -> np.ndarray:
        """(N,) float64 predicted seal probabilities in [0, 1], rank order."""
        return np.asarray([g.score for g in self.response.grasps], dtype=np.float64)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float64 contact points in metres, in ``frame``."""
        return self._stack("position", 3)

    @property
    def approaches(self) -> np.ndarray:
        """(N, 3) float64 unit approach vectors, in ``frame``."""
        return self._stack("approach", 3)

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) float64 unit outward surface normals, in ``frame``."""
        return self._stack("normal", 3)

    @property
    def quaternions(self) -> np.ndarray:
        """(N, 4) float64 tool orientations [x, y, z, w], in ``frame``."""
        return self._stack("quaternion", QUATERNION_SIZE)

    @property
    def pixels(self) -> np.ndarray:
        """(N, 2) float64 [u, v] = (column, row) of each contact in the input image."""
        return self._stack("pixel", 2)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 tool poses T_frame_tool, rank order."""
        if not self.response.grasps:
            return np.zeros((0, 4, 4), dtype=np.float64)
        return np.stack([grasp_pose_matrix(g) for g in self.response.grasps])
