"""``Predictor``: depth image in, ranked grasps out. Pure numpy; no web framework.

preprocess (the policy's ``PreprocessParams``) -> scene model (``service.scene``:
support, up, region of interest, instances) -> policy candidates -> verification and
refinement (``service.scoring.verify``) -> ranking (exclude, approach cone, min
separation, spread across instances, top_k) -> poses (quaternion, pre-grasp).
Per-stage milliseconds go to ``Prediction.timings_ms`` under "backproject",
"preprocess", "normals", "scene", "inference", "verify", "postprocess" and "total" (the
route adds "decode"); a policy may add its own (the learned one adds "sample").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import Cloud, preprocess
from service.geometry.transform import (
    transform_directions,
    transform_points,
    validate_rigid,
)
from service.inference.session import limit_blas_threads
from service.policies import Policy, RequestAwarePolicy
from service.pose.grasp_pose import DEFAULT_STANDOFF_M, grasp_quaternions, pregrasp_position
from service.pose.ranking import rank_grasps
from service.scene import Scene, SceneParams, build_scene
from service.scoring.points import PointQuery, all_invalid, score_points
from service.scoring.verify import (
    VerifiedCandidates,
    VerifyParams,
    unseen_centre_candidates,
    verify_candidates,
)
from service.types import (
    DEFAULT_CUP_RADIUS_M,
    GraspResult,
    Prediction,
    PredictParams,
    Scoring,
)

logger = logging.getLogger(__name__)

#: Below this fraction of valid pixels an answer says the frame is mostly holes.
FEW_VALID_FRACTION = 0.05
WARN_NO_DEPTH = "no valid depth reading in the image (every pixel is 0, NaN or inf)"
WARN_EMPTY_ROI = "no depth reading inside the mask, workspace and depth range"
WARN_NO_GRASPS = "no graspable surface found"
WARN_ALL_FILTERED = "every candidate was removed by exclude / max_approach_angle_deg"
#: Below this best score an answer says the cell should re-image or call for help.
LOW_CONFIDENCE_SCORE = 0.3
#: Each earlier pick on the same object instance scales a candidate's ranking score by
#: this, so that after a failed pick the next try is on another object when one scores
#: comparably.
INSTANCE_SPREAD_DECAY = 0.7


#: Ranking weight of a candidate on an object the sensor read little of
#: (``Instance.unseen``; its returned score stays its own):
#: with an object the sensor read well beside it scoring comparably, that one is tried
#: first. On the tuning scenes: learned clutter top-1 83.3 -> 86.7 %, every other
#: figure the same (0.5 gave the same as 0.8).
UNSEEN_RANK_WEIGHT = 0.8
UNSEEN_OBJECT_WARNING = "the sensor read little of the best grasp's object"


def unseen_object_warning(hole_fraction: float) -> str:
    """An answer whose best grasp lies on an object the scene model calls unseen
    (``Instance.unseen``) says the sensor read little of it: a shiny, dark or
    transparent surface leaves fragments whose centre of mass and seal are estimates."""
    return (f"{UNSEEN_OBJECT_WARNING}: {hole_fraction:.0%} of it borders missing depth (a "
            "shiny, dark or transparent surface?), so its centre of mass and seal are "
            "estimates; consider re-imaging the scene")


STAND_IN_WARNING = "no depth reading backs grasp"


def stand_in_warning(ranks: list[int]) -> str:
    which = ", ".join(str(r) for r in ranks)
    return (f"{STAND_IN_WARNING} rank {which}: it stands over the estimated centre of an "
            "object the sensor read little of, at the height of the fragments it read; "
            "approach it with a guarded move")


def low_confidence_warning(best: float) -> str:
    return (f"the best grasp scores only {best:.2f} (below {LOW_CONFIDENCE_SCORE}): "
            "consider re-imaging the scene or asking for help before trying it")


def _workspace(params: PredictParams) -> tuple[np.ndarray, np.ndarray] | None:
    """The request's workspace box (min, max), base frame, or None."""
    if params.workspace_min_base_m is None or params.workspace_max_base_m is None:
        return None
    return (params.workspace_min_base_m, params.workspace_max_base_m)


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


class Predictor:
    """Answers predict requests with the registered policies.

    Args:
        policies: ``{name: policy}`` (see ``service.policies``).
        default_policy: the name used when a request names none.
        standoff_m: distance of the pre-grasp point back along the approach.
    """

    def __init__(
        self,
        policies: Mapping[str, Policy],
        default_policy: str,
        *,
        standoff_m: float = DEFAULT_STANDOFF_M,
        scene_params: SceneParams | None = None,
        verify_params: VerifyParams | None = None,
    ) -> None:
        if default_policy not in policies:
            raise ValueError(f"default policy {default_policy!r} is not among {sorted(policies)}")
        limit_blas_threads()
        self.policies = dict(policies)
        self.default_policy = default_policy
        self.standoff_m = standoff_m
        self.scene_params = scene_params or SceneParams()
        self.verify_params = verify_params or VerifyParams()

    @staticmethod
    def _cloud(policy: Policy, depth_m: np.ndarray, intrinsics: CameraIntrinsics,
               T: np.ndarray, params: PredictParams, timings: dict[str, float]) -> Cloud:
        """The request's cloud, prepared as ``policy`` needs it."""
        return preprocess(
            depth_m, intrinsics, T, policy.preprocess_params,
            mask=params.mask, workspace=_workspace(params), depth_range=params.depth_range_m,
            timings=timings,
        )

    def predict(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        T_base_cam: np.ndarray,
        params: PredictParams,
    ) -> Prediction:
        """Ranked grasps for one depth frame.

        Args:
            depth_m: (H, W) float depth, metres; 0/NaN/inf = no reading.
            intrinsics: the camera's intrinsics (size must match the image).
            T_base_cam: (4, 4) rigid camera-to-base; identity = answer in the camera frame.
            params: validated per-request options.

        Bad input raises ``InvalidFieldError``; an image with nothing to grasp is an
        empty ``Prediction`` with a warning.
        """
        start_total = time.perf_counter()
        name = params.policy or self.default_policy
        policy = self.policies.get(name)
        if policy is None:
            raise InvalidFieldError(
                f"policy {name!r} is not available (available: {sorted(self.policies)})",
                field="policy",
            )
        T = validate_rigid(T_base_cam)
        timings: dict[str, float] = {}
        cloud = self._cloud(policy, depth_m, intrinsics, T, params, timings)
        warnings: list[str] = []
        total_pixels = intrinsics.width * intrinsics.height
        if cloud.num_valid_pixels == 0:
            warnings.append(WARN_NO_DEPTH)
        elif len(cloud) == 0:
            warnings.append(WARN_EMPTY_ROI)
        elif cloud.num_valid_pixels < FEW_VALID_FRACTION * total_pixels:
            warnings.append(
                f"few valid depth readings: {cloud.num_valid_pixels} of {total_pixels} pixels"
            )

        grasps: list[GraspResult] = []
        num_points = 0
        scene: Scene | None = None
        if len(cloud) > 0:
            start = time.perf_counter()
            scene = build_scene(cloud, self.scene_params)
            timings["scene"] = _ms(start)
            warnings.extend(scene.warnings)
            start = time.perf_counter()
            if isinstance(policy, RequestAwarePolicy):
                result = policy.candidates_for_request(cloud, params, timings, scene=scene)
            else:
                result = policy.candidates(cloud, timings, scene=scene)
            timings.setdefault("inference", _ms(start))
            num_points = int(result.num_points)
            warnings.extend(getattr(result, "warnings", ()) or ())
            start = time.perf_counter()
            cup_radius = float(params.cup_radius_m or getattr(policy, "cup_radius_m", None)
                               or DEFAULT_CUP_RADIUS_M)
            verified = verify_candidates(
                cloud, scene, np.asarray(result.indices), np.asarray(result.scores),
                getattr(result, "normals_cam", None), cup_radius, self.verify_params,
                exclude=params.exclude,
            ).extended(unseen_centre_candidates(cloud, scene, cup_radius, self.verify_params,
                                                mask=params.mask,
                                                workspace=_workspace(params)))
            warnings.extend(verified.warnings)
            timings["verify"] = _ms(start)
            start = time.perf_counter()
            grasps = self._postprocess(cloud, verified, params, warnings, cup_radius,
                                       scene)
            timings["postprocess"] = _ms(start)
        timings.setdefault("inference", 0.0)
        timings.setdefault("postprocess", 0.0)
        timings["total"] = _ms(start_total)
        logger.debug("predict: policy %s, %d points, %d grasps", name, num_points, len(grasps))
        return Prediction(
            grasps=grasps,
            frame=cloud.frame,
            policy=name,
            model=policy.identity,
            num_points=num_points,
            timings_ms=timings,
            warnings=warnings,
            scene=scene,
        )

    def warm_up(self) -> float:
        """Answer one small rendered table-top frame with every policy, and return the
        milliseconds it took: the compiled loops of the suction model and the scene
        model are compiled (or loaded from their cache) here, at start-up, instead of
        in a caller's first request."""
        from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth

        start = time.perf_counter()
        intrinsics = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320,
                                      height=240)
        T_base_cam = look_at(np.array([0.1, -0.25, 0.6]), np.zeros(3))
        depth_m = render_depth(box_and_cylinder_scene(), intrinsics, T_base_cam)
        for name in self.policies:
            self.predict(depth_m, intrinsics, T_base_cam, PredictParams(policy=name))
        return _ms(start)

    def score(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        T_base_cam: np.ndarray,
        params: PredictParams,
        queries: list[PointQuery],
        point_scorer: Any = None,
    ) -> Scoring:
        """Score the given points (``POST /v1/score``) on one depth frame.

        The same line as ``predict`` up to the scene model (preprocessing of the default
        policy, ``build_scene`` once), then ``scoring.points.score_points``: each query's
        contact, footprint normal, seal, wrench about its instance's centre of mass and
        collision, by the one implementation verification uses. ``point_scorer`` (a
        ``service.inference.single_point.SinglePointModel``) adds the learned
        probability. ``params.policy`` is ignored; ``top_k`` and the ranking options too.
        """
        start_total = time.perf_counter()
        policy = self.policies[self.default_policy]
        T = validate_rigid(T_base_cam)
        timings: dict[str, float] = {}
        cloud = self._cloud(policy, depth_m, intrinsics, T, params, timings)
        warnings: list[str] = []
        if cloud.num_valid_pixels == 0:
            warnings.append(WARN_NO_DEPTH)
        elif len(cloud) == 0:
            warnings.append(WARN_EMPTY_ROI)
        if len(cloud) == 0:
            timings["total"] = _ms(start_total)
            return Scoring(
                points=all_invalid(queries, warnings[-1]), learned=None, frame=cloud.frame,
                policy=self.default_policy, model=policy.identity,
                scorer=None if point_scorer is None else point_scorer.identity,
                T_base_cam=T, timings_ms=timings, warnings=warnings, cloud=cloud,
            )
        start = time.perf_counter()
        scene = build_scene(cloud, self.scene_params).complete()
        timings["scene"] = _ms(start)
        warnings.extend(scene.warnings)
        cup_radius = float(params.cup_radius_m or getattr(policy, "cup_radius_m", None)
                           or DEFAULT_CUP_RADIUS_M)
        start = time.perf_counter()
        scores = score_points(cloud, scene, queries, cup_radius, self.verify_params.suction,
                              mask=params.mask, workspace=_workspace(params))
        timings["verify"] = _ms(start)
        learned = None
        if point_scorer is not None:
            start = time.perf_counter()
            learned = np.full(len(scores), np.nan)
            ok = np.flatnonzero(scores.valid)
            if len(ok) and len(cloud):
                learned[ok] = point_scorer.score(cloud, scene, scores.contacts_cam_m[ok],
                                                 scores.normals_cam[ok])
            timings["inference"] = _ms(start)
        timings.setdefault("inference", 0.0)
        timings["total"] = _ms(start_total)
        return Scoring(
            points=scores, learned=learned, frame=cloud.frame, policy=self.default_policy,
            model=policy.identity,
            scorer=None if point_scorer is None else point_scorer.identity,
            T_base_cam=T, timings_ms=timings, warnings=warnings, scene=scene, cloud=cloud,
        )

    def _postprocess(
        self, cloud: Cloud, verified: VerifiedCandidates, params: PredictParams,
        warnings: list[str], cup_radius_m: float, scene: Scene | None = None,
    ) -> list[GraspResult]:
        if len(verified) == 0:
            warnings.append(WARN_NO_GRASPS)
            return []
        scores = np.clip(verified.scores, 0.0, 1.0)
        normals = transform_directions(cloud.T_base_cam, verified.normals_cam)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        positions = transform_points(cloud.T_base_cam, verified.positions_cam_m)
        approaches = -normals
        # Each candidate's instance's share of cells next to missing depth and whether
        # the sensor read little of it (0 and no off every instance: the tables' last
        # entries, which instance -1 reads).
        instances = scene.instances if scene is not None else ()
        which = np.where(verified.instance < len(instances), verified.instance, -1)
        holes = np.array([inst.hole_fraction for inst in instances] + [0.0])[which]
        unseen = np.array([inst.unseen for inst in instances] + [False])[which]
        # Without the request's min_separation no two grasps are closer than the cup's
        # radius: the second would seal on much the same surface as the first, so it is
        # no fallback for it (0 turns the thinning off).
        order = rank_grasps(
            positions, approaches, scores * np.where(unseen, UNSEEN_RANK_WEIGHT, 1.0),
            top_k=params.top_k,
            min_separation_m=(cup_radius_m if params.min_separation_m is None
                              else params.min_separation_m),
            exclude=params.exclude,
            max_approach_angle_deg=params.max_approach_angle_deg,
            approach_axis=params.approach_axis_base,
            groups=verified.instance,
            group_decay=INSTANCE_SPREAD_DECAY,
        )
        if len(order) == 0:
            warnings.append(WARN_ALL_FILTERED)
            return []
        if scores[order[0]] < LOW_CONFIDENCE_SCORE:
            warnings.append(low_confidence_warning(float(scores[order[0]])))
        if unseen[order[0]]:
            warnings.append(unseen_object_warning(float(holes[order[0]])))
        stand_ins = [rank for rank, i in enumerate(order.tolist()) if verified.source_rows[i] < 0]
        if stand_ins:
            warnings.append(stand_in_warning(stand_ins))
        quaternions = grasp_quaternions(approaches[order])
        pregrasp = pregrasp_position(positions[order], approaches[order], self.standoff_m)
        return [
            GraspResult(
                rank=rank,
                score=float(scores[i]),
                position_m=positions[i],
                approach=approaches[i],
                normal=normals[i],
                quaternion_xyzw=quaternions[rank],
                pixel_uv=verified.pixels_uv[i].astype(np.float64),
                pregrasp_position_m=pregrasp[rank],
                instance=int(verified.instance[i]),
                seal=float(verified.seal[i]),
                wrench=float(verified.wrench[i]),
                prior=float(verified.prior[i]),
            )
            for rank, i in enumerate(order.tolist())
        ]
