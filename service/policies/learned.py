"""The learned policy: PointNet++ backbone, sampler and classifier run by onnxruntime.

The network sees exactly what it was trained on: the cloud is preprocessed with the
``PreprocessParams`` stored in the model's manifest (not the service's defaults), the
network input is ``num_points`` points of that cloud in farthest-point order, in the
base frame, with their normals. The sampler's picks, deduplicated (a pick repeats when
the cloud had fewer points than the network takes, or when the sampler chose a point
twice), are the candidates; each keeps the classifier's score. The approach of a
candidate is its inverted surface normal, which the grasp-pose stage turns into a
tool frame.

The network's input is drawn from the scene model's region of interest (its object
instances; the rest of the region where they hold too few points, the whole cloud only
where that does too: ``Scene.candidate_rows``, as the analytic policy draws from it),
so walls, a tote's rim and background never reach it. The network was trained in a
base frame whose +z points up. When a request gives no ``camera_to_base`` the cloud is
in the camera frame, so the policy rotates the network input so that the scene model's
up is +z. The rotation changes what the network sees, not which points it returns. A
model whose manifest declares the ``context`` input also gets each input point's object
context (``service.scene.context.object_context``: offset to its instance's estimated
centre of mass, height above the support, the instance's size), in the same network
frame.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from service.geometry.normals import plane_fit_normals
from service.geometry.preprocess import Cloud, PreprocessParams, sample_network_input
from service.geometry.sampling import fps_with_padding
from service.inference.manifest import ModelBundle
from service.policies import PolicyCandidates
from service.scene import Scene, build_scene, complete_scene
from service.scene.context import object_context
from service.types import ModelIdentity

logger = logging.getLogger(__name__)

try:  # exact bucket-based FPS (compiled); optional, the plain loop is the fallback
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - depends on the installation
    _fpsample = None

POLICY_NAME = "learned"
#: ``PreprocessParams.normal_method`` values: every point by Open3D; toward the camera
#: (placeholders, for consumers that fit normals where they need them).
NORMALS_FULL_CLOUD = "open3d"
NORMALS_DEFERRED = "view"
#: Height of fpsample's KD-tree (buckets of 2**h points); 5 measured fastest here for
#: 8k-35k point clouds and 1-4k samples.
FPS_BUCKET_TREE_HEIGHT = 5

_BASE_UP = np.array([0.0, 0.0, 1.0])
#: Below this many points on object instances the network sees the region of interest,
#: and below this many there the whole cloud (`Scene.candidate_rows`).
MIN_ROI_POINTS = 32
#: Threads running onnxruntime beside the scene model's per-instance part, shared by
#: every policy instance of the process: one per request in flight (the server admits
#: a few at once; more wait for a free one).
NETWORK_THREADS = 4
_network_pool: tuple[int, ThreadPoolExecutor] | None = None
_network_pool_lock = threading.Lock()


def network_threads() -> ThreadPoolExecutor:
    """This process's pool for the network runs, made on first use (a process forked
    from one that had used it gets its own: a pool's threads do not survive a fork)."""
    global _network_pool
    with _network_pool_lock:
        if _network_pool is None or _network_pool[0] != os.getpid():
            _network_pool = (os.getpid(), ThreadPoolExecutor(
                max_workers=NETWORK_THREADS, thread_name_prefix="learned-network"))
        return _network_pool[1]


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) proper rotation R with R @ a = b for unit vectors a, b (Rodrigues)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    sin, cos = float(np.linalg.norm(axis)), float(a @ b)
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        # Opposite vectors: a half turn about any axis orthogonal to a.
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    axis /= sin
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                      [-axis[1], axis[0], 0.0]])
    return np.eye(3) + sin * cross + (1.0 - cos) * (cross @ cross)


def unique_best(indices: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deduplicate ``indices`` (M,), keeping each one's highest score; sorted best first.

    Ties in score keep the lower index first, so the order is deterministic.
    """
    indices = np.asarray(indices, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float32)
    if indices.size == 0:
        return indices, scores
    # Sort by index, then by descending score; the first row of each index is its best.
    order = np.lexsort((-scores, indices))
    sorted_idx = indices[order]
    first = np.r_[True, sorted_idx[1:] != sorted_idx[:-1]]
    best_idx, best_scores = sorted_idx[first], scores[order][first]
    ranking = np.lexsort((best_idx, -best_scores))
    return best_idx[ranking], best_scores[ranking]


def fast_fps_order(points_m: np.ndarray, num_points: int) -> np.ndarray:
    """Exact farthest-point order of ``num_points`` rows of ``points_m`` (N, 3), int64.

    With ``fpsample`` installed and more points than asked for, its bucket (QuickFPS)
    algorithm: the same greedy farthest-point rule as
    ``service.geometry.sampling.farthest_point_sampling``, but it skips the buckets a
    new centre cannot change, so its cost falls from O(N * n) toward O(N log n). Its
    start point is its own (deterministic for a given cloud), which training does not
    depend on: the data engine's starts are arbitrary too. Otherwise, and for clouds no
    larger than ``num_points`` (cyclic padding), the shared implementation.
    """
    num = points_m.shape[0]
    if _fpsample is None or num <= num_points:
        return fps_with_padding(points_m, num_points)
    pool = np.ascontiguousarray(points_m, dtype=np.float32)
    order = _fpsample.bucket_fps_kdline_sampling(pool, num_points, h=FPS_BUCKET_TREE_HEIGHT,
                                                 start_idx=0)
    return np.asarray(order, dtype=np.int64)


@dataclass(frozen=True)
class FastPath:
    """Serving shortcuts that give the network the same input as the full pipeline.

    ``lazy_normals``: preprocess without normals (``normal_method="view"``) and fit them
    only at the network's input points, with the manifest's radius and neighbour cap on
    the same voxelised cloud: the PCA of the same neighbours, so the same normals as
    Open3D's estimate over every point (measured within 0.03 degrees), at a fraction of
    the cost. ``bucket_fps``: ``fast_fps_order`` instead of the plain greedy loop.

    ``pixel_stride`` is the one knob that does NOT reproduce the training input: when
    set, every k-th pixel is back-projected instead of the manifest's stride, which
    thins the cloud the voxel grid sees (a 5 mm voxel at 0.6 m spans about 5 pixels,
    so most voxels keep a point). Off (None) unless an operator trades fidelity for time.

    ``scene_support``: skip the manifest's ``support_removal_m`` in preprocessing: the
    network input is drawn from the scene model's instances, which already leave out
    every point near the support (the scene finds the support once per request, so a
    second RANSAC in preprocessing would only repeat it).
    """

    lazy_normals: bool = True
    bucket_fps: bool = True
    pixel_stride: int | None = None
    scene_support: bool = True


class LearnedPolicy:
    """Scores a preprocessed cloud with one loaded, verified ONNX model.

    ``preprocess_params`` (what the predictor prepares the cloud with) are the manifest's,
    except that with ``FastPath.lazy_normals`` the cloud's own normals are skipped and
    fitted here at the network input only. Thread-safe: the only shared state is the
    onnxruntime session, whose ``run`` may be called concurrently. FPS is
    deterministic, so the same frame always gives the same answer.
    """

    name = POLICY_NAME

    def __init__(self, bundle: ModelBundle, fast_path: FastPath | None = None) -> None:
        self.bundle = bundle
        self.fast_path = fast_path or FastPath()
        manifest = bundle.manifest
        self.training_preprocess = PreprocessParams.from_dict(manifest.preprocess)
        self.lazy_normals = (self.fast_path.lazy_normals
                             and self.training_preprocess.normal_method == NORMALS_FULL_CLOUD)
        serving = self.training_preprocess
        if self.lazy_normals:
            serving = replace(serving, normal_method=NORMALS_DEFERRED)
        if self.fast_path.pixel_stride is not None:
            serving = replace(serving, pixel_stride=self.fast_path.pixel_stride)
        if self.fast_path.scene_support:
            serving = replace(serving, support_removal_m=0.0)
        self.preprocess_params = serving
        self.num_points = manifest.num_points
        #: The graph takes the object-context input (declared in the manifest).
        self.takes_context = manifest.takes_context
        self.cup_radius_m = manifest.cup_radius_m
        self.positive_threshold = manifest.positive_threshold
        self.identity = ModelIdentity(manifest.name, manifest.version, manifest.sha256)
        if self.training_preprocess.num_points != self.num_points:
            logger.warning(
                "model %s: manifest preprocess.num_points %d differs from the graph's %d; "
                "the graph's count is used",
                manifest.name, self.training_preprocess.num_points, self.num_points,
            )
        if self.fast_path.bucket_fps and _fpsample is None:
            logger.warning("fpsample is not installed: farthest point sampling uses the plain "
                           "loop, several times slower on large clouds")

    def _input_rows(self, cloud: Cloud, scene: Scene) -> np.ndarray:
        pool = scene.candidate_rows(MIN_ROI_POINTS)
        if len(pool) == 0:
            pool = np.arange(len(cloud))
        sub = cloud if len(pool) == len(cloud) else cloud.select(pool)
        if self.fast_path.bucket_fps:
            order = fast_fps_order(sub.points_cam_m, self.num_points)
        else:
            order = sample_network_input(sub, self.num_points)
        return pool[order]

    def _input_normals_cam(self, cloud: Cloud, rows: np.ndarray, scene: Scene) -> np.ndarray:
        """(len(rows), 3) float32 camera-frame normals at ``rows`` of ``cloud``.

        Fitted over the points the training preprocessing kept: with its support
        removal left to the scene (``FastPath.scene_support``), the points higher than
        ``support_removal_m`` above the scene's support, as training fitted its normals
        after removing the support (and a smaller tree is cheaper to build)."""
        if not self.lazy_normals:
            return cloud.normals_cam[rows]
        unique_rows, inverse = np.unique(rows, return_inverse=True)
        params = self.training_preprocess
        surface = cloud.points_cam_m
        removal = params.support_removal_m if self.fast_path.scene_support else 0.0
        if removal > 0 and scene.support is not None:
            kept = ~(scene.height_m <= removal)  # NaN heights (no support) stay
            if kept.any():
                surface = cloud.points_cam_m[kept]
        normals, _ = plane_fit_normals(surface, cloud.points_cam_m[unique_rows],
                                       params.normal_radius_m, params.normal_max_nn)
        return normals[inverse.reshape(-1)]

    def _network_input(self, cloud: Cloud, input_rows: np.ndarray, scene: Scene
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Camera-frame normals at ``input_rows``, then the network's points, normals and
        object context (None for a model without it) in the network's frame."""
        normals_cam = self._input_normals_cam(cloud, input_rows, scene)
        if cloud.frame == "camera":
            R_net_cam = rotation_taking(scene.up_cam, _BASE_UP).astype(np.float32)
        else:
            R_net_cam = cloud.T_base_cam[:3, :3].astype(np.float32)
        points_m = (cloud.points_base_m[input_rows] if cloud.frame == "base"
                    else cloud.points_cam_m[input_rows] @ R_net_cam.T)
        normals = normals_cam @ R_net_cam.T
        # A network trained with object context gets it for the same points and frame,
        # from the same scene model the data engine used.
        context = (object_context(cloud.points_cam_m, input_rows, scene, R_net_cam)
                   if self.takes_context else None)
        return normals_cam, points_m, normals, context

    def candidates(
        self, cloud: Cloud, timings: dict[str, float] | None = None, *,
        scene: Scene | None = None,
    ) -> PolicyCandidates:
        """Run the network on ``cloud`` (any size) and return its deduplicated picks.

        ``indices`` are unique rows of ``cloud``, best first, with ``scores`` in [0, 1];
        ``normals_cam`` (K, 3) the normals the network was given there; ``num_points``
        how many distinct points reached the network.

        ``timings``, when given, receives "sample" (FPS of the network input) and
        "inference" (onnxruntime) in milliseconds, the lazy normal fit is added to
        "normals"; the scene's per-instance part (``Scene.complete``), which runs while
        onnxruntime does, is added to "scene" (so "inference" includes that overlap).
        ``scene`` is the frame's scene model (built here when not given).
        """
        timings = timings if timings is not None else {}
        if len(cloud) == 0:
            empty = np.empty(0, dtype=np.int64)
            return PolicyCandidates(empty, np.empty(0, dtype=np.float32), 0)
        scene = scene if scene is not None else build_scene(cloud)
        start = time.perf_counter()
        input_rows = self._input_rows(cloud, scene)
        timings["sample"] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        normals_cam, points_m, normals, context = self._network_input(cloud, input_rows, scene)
        timings["normals"] = timings.get("normals", 0.0) + (time.perf_counter() - start) * 1e3

        # onnxruntime releases the interpreter lock while it runs: it runs on a worker
        # thread while this one builds the scene model's per-instance part, which
        # verification needs next (the same answers as in sequence; one of the two cores
        # is otherwise idle while the network runs). A model taking object context has
        # needed only the instances' centres and extents (``Scene.centres``) before it.
        start = time.perf_counter()
        job = network_threads().submit(self.bundle.session.run, points_m, normals, context)
        complete_scene(scene, timings)
        output = job.result()
        timings["inference"] = (time.perf_counter() - start) * 1e3

        # The sampler's picks, then every other input point with the classifier's score:
        # verification takes the best of them per object, and the one nearest each
        # object's centre of mass.
        picked = np.asarray(output.sample_indices, dtype=np.int64)
        rows, scores = unique_best(
            np.concatenate([input_rows[picked], input_rows]),
            np.clip(np.concatenate([output.sample_scores, output.point_scores]), 0.0, 1.0))
        # Normal of each candidate: the one it was given to the network with.
        distinct_rows, first_position = np.unique(input_rows, return_index=True)
        candidate_normals = normals_cam[first_position[np.searchsorted(distinct_rows, rows)]]
        return PolicyCandidates(rows, scores, int(distinct_rows.size),
                                normals_cam=candidate_normals)
