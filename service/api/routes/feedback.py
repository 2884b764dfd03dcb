"""``POST /v1/feedback``, ``GET /v1/feedback/stats``, ``GET /v1/requests/{request_id}``.

Thin, plain ``def`` routes (the database calls run in FastAPI's threadpool) over
``service.feedback.service.FeedbackService``. Errors are domain exceptions mapped in
``service.api.errors``: 404 ``unknown_request``, 409 ``conflict``, 422
``invalid_field``, 503 ``database_unavailable`` with ``Retry-After``.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, Request, Response

from service import schemas
from service.api.context import STATE_LOG_FIELDS
from service.api.deps import FeedbackDep
from service.errors import InvalidFieldError
from service.feedback.store import StatsFilter

router = APIRouter(tags=["feedback"])


def _responses(*statuses: tuple[int, str]) -> dict[int | str, dict[str, Any]]:
    return {status: {"model": schemas.ErrorResponse, "description": text}
            for status, text in statuses}


_AUTH = (401, "Missing or invalid API key (when authentication is on).")
_UNAVAILABLE = (503, "The database cannot take the call now (Retry-After).")
_INVALID = (422, "Invalid field; the message names it.")


#: RFC 3339 date-time with its offset, as the schema's ``format: date-time`` says (the
#: lax datetime parsing of pydantic would also take numbers as Unix times).
_RFC3339 = re.compile(
    r"^\d{4}-\d{2}-\d{2}[Tt]\d{2}:\d{2}:\d{2}(\.\d{1,9})?([Zz]|[+-]\d{2}:\d{2})$")


def _utc(value: str | None, field: str) -> datetime | None:
    if value is None:
        return None
    try:
        if not _RFC3339.match(value):
            raise ValueError(value)
        parsed = datetime.fromisoformat(value.replace("z", "Z"))
    except ValueError:
        raise InvalidFieldError(f"must be an ISO 8601 date-time with its offset, e.g. "
                                f"2026-03-01T12:00:00Z; got {value[:40]!r}",
                                field=field) from None
    return parsed.astimezone(UTC)


_DATE_TIME = {"format": "date-time"}


@router.post(
    "/v1/feedback",
    response_model=schemas.FeedbackResponse,
    status_code=201,
    operation_id="feedback_v1",
    summary="Report the outcome of trying one grasp of an earlier answer",
    responses={
        200: {"model": schemas.FeedbackResponse,
              "description": "An exact repeat of recorded feedback (idempotent)."},
        **_responses((400, "The body is not JSON."), _AUTH,
                     (404, "No answer was recorded under that request_id."),
                     (409, "That request_id and rank already have another outcome."),
                     (422, "Invalid field, or a rank the answer did not have."),
                     _UNAVAILABLE),
    },
)
def post_feedback(body: schemas.FeedbackRequest, request: Request, response: Response,
                  feedback: FeedbackDep) -> schemas.FeedbackResponse:
    """Record what happened when a robot tried grasp ``rank`` of answer ``request_id``."""
    answer, created = feedback.report(body)
    response.status_code = 201 if created else 200
    request.scope["state"][STATE_LOG_FIELDS].update(
        feedback_request_id=body.request_id, rank=body.rank, outcome=body.outcome,
        repeat=not created,
    )
    return answer


@router.get(
    "/v1/feedback/stats",
    response_model=schemas.FeedbackStats,
    operation_id="feedback_stats_v1",
    summary="Success rates of the reported tries, overall, by model, policy and rank",
    responses=_responses(_AUTH, _INVALID, _UNAVAILABLE),
)
def feedback_stats(
    feedback: FeedbackDep,
    since: Annotated[str | None, Query(description="ISO 8601; tries at or after.",
                                       json_schema_extra=_DATE_TIME)] = None,
    until: Annotated[str | None, Query(description="ISO 8601; tries before.",
                                       json_schema_extra=_DATE_TIME)] = None,
    model: Annotated[str | None, Query(max_length=200, description="Model name.")] = None,
    version: Annotated[str | None, Query(max_length=100, description="Model version.")] = None,
    policy: Annotated[Literal["learned", "analytic"] | None, Query()] = None,
) -> schemas.FeedbackStats:
    """Tries and successes over an optional ``tried_at`` window."""
    return feedback.stats(StatsFilter(since=_utc(since, "since"), until=_utc(until, "until"),
                                      model=model,
                                      version=version, policy=policy))


@router.get(
    "/v1/requests/{request_id}",
    response_model=schemas.RecordedAnswer,
    operation_id="recorded_answer_v1",
    summary="A recorded /v1/predict answer and the feedback on it",
    responses=_responses(_AUTH, (404, "No answer was recorded under that request_id."),
                         _UNAVAILABLE),
)
def recorded_answer(
    feedback: FeedbackDep,
    request_id: Annotated[str, Path(min_length=1, max_length=schemas.MAX_REQUEST_ID_LENGTH)],
) -> schemas.RecordedAnswer:
    """The answer as it was given, what was asked, and every try reported on it."""
    return feedback.answer(request_id)
