"""One labelled scene as the network consumes it (schema: docs/DATASET.md)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

#: Instance id of the table / bin (anything that is not a graspable object).
SUPPORT_INSTANCE = -1

#: Per-point array fields, their dtype and trailing shape (N first).
POINT_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "points_base_m": (np.dtype(np.float32), (3,)),
    "normals_base": (np.dtype(np.float32), (3,)),
    "pixels_uv": (np.dtype(np.float32), (2,)),
    "quality": (np.dtype(np.float32), ()),
    "seal": (np.dtype(np.float32), ()),
    "wrench": (np.dtype(np.float32), ()),
    "collision": (np.dtype(np.bool_), ()),
    "true_normals_base": (np.dtype(np.float32), (3,)),
    "instance_ids": (np.dtype(np.int16), ()),
}
#: Per-point fields a record may lack (datasets made before they existed): the object
#: context of each input point (``service.scene.context.object_context``).
OPTIONAL_POINT_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "context": (np.dtype(np.float32), (8,)),
    # How much each point's label counts in the loss (0 = unknown, left out); absent =
    # every point counts fully. Scenes made from reported pick outcomes label only the
    # points near the tried grasps (``model_export.dataset.feedback``).
    "label_weight": (np.dtype(np.float32), ()),
}
#: Per-scene array fields other than the per-point ones.
IMAGE_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...] | None]] = {
    "depth_mm": (np.dtype(np.uint16), None),
    "K": (np.dtype(np.float64), (3, 3)),
    "T_base_cam": (np.dtype(np.float64), (4, 4)),
}


@dataclass
class SceneRecord:
    """A labelled scene. N points per scene (fixed per dataset, in the card).

    Attributes:
        depth_mm: (H, W) uint16 sensor depth, millimetres, 0 = no reading.
        K: (3, 3) float64 camera matrix.
        T_base_cam: (4, 4) float64 camera-to-base transform (base z up).
        points_base_m: (N, 3) float32 network input points, base frame, metres, in FPS
            order (from the service's ``preprocess`` + ``sample_network_input``).
        normals_base: (N, 3) float32 normals ESTIMATED by the service's preprocessing.
        pixels_uv: (N, 2) float32 pixel (u, v) of each point.
        quality: (N,) float32 seal * wrench * (1 - collision) on the true meshes; 0 on
            the support.
        seal, wrench: (N,) float32 components of ``quality``.
        collision: (N,) bool, the cup's cylinder hits the scene.
        true_normals_base: (N, 3) float32 outward normal of the true surface.
        instance_ids: (N,) int16 object instance (index into ``object_ids``), -1 = support.
        object_ids: the catalogue id of each instance.
        scene_id: ``"<seed>-<index>"``, unique in a dataset.
        meta: the scene's generation details (kind, support, sensor, camera...).
        context: (N, 8) float32 object-context features of each point
            (``service.scene.context``), or None in datasets made without them.
        label_weight: (N,) float32 weight of each point's label in the loss (0 = no
            label), or None: every label counts (synthetic scenes are labelled everywhere).
    """

    depth_mm: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray
    points_base_m: np.ndarray
    normals_base: np.ndarray
    pixels_uv: np.ndarray
    quality: np.ndarray
    seal: np.ndarray
    wrench: np.ndarray
    collision: np.ndarray
    true_normals_base: np.ndarray
    instance_ids: np.ndarray
    object_ids: list[str]
    scene_id: str
    meta: dict = field(default_factory=dict)
    context: np.ndarray | None = None
    label_weight: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return int(self.points_base_m.shape[0])

    def validate(self) -> None:
        """Raise ``ValueError`` if a field has the wrong dtype or shape."""
        n = self.num_points
        for name, (dtype, tail) in POINT_FIELDS.items():
            a = getattr(self, name)
            if a.dtype != dtype or a.shape != (n, *tail):
                raise ValueError(f"{name}: expected {dtype} {(n, *tail)}, got {a.dtype} {a.shape}")
        for name, (dtype, tail) in OPTIONAL_POINT_FIELDS.items():
            a = getattr(self, name)
            if a is not None and (a.dtype != dtype or a.shape != (n, *tail)):
                raise ValueError(f"{name}: expected {dtype} {(n, *tail)}, got {a.dtype} {a.shape}")
        for name, (dtype, shape) in IMAGE_FIELDS.items():
            a = getattr(self, name)
            if a.dtype != dtype or (shape is not None and a.shape != shape):
                raise ValueError(f"{name}: expected {dtype} {shape}, got {a.dtype} {a.shape}")
        if self.depth_mm.ndim != 2:
            raise ValueError(f"depth_mm must be 2-D, got {self.depth_mm.shape}")
        if n and int(self.instance_ids.max(initial=-1)) >= len(self.object_ids):
            raise ValueError("instance id beyond object_ids")

    def array_fields(self) -> dict[str, np.ndarray]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name in POINT_FIELDS
               or f.name in IMAGE_FIELDS}
        for name in OPTIONAL_POINT_FIELDS:
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out
