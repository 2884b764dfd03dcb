"""Depth-sensor presets and random camera placement (``T_base_cam``).

Intrinsics are typical factory values of the depth streams (RealSense D415 / D435
stereo, Azure Kinect time of flight); each draw perturbs them slightly, as units vary
from one camera to the next. The camera frame is OpenCV's (+x right, +y down, +z
forward); the base frame has +z up.

``SENSOR_PRESETS`` are the sensors of training. ``SECOND_SENSOR_PRESET`` is a
structured-light scanner that no training scene uses (another resolution, a narrower
field of view, a projector on the other side and a farther working range); the
transfer evaluation renders with it to measure what a different camera does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.geometry.camera import CameraIntrinsics

#: Camera distance to its look-at point, metres (issue 3).
CAMERA_DISTANCE_RANGE_M = (0.35, 1.0)
#: Camera elevation above the support plane, degrees (90 = straight down).
CAMERA_ELEVATION_RANGE_DEG = (40.0, 90.0)
#: Roll of the image about the optical axis, degrees, around "image up = away from base z".
CAMERA_ROLL_RANGE_DEG = (-20.0, 20.0)
#: Look-at point jitter around the scene centre, metres (standard deviation).
LOOK_AT_JITTER_M = 0.03
#: Relative jitter of focal lengths and absolute jitter (pixels) of the principal point.
FOCAL_JITTER_FRACTION = 0.02
PRINCIPAL_JITTER_PX = 4.0


@dataclass(frozen=True)
class SensorPreset:
    """A depth stream: image size, nominal intrinsics and the physics that shape noise.

    ``kind`` is "stereo" (active IR stereo; shadows along the baseline, error growing
    with depth squared), "tof" (time of flight; near-constant error, flying pixels) or
    "structured" (a projected pattern triangulated by one camera; quantised disparity,
    no depth along edges). ``baseline_m`` is the signed offset along camera +x of the
    second viewpoint (the right imager, or the projector; negative = to the left),
    which decides on which side of an object its shadow falls. ``working_distance_m``
    is the range of camera distances to the scene it is mounted at.
    """

    name: str
    kind: str
    width: int
    height: int
    fx: float
    fy: float
    baseline_m: float
    working_distance_m: tuple[float, float] = CAMERA_DISTANCE_RANGE_M

    def intrinsics(self, rng: np.random.Generator | None = None) -> CameraIntrinsics:
        fx, fy = self.fx, self.fy
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        if rng is not None:
            scale = 1.0 + rng.uniform(-FOCAL_JITTER_FRACTION, FOCAL_JITTER_FRACTION)
            fx, fy = fx * scale, fy * scale * (1.0 + rng.uniform(-1e-3, 1e-3))
            cx += rng.uniform(-PRINCIPAL_JITTER_PX, PRINCIPAL_JITTER_PX)
            cy += rng.uniform(-PRINCIPAL_JITTER_PX, PRINCIPAL_JITTER_PX)
        return CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=self.width, height=self.height)

    def scaled(self, width: int, height: int) -> SensorPreset:
        """The same sensor at a smaller image size (same field of view); for tests."""
        s = width / self.width
        return replace(self, width=width, height=height, fx=self.fx * s,
                       fy=self.fy * height / self.height)


#: D435: 87 deg horizontal FOV, 50 mm baseline. D415: 65 deg, 55 mm. Azure Kinect NFOV
#: unbinned 640x576 (75 x 65 deg) and WFOV 2x2 binned 512x512 (120 x 120 deg).
SENSOR_PRESETS: tuple[SensorPreset, ...] = (
    SensorPreset("d435_640x480", "stereo", 640, 480, 383.0, 383.0, 0.050),
    SensorPreset("d435_848x480", "stereo", 848, 480, 426.0, 426.0, 0.050),
    SensorPreset("d435_1280x720", "stereo", 1280, 720, 640.0, 640.0, 0.050),
    SensorPreset("d415_640x480", "stereo", 640, 480, 592.0, 592.0, 0.055),
    SensorPreset("d415_848x480", "stereo", 848, 480, 607.0, 607.0, 0.055),
    SensorPreset("d415_1280x720", "stereo", 1280, 720, 915.0, 915.0, 0.055),
    SensorPreset("azure_kinect_nfov_640x576", "tof", 640, 576, 504.0, 504.0, 0.0),
    SensorPreset("azure_kinect_wfov_512x512", "tof", 512, 512, 252.0, 252.0, 0.0),
)

#: The second sensor (evaluation only): a structured-light scanner with a PhoXi-M-like
#: image (1032x772, about 49 x 38 deg, narrower than every training preset), its
#: projector 75 mm to the LEFT of the camera (so shadows fall right of objects, where
#: training's stereo shadows fall left) and a working range of 0.6-1.1 m. Its noise
#: model is ``SensorModel.structured_light``.
SECOND_SENSOR_PRESET = SensorPreset(
    "structured_light_1032x772", "structured", 1032, 772, 1130.0, 1130.0, -0.075,
    working_distance_m=(0.6, 1.1),
)


def look_at_camera(
    eye_base_m: np.ndarray, target_base_m: np.ndarray, roll_rad: float
) -> np.ndarray:
    """``T_base_cam`` (4, 4) float64 of a camera at ``eye`` whose optical axis hits ``target``.

    Image "up" (-y) points as much as possible toward base +z (or, looking straight down,
    along the horizontal direction from target to eye), then rolled by ``roll_rad``.
    """
    eye = np.asarray(eye_base_m, np.float64)
    z = np.asarray(target_base_m, np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def random_camera_pose(
    target_base_m: np.ndarray,
    rng: np.random.Generator,
    distance_range_m: tuple[float, float] = CAMERA_DISTANCE_RANGE_M,
    elevation_range_deg: tuple[float, float] = CAMERA_ELEVATION_RANGE_DEG,
) -> np.ndarray:
    """A random ``T_base_cam`` (4, 4) looking at ``target`` (jittered), base z up."""
    target = np.asarray(target_base_m, np.float64) + rng.normal(0.0, LOOK_AT_JITTER_M, 3)
    distance = rng.uniform(*distance_range_m)
    elevation = np.deg2rad(rng.uniform(*elevation_range_deg))
    azimuth = rng.uniform(0.0, 2 * np.pi)
    direction = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    roll = np.deg2rad(rng.uniform(*CAMERA_ROLL_RANGE_DEG))
    if elevation > np.deg2rad(85.0):
        # Looking (nearly) straight down, any image orientation is as likely.
        roll = rng.uniform(-np.pi, np.pi)
    return look_at_camera(target + distance * direction, target, roll)
