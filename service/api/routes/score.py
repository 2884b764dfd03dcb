"""``POST /v1/score``: "how good is THIS point?" for up to 256 given points.

Thin like the predict route: an inference slot, decode, ``predictor.score`` (the
analytic breakdown on the observed surface and, when the model bundle ships one, the
learned single-point scorer), the wire response. The body is predict's without
``top_k``, plus ``points`` (and ``include_scene``, which the viewer uses).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Request, Response

from service import schemas
from service.api.context import STATE_LOG_FIELDS, STATE_REQUEST_ID, STATE_STARTED
from service.api.deps import LimiterDep, MetricsDep, RegistryDep, SettingsDep
from service.api.request_body import PredictInput, predict_request_body_openapi, read_score_input
from service.api.routes.predict import (
    _ERROR_RESPONSES,
    STAGE_DECODE,
    STAGE_QUEUE,
    STAGE_TOTAL,
    _decode,
    build_params,
    json_response,
)
from service.api.scene_summary import scene_summary
from service.errors import GraspServiceError, ModelError
from service.geometry.camera import CameraIntrinsics
from service.geometry.transform import transform_directions, transform_points, validate_rigid
from service.scoring.points import PointQuery
from service.types import Scoring

logger = logging.getLogger(__name__)

router = APIRouter(tags=["score"])

_MS_PER_S = 1000.0


def queries_of(points: list[schemas.ScorePoint]) -> list[PointQuery]:
    """Domain queries (numpy, the answer's frame) of the validated points."""
    out = []
    for point in points:
        approach = None
        if point.approach is not None:
            approach = np.asarray(point.approach, dtype=np.float64)
            approach = approach / np.max(np.abs(approach))
            approach = approach / np.linalg.norm(approach)
        out.append(PointQuery(
            pixel_uv=None if point.pixel is None else np.asarray(point.pixel, np.float64),
            position_m=None if point.position is None else np.asarray(point.position,
                                                                      np.float64),
            approach=approach,
        ))
    return out


def _vector(values: np.ndarray) -> list[float]:
    return [float(v) for v in values]


def to_score_response(scoring: Scoring, request_id: str, timings_ms: dict[str, float],
                      include_scene: bool) -> schemas.ScoreResponse:
    """The wire response of a scoring (vectors in the answer's frame)."""
    points = scoring.points
    T = scoring.T_base_cam
    positions = transform_points(T, np.nan_to_num(points.contacts_cam_m))
    normals = transform_directions(T, np.nan_to_num(points.normals_cam))
    approaches = transform_directions(T, np.nan_to_num(points.approaches_cam))
    entries = []
    for i in range(len(points)):
        if not points.valid[i]:
            entries.append(schemas.PointScore(index=i, valid=False, reason=points.reason[i]))
            continue
        learned = None
        if scoring.learned is not None and np.isfinite(scoring.learned[i]):
            learned = float(np.clip(scoring.learned[i], 0.0, 1.0))
        entries.append(schemas.PointScore(
            index=i, valid=True, score=learned,
            seal=float(np.clip(points.seal[i], 0.0, 1.0)),
            wrench=float(np.clip(points.wrench[i], 0.0, 1.0)),
            quality=float(np.clip(points.quality[i], 0.0, 1.0)),
            collision=bool(points.collision[i]),
            position=_vector(positions[i]), normal=_vector(normals[i]),
            approach=_vector(approaches[i]), pixel=_vector(points.pixels_uv[i]),
            instance=int(points.instance[i]) if points.instance[i] >= 0 else None,
        ))
    identity, scorer = scoring.model, scoring.scorer
    return schemas.ScoreResponse(
        scores=entries,
        frame=scoring.frame,  # type: ignore[arg-type]
        model=schemas.ModelRef(name=identity.name, version=identity.version,
                               sha256=identity.sha256),
        scorer=None if scorer is None else schemas.ModelRef(
            name=scorer.name, version=scorer.version, sha256=scorer.sha256),
        request_id=request_id,
        timings_ms=timings_ms,
        warnings=list(scoring.warnings),
        scene=(scene_summary(scoring.scene, scoring.cloud)
               if include_scene and scoring.scene is not None else None),
    )


def score(
    request: Request,
    body: Annotated[PredictInput, Depends(read_score_input)],
    registry: RegistryDep,
    limiter: LimiterDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> Response:
    """Seal, wrench, collision, quality and the learned single-point score of each given
    point (pixels, or positions in the answer's frame); points that hit no surface are
    answered ``valid: false`` with a reason. Same deadlines and limits as predict."""
    entered = time.perf_counter()
    state = request.scope["state"]
    request_id: str = state[STATE_REQUEST_ID]
    deadline = state.get(STATE_STARTED, time.monotonic()) + settings.request_timeout_s
    options = body.options
    assert isinstance(options, schemas.ScoreOptions)
    predictor, scorer = registry.select_scorer(options.model)

    def job() -> tuple[Scoring, float, float]:
        started = time.perf_counter()
        depth_m, mask = _decode(body, settings.max_image_pixels)
        intrinsics = CameraIntrinsics.from_schema(options.intrinsics)
        T_base_cam = validate_rigid(options.camera_to_base, field="camera_to_base")
        params = replace(build_params(options, mask), top_k=schemas.DEFAULT_TOP_K)
        queries = queries_of(options.points)
        decoded = time.perf_counter()
        try:
            scoring = predictor.score(depth_m, intrinsics, T_base_cam, params, queries,
                                      point_scorer=scorer)
        except GraspServiceError:
            raise
        except Exception as exc:
            logger.exception("request %s: scoring failed", request_id)
            raise ModelError(
                f"scoring failed while answering ({type(exc).__name__}); the server log "
                f"has the details under request id {request_id}"
            ) from exc
        return scoring, (decoded - started) * _MS_PER_S, started

    scoring, decode_ms, job_started = limiter.run(job, deadline)
    timings_ms = {STAGE_DECODE: decode_ms, **scoring.timings_ms}
    timings_ms[STAGE_QUEUE] = (job_started - entered) * _MS_PER_S
    response = to_score_response(scoring, request_id, timings_ms, options.include_scene)
    timings_ms[STAGE_TOTAL] = (time.perf_counter() - entered) * _MS_PER_S
    response.timings_ms = {k: round(v, 3) for k, v in timings_ms.items()}
    metrics.observe_stages(timings_ms, scoring.policy)
    state[STATE_LOG_FIELDS].update(
        policy=scoring.policy, model=scoring.model.name,
        model_version=scoring.model.version, points=len(response.scores),
    )
    return json_response(response)


router.add_api_route(
    "/v1/score",
    score,
    methods=["POST"],
    response_model=schemas.ScoreResponse,
    operation_id="score_v1",
    summary="How good is a suction at each of these points",
    responses=_ERROR_RESPONSES,
    openapi_extra={"requestBody": predict_request_body_openapi("ScoreRequest", "ScoreOptions")},
)
