"""The scene model on the wire (``include_scene`` of ``POST /v1/score``): what the viewer
draws. A read-only view of ``service.scene.Scene``; nothing is re-derived except which
grid cells lie on the support plane, from the scene's own plane and tolerance."""

from __future__ import annotations

import numpy as np

from service import schemas
from service.geometry.camera import pixel_rays
from service.geometry.preprocess import Cloud
from service.geometry.transform import transform_directions, transform_points
from service.scene import Scene, SceneParams

#: At most this many grid points go to the 3-D view.
MAX_SUMMARY_POINTS = 12000
LABEL_NONE = -1
LABEL_SUPPORT = -2


def scene_summary(scene: Scene, cloud: Cloud, params: SceneParams | None = None
                  ) -> schemas.SceneSummary:
    """The summary of ``scene`` (over ``cloud``'s image) in the answer's frame."""
    params = params or SceneParams()
    assert cloud.depth_m is not None and cloud.intrinsics is not None
    T = cloud.T_base_cam
    stride = scene.grid_stride
    gh, gw = scene.grid_labels.shape
    depth = np.asarray(cloud.depth_m, dtype=np.float64)[::stride, ::stride][:gh, :gw]
    valid = cloud.valid_mask[::stride, ::stride][:gh, :gw] if cloud.valid_mask is not None \
        else np.isfinite(depth)
    valid = valid & np.isfinite(depth) & (depth > 0)
    rays = pixel_rays(cloud.intrinsics)[::stride, ::stride][:gh, :gw].astype(np.float64)
    points_cam = rays * np.where(valid, depth, 0.0)[..., None]
    labels = scene.grid_labels.astype(np.int64).copy()
    support = None
    if scene.support is not None:
        plane = scene.support
        distance = np.abs(points_cam.reshape(-1, 3) @ plane.normal + plane.offset)
        on_plane = (distance.reshape(gh, gw) <= params.support_distance_m) & valid
        labels[on_plane & (labels < 0)] = LABEL_SUPPORT
        normal = transform_directions(T, plane.normal[None])[0]
        point = transform_points(T, (-plane.offset * plane.normal)[None])[0]
        support = schemas.SceneSupport(normal=normal.tolist(),
                                       offset=float(-normal @ point))
    flat_valid = valid.reshape(-1)
    pts = transform_points(T, points_cam.reshape(-1, 3)[flat_valid])
    pt_labels = labels.reshape(-1)[flat_valid]
    step = max(1, int(np.ceil(len(pts) / MAX_SUMMARY_POINTS)))
    instances = []
    for inst in scene.instances:
        rows, cols = np.nonzero(scene.grid_labels == inst.id)
        pixel = [float(cols.mean() * stride), float(rows.mean() * stride)] if len(rows) \
            else [0.0, 0.0]
        instances.append(schemas.SceneInstance(
            id=inst.id, com=transform_points(T, inst.com_cam_m[None])[0].tolist(),
            extent=np.asarray(inst.extent_m, float).tolist(),
            cut_by_border=bool(inst.cut_by_border), num_cells=int(inst.num_cells),
            pixel=pixel))
    return schemas.SceneSummary(
        up=transform_directions(T, scene.up_cam[None])[0].tolist(),
        up_source=scene.up_source,
        support=support,
        instances=instances,
        grid=schemas.SceneGrid(
            stride=stride, width=gw, height=gh,
            depth_m=np.round(np.where(valid, depth, 0.0), 4).reshape(-1).tolist(),
            labels=labels.reshape(-1).tolist(),
        ),
        points=np.round(pts[::step], 4).reshape(-1).tolist(),
        point_labels=pt_labels[::step].tolist(),
    )
