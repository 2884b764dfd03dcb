"""Object-context features of the network's input points, from the scene model.

One pure numpy function, ``object_context``, used unchanged by the data engine (stored
in the shards at synthesis time, on the same cloud rows as the network input) and by
the learned policy at serving time (on the scene the predictor built). Per point, in
the network frame (base frame, +z up):

=========  =======================================================================
channels   meaning
=========  =======================================================================
0, 1, 2    offset from the point to its instance's estimated centre of mass
           (``Scene.centres``, as ``Instance.com_cam_m``, rotated into the network frame), metres
3          height of the point above the support (``Scene.height_m``), metres
4, 5       the instance's footprint on the support, larger then smaller side,
           metres (sorted, so a rotation about up does not change them)
6          the instance's height above the support, metres
7          1 on an object instance, else 0
=========  =======================================================================

Every channel is 0 on points that are not on an object instance
(``Scene.instance_labels == -1``). Only channels 0-2 are a vector: a rotation of the
network frame about up rotates them and leaves the others unchanged
(``rotate_context``).
"""

from __future__ import annotations

import numpy as np

from service.scene.model import Scene

#: Number of context channels per point.
CONTEXT_CHANNELS = 8
#: Channels that are a 3-vector in the network frame (they rotate with the points).
OFFSET_CHANNELS = slice(0, 3)
#: Version of the context definition; the data engine's card and a model's manifest
#: record it, so a model is never fed context computed another way.
CONTEXT_VERSION = 1
CONTEXT_NAMES = ("com_offset_x", "com_offset_y", "com_offset_z", "height",
                 "footprint_major", "footprint_minor", "object_height", "on_object")


def object_context(
    points_cam_m: np.ndarray, rows: np.ndarray, scene: Scene, R_net_cam: np.ndarray
) -> np.ndarray:
    """(len(rows), 8) float32 context features (module docstring) of cloud ``rows``.

    Args:
        points_cam_m: (N, 3) camera-frame points of the whole cloud ``scene`` was built
            on (its rows are the rows of ``scene.instance_labels``).
        rows: (K,) int rows of the network input (repeats allowed).
        scene: the frame's scene model.
        R_net_cam: (3, 3) rotation from the camera frame to the network frame (the
            camera-to-base rotation, or the up-alignment used without extrinsics).
    """
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    out = np.zeros((len(rows), CONTEXT_CHANNELS), dtype=np.float32)
    # Only the centres and extents (``Scene.centres``): the rest of the per-instance part
    # can be built while the network runs.
    centres = scene.centres
    com_cam, extent = centres.com_cam_m, centres.extent_m
    if len(rows) == 0 or not len(com_cam):
        return out
    labels = np.asarray(scene.instance_labels, dtype=np.int64)[rows]
    on = (labels >= 0) & (labels < len(com_cam))
    if not on.any():
        return out
    R = np.asarray(R_net_cam, dtype=np.float64).reshape(3, 3)
    lab = labels[on]
    pts = np.asarray(points_cam_m, dtype=np.float64)[rows[on]]
    out[on, 0:3] = (com_cam[lab] - pts) @ R.T
    height = np.asarray(scene.height_m, dtype=np.float64)[rows[on]]
    out[on, 3] = np.where(np.isfinite(height), height, 0.0)
    footprint = np.sort(extent[lab, :2], axis=1)[:, ::-1]
    out[on, 4:6] = footprint
    out[on, 6] = extent[lab, 2]
    out[on, 7] = 1.0
    return out


def rotate_context(context: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The context of the same points after the network frame is rotated by ``R``
    (3, 3) (a rotation about up, as training's augmentation): the offset channels
    rotate, the others are unchanged. (N, 8) float32, a new array."""
    out = np.array(context, dtype=np.float32, copy=True)
    out[:, OFFSET_CHANNELS] = out[:, OFFSET_CHANNELS] @ np.asarray(R, np.float32).T
    return out
