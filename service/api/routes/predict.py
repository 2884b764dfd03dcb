"""``POST /v1/predict`` (and, identically, ``POST /predict``).

The route is thin and plain ``def`` (FastAPI runs it in its threadpool): it takes an
inference slot, decodes the images and calls ``predictor.predict`` inside it, and
turns the ``Prediction`` into a ``PredictResponse``. Errors are domain exceptions; an
unexpected exception of the predictor becomes ``ModelError`` (500 ``model_error``),
logged with its traceback, and the server goes on.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel

from service import schemas
from service.api.context import STATE_LOG_FIELDS, STATE_REQUEST_ID, STATE_STARTED
from service.api.deps import LimiterDep, MetricsDep, RegistryDep, SettingsDep
from service.api.request_body import PredictInput, predict_request_body_openapi, read_predict_input
from service.codecs.depth import (
    check_matches_intrinsics,
    decode_depth,
    decode_mask,
    depth_to_metres,
)
from service.errors import GraspServiceError, ModelError
from service.geometry.camera import CameraIntrinsics
from service.geometry.transform import validate_rigid
from service.types import ExcludeSphere, Prediction, PredictParams

logger = logging.getLogger(__name__)

router = APIRouter(tags=["predict"])

STAGE_DECODE = "decode"
STAGE_QUEUE = "queue"
STAGE_TOTAL = "total"
_MS_PER_S = 1000.0

_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": schemas.ErrorResponse, "description": description}
    for status, description in (
        (400, "Undecodable image or base64."),
        (401, "Missing or invalid API key (when authentication is on)."),
        (408, "The body did not arrive within the request deadline."),
        (413, "Body or image over the configured limits."),
        (415, "Content type is neither JSON nor multipart/form-data."),
        (422, "Invalid field; the message names it."),
        (500, "The policy failed on a valid request."),
        (503, "No model loaded for the policy asked for, or saturated (Retry-After)."),
        (504, "The per-request deadline passed."),
    )
}


def unit_vector(values: list[float]) -> np.ndarray:
    """(3,) float64 unit vector along ``values`` (finite, non-zero), for any magnitude:
    scaling by the largest component first keeps the norm from overflowing."""
    vector = np.asarray(values, dtype=np.float64)
    vector = vector / np.max(np.abs(vector))
    return vector / np.linalg.norm(vector)


def build_params(options: schemas.PredictOptions, mask: np.ndarray | None) -> PredictParams:
    """Domain parameters (SI units, base frame, numpy) from the validated options."""
    workspace = options.workspace
    return PredictParams(
        top_k=options.top_k,
        policy=options.policy,
        model=options.model,
        mask=mask,
        workspace_min_base_m=np.asarray(workspace.min, np.float64) if workspace else None,
        workspace_max_base_m=np.asarray(workspace.max, np.float64) if workspace else None,
        depth_range_m=(
            (float(options.depth_range[0]), float(options.depth_range[1]))
            if options.depth_range else None
        ),
        min_separation_m=options.min_separation,
        exclude=tuple(
            ExcludeSphere(np.asarray(region.position, np.float64), region.radius)
            for region in options.exclude
        ),
        max_approach_angle_deg=options.max_approach_angle_deg,
        approach_axis_base=(
            None if options.approach_axis is None else unit_vector(options.approach_axis)
        ),
        cup_radius_m=options.cup_radius,
    )


def _decode(body: PredictInput, max_pixels: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W) float32 metres with NaN for no reading, and the (H, W) bool mask."""
    depth = decode_depth(
        body.depth_bytes(), body.depth_encoding,  # type: ignore[arg-type]
        max_pixels=max_pixels, dtype=body.depth_dtype,  # type: ignore[arg-type]
        width=body.depth_width, height=body.depth_height, field=body.depth_field,
    )
    intrinsics = body.options.intrinsics
    check_matches_intrinsics(depth.shape, intrinsics.width, intrinsics.height)
    mask = None
    mask_bytes = body.mask_bytes()
    if mask_bytes is not None:
        mask = decode_mask(mask_bytes, depth.shape, max_pixels=max_pixels)
    return depth_to_metres(depth, body.depth_scale), mask


def json_response(body: BaseModel) -> Response:
    """``body`` serialised as the JSON response. A route returning its model instead
    would have FastAPI validate it against ``response_model`` again, on the thread pool
    for a plain ``def`` route; ``response_model`` still documents the schema."""
    return Response(body.model_dump_json(), media_type="application/json")


def to_response(prediction: Prediction, request_id: str,
                timings_ms: dict[str, float]) -> schemas.PredictResponse:
    """The wire response of a prediction."""
    grasps = [
        schemas.Grasp(
            rank=g.rank,
            score=float(np.clip(g.score, 0.0, 1.0)),
            position=np.asarray(g.position_m, float).tolist(),
            approach=np.asarray(g.approach, float).tolist(),
            normal=np.asarray(g.normal, float).tolist(),
            quaternion=np.asarray(g.quaternion_xyzw, float).tolist(),
            pixel=np.asarray(g.pixel_uv, float).tolist(),
            pregrasp_position=np.asarray(g.pregrasp_position_m, float).tolist(),
            instance=g.instance if g.instance >= 0 else None,
        )
        for g in prediction.grasps
    ]
    identity = prediction.model
    return schemas.PredictResponse(
        grasps=grasps,
        frame=prediction.frame,  # type: ignore[arg-type]
        model=schemas.ModelRef(name=identity.name, version=identity.version,
                               sha256=identity.sha256),
        policy=prediction.policy,  # type: ignore[arg-type]
        request_id=request_id,
        timings_ms=timings_ms,
        num_points=prediction.num_points,
        warnings=list(prediction.warnings),
    )


def predict(
    request: Request,
    body: Annotated[PredictInput, Depends(read_predict_input)],
    registry: RegistryDep,
    limiter: LimiterDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> Response:
    """Ranked suction grasps for one depth image (JSON or multipart, see API.md).

    Deadline: ``Settings.request_timeout_s`` from arrival; past it the answer is 504
    ``deadline_exceeded``. With every inference slot busy and the queue full the answer
    is an immediate 503 ``overloaded`` with ``Retry-After``.
    """
    entered = time.perf_counter()
    state = request.scope["state"]
    request_id: str = state[STATE_REQUEST_ID]
    deadline = state.get(STATE_STARTED, time.monotonic()) + settings.request_timeout_s
    policy, predictor = registry.select(body.options.policy, body.options.model)
    state[STATE_LOG_FIELDS]["policy"] = policy

    def job() -> tuple[Prediction, float, float, np.ndarray, np.ndarray | None]:
        started = time.perf_counter()
        depth_m, mask = _decode(body, settings.max_image_pixels)
        intrinsics = CameraIntrinsics.from_schema(body.options.intrinsics)
        T_base_cam = validate_rigid(body.options.camera_to_base, field="camera_to_base")
        params = replace(build_params(body.options, mask), policy=policy)
        decoded = time.perf_counter()
        try:
            prediction = predictor.predict(depth_m, intrinsics, T_base_cam, params)
        except GraspServiceError:
            raise
        except Exception as exc:
            logger.exception("request %s: policy %s failed", request_id, policy)
            raise ModelError(
                f"policy '{policy}' failed while answering ({type(exc).__name__}); "
                f"the server log has the details under request id {request_id}"
            ) from exc
        return prediction, (decoded - started) * _MS_PER_S, started, depth_m, mask

    prediction, decode_ms, job_started, depth_m, mask = limiter.run(job, deadline)
    timings_ms = {STAGE_DECODE: decode_ms, **prediction.timings_ms}
    timings_ms[STAGE_QUEUE] = (job_started - entered) * _MS_PER_S
    response = to_response(prediction, request_id, timings_ms)
    timings_ms[STAGE_TOTAL] = (time.perf_counter() - entered) * _MS_PER_S
    response.timings_ms = {k: round(v, 3) for k, v in timings_ms.items()}

    # Recorded for feedback by a background writer: a queue insert, never a database call.
    feedback = getattr(request.app.state, "feedback", None)
    if feedback is not None and settings.record_answers:
        feedback.record(response, body.options, depth_m, mask)

    metrics.observe_stages(timings_ms, prediction.policy)
    metrics.grasps_returned.observe(len(response.grasps))
    state[STATE_LOG_FIELDS].update(
        policy=prediction.policy,
        model=prediction.model.name,
        model_version=prediction.model.version,
        num_points=prediction.num_points,
        grasps=len(response.grasps),
    )
    return json_response(response)


for _path, _operation_id in (("/v1/predict", "predict_v1"), ("/predict", "predict")):
    router.add_api_route(
        _path,
        predict,
        methods=["POST"],
        response_model=schemas.PredictResponse,
        operation_id=_operation_id,
        summary="Ranked suction grasps for one depth image",
        responses=_ERROR_RESPONSES,
        openapi_extra={"requestBody": predict_request_body_openapi()},
    )
