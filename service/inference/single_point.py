"""The single-point scorer bundle: "how good is a suction at THIS point?" (METHOD.md §5).

A bundle is a directory, shipped as ``single_point/`` inside a model bundle, written by
``model_export.export_single_point``: ``model.onnx`` beside a ``manifest.json``
(``SinglePointManifest``) that pins the file by sha256, states the graph's tensors and
carries how its input is prepared (point count, preprocessing, normal fit radius). The
graph takes a cloud of ``num_points`` network-input points followed by ``num_queries``
query points, and returns each query's probability of a sealed, successful pick:

    points (1, num_points + num_queries, 3) float32, metres, base frame
    normals (1, num_points + num_queries, 3) float32, unit
    candidates (1, num_queries) int64 rows of ``points``
    -> scores (1, num_queries) float32 in [0, 1]

``load_single_point`` refuses a bundle whose file does not match its hash or whose graph
does not have the tensors its manifest promises, as ``load_bundle`` does for the grasp
network. ``SinglePointModel.score`` prepares the input from the request's cloud and scene
exactly as the learned policy prepares its own (points on the scene's instances in
farthest-point order, plane-fit normals, the base frame or, without extrinsics, a frame
whose +z is the scene's up).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.geometry.normals import plane_fit_normals
from service.geometry.preprocess import Cloud, PreprocessParams
from service.inference.manifest import (
    BundleError,
    IntegrityError,
    ManifestError,
    SignatureMismatchError,
    TensorSpec,
    sha256_file,
)
from service.policies.learned import MIN_ROI_POINTS, fast_fps_order, rotation_taking
from service.scene import Scene
from service.types import ModelIdentity

logger = logging.getLogger(__name__)

#: Directory of the single-point scorer inside a model bundle.
SINGLE_POINT_DIR = "single_point"
SINGLE_POINT_MANIFEST_FORMAT = 1
INPUT_POINTS = "points"
INPUT_NORMALS = "normals"
INPUT_CANDIDATES = "candidates"
OUTPUT_SCORES = "scores"
SINGLE_POINT_INPUTS = (INPUT_POINTS, INPUT_NORMALS, INPUT_CANDIDATES)
SINGLE_POINT_OUTPUTS = (OUTPUT_SCORES,)
_BASE_UP = np.array([0.0, 0.0, 1.0])


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=(), frozen=True)


class SinglePointParity(_Strict):
    """How closely onnxruntime reproduced torch when the bundle was exported."""

    scenes: int = Field(ge=1)
    source: str
    max_abs_score_diff: float
    tolerance: float


class SinglePointManifest(_Strict):
    """Everything the single-point ``model.onnx`` needs to be served as it was trained."""

    format_version: int = SINGLE_POINT_MANIFEST_FORMAT
    kind: str = Field(default="single_point", pattern="^single_point$")
    name: str = Field(min_length=1)
    version: str = Field(min_length=1)
    created: str
    file: str = Field(default="model.onnx", pattern=r"^[A-Za-z0-9._-]+\.onnx$")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    num_points: int = Field(gt=0, description="Network-input points before the queries.")
    num_queries: int = Field(gt=0, description="Query slots of the graph.")
    patch_points: int = Field(gt=1)
    patch_radius_m: float = Field(gt=0.0)
    neighbourhood_radius_m: float = Field(gt=0.0)
    preprocess: dict[str, Any]
    cup_radius_m: float = Field(gt=0.0)
    training_config: dict[str, Any]
    training_config_sha256: str
    dataset_card_sha256: str | None = None
    metrics: dict[str, float] = Field(default_factory=dict)
    metrics_source: str | None = None
    opset: int
    onnxruntime_version: str
    torch_version: str
    parity: SinglePointParity
    training: dict[str, Any] = Field(default_factory=dict)


@dataclass(frozen=True)
class SinglePointModel:
    """A verified single-point scorer ready to answer."""

    manifest: SinglePointManifest
    session: ort.InferenceSession
    directory: Path

    @property
    def identity(self) -> ModelIdentity:
        return ModelIdentity(self.manifest.name, self.manifest.version, self.manifest.sha256)

    @property
    def max_queries(self) -> int:
        return self.manifest.num_queries

    def network_input(self, cloud: Cloud, scene: Scene) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
        """(points (N, 3) net frame, normals (N, 3) net frame, R_net_cam (3, 3)) of the
        ``num_points`` cloud rows the scorer sees around the queries."""
        pool = np.flatnonzero(scene.instance_labels >= 0)
        if len(pool) < MIN_ROI_POINTS:
            pool = np.arange(len(cloud))
        rows = pool[fast_fps_order(cloud.points_cam_m[pool], self.manifest.num_points)]
        params = PreprocessParams.from_dict(self.manifest.preprocess)
        unique_rows, inverse = np.unique(rows, return_inverse=True)
        normals_cam, _ = plane_fit_normals(cloud.points_cam_m, cloud.points_cam_m[unique_rows],
                                           params.normal_radius_m, params.normal_max_nn)
        normals_cam = normals_cam[inverse.reshape(-1)]
        if cloud.frame == "camera":
            R_net_cam = rotation_taking(scene.up_cam, _BASE_UP)
        else:
            R_net_cam = np.asarray(cloud.T_base_cam[:3, :3], dtype=np.float64)
        points = cloud.points_cam_m[rows].astype(np.float64) @ R_net_cam.T
        normals = np.asarray(normals_cam, dtype=np.float64) @ R_net_cam.T
        return points, normals, R_net_cam

    def score(self, cloud: Cloud, scene: Scene, contacts_cam_m: np.ndarray,
              normals_cam: np.ndarray) -> np.ndarray:
        """(M,) float64 probability of a sealed, successful pick at each contact (M, 3),
        camera frame, with its outward normal (M, 3); M may exceed the graph's slots."""
        contacts = np.asarray(contacts_cam_m, dtype=np.float64).reshape(-1, 3)
        num = len(contacts)
        if num == 0 or len(cloud) == 0:
            return np.full(num, np.nan)
        points, normals, R = self.network_input(cloud, scene)
        slots = self.manifest.num_queries
        out = np.empty(num)
        for start in range(0, num, slots):
            chunk = slice(start, min(num, start + slots))
            k = chunk.stop - chunk.start
            q_pts = contacts[chunk] @ R.T
            q_nrm = np.asarray(normals_cam, dtype=np.float64)[chunk] @ R.T
            # Unused slots repeat the chunk's first query; their answers are dropped.
            fill = np.r_[np.arange(k), np.zeros(slots - k, dtype=np.int64)]
            feeds = {
                INPUT_POINTS: np.concatenate([points, q_pts[fill]])[None].astype(np.float32),
                INPUT_NORMALS: np.concatenate([normals, q_nrm[fill]])[None].astype(np.float32),
                INPUT_CANDIDATES: (len(points) + np.arange(slots, dtype=np.int64))[None],
            }
            (scores,) = self.session.run([OUTPUT_SCORES], feeds)
            out[chunk] = np.clip(scores[0, :k].astype(np.float64), 0.0, 1.0)
        return out


def _signature(arg: Any) -> tuple[str, str, tuple[int | str, ...]]:
    dtype = {"tensor(float)": "float32", "tensor(int64)": "int64"}.get(arg.type, arg.type)
    return arg.name, dtype, tuple(d if isinstance(d, int) else str(d) for d in arg.shape)


def load_single_point(directory: Path, *, threads: int = 1) -> SinglePointModel:
    """Load and verify a single-point scorer bundle (raises ``BundleError`` subclasses)."""
    directory = Path(directory)
    manifest_path = directory / "manifest.json"
    if not manifest_path.is_file():
        raise ManifestError(f"no manifest.json in {directory}")
    try:
        manifest = SinglePointManifest.model_validate_json(manifest_path.read_text())
    except ValidationError as exc:
        raise ManifestError(f"{manifest_path} is not a single-point manifest: {exc}") from None
    model_path = directory / manifest.file
    if not model_path.is_file():
        raise BundleError(f"{model_path} is missing")
    digest = sha256_file(model_path)
    if digest != manifest.sha256:
        raise IntegrityError(f"{model_path} has sha256 {digest}, the manifest pins "
                             f"{manifest.sha256}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model_path), sess_options=options,
                                   providers=["CPUExecutionProvider"])
    got = ([_signature(a) for a in session.get_inputs()],
           [_signature(a) for a in session.get_outputs()])
    want = ([(s.name, s.dtype, tuple(s.shape)) for s in manifest.inputs],
            [(s.name, s.dtype, tuple(s.shape)) for s in manifest.outputs])
    if got != want or tuple(n for n, _, _ in got[0]) != SINGLE_POINT_INPUTS \
            or tuple(n for n, _, _ in got[1]) != SINGLE_POINT_OUTPUTS:
        raise SignatureMismatchError(f"graph I/O {got} differs from the manifest's {want}")
    return SinglePointModel(manifest, session, directory)
