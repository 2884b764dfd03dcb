"""Read a predict request body, JSON or multipart, into one validated ``PredictInput``.

Both content types of API.md end up the same: validated ``PredictOptions`` plus the
still-encoded depth (and mask) bytes. Decoding the images is CPU work and happens in
the route, inside an inference slot; this step only parses and validates the envelope.

- ``application/json``: ``schemas.PredictRequest``; the depth is base64 in
  ``depth.data``, the mask base64 in ``mask``.
- ``multipart/form-data``: a file part ``depth`` (PNG, NPY or TIFF, told apart by their
  magic bytes), a part ``request`` with the JSON of ``schemas.PredictOptions``, and
  optionally a part ``scale`` (metres per unit of uint16 depth, default 0.001) and a
  part ``mask`` (a PNG or NPY file, or base64 text) instead of the ``mask`` field.

Validation failures raise FastAPI's ``RequestValidationError`` so that they get the
same 422 message (``intrinsics.fx: Input should be greater than 0``) in both cases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service import schemas
from service.codecs.depth import decode_base64, sniff_encoding
from service.errors import DecodeError, InvalidFieldError, UnsupportedMediaTypeError

JSON_MEDIA_TYPE = "application/json"
MULTIPART_MEDIA_TYPE = "multipart/form-data"
PART_DEPTH = "depth"
PART_REQUEST = "request"
PART_SCALE = "scale"
PART_MASK = "mask"
MULTIPART_PARTS = frozenset({PART_DEPTH, PART_REQUEST, PART_SCALE, PART_MASK})
#: At most this many file parts (depth, mask) and form fields (request, scale, mask).
MAX_FILE_PARTS = 2
MAX_FIELD_PARTS = 3
REJECT_REASON_MEDIA_TYPE = "unsupported_media_type"


@dataclass(frozen=True)
class PredictInput:
    """A parsed request: options, and the depth/mask still encoded.

    ``depth_data``/``mask_data`` are file bytes, or base64 text (JSON bodies) that
    ``depth_bytes()``/``mask_bytes()`` decode, so that this CPU work happens in the
    worker thread, not on the event loop. ``depth_field`` is how error messages name the
    depth (``depth.data`` in JSON, ``depth`` in multipart).
    """

    options: schemas.PredictOptions  # schemas.ScoreOptions for a score request
    depth_data: bytes | str
    depth_encoding: str
    depth_scale: float
    depth_dtype: str | None
    depth_width: int | None
    depth_height: int | None
    depth_field: str
    mask_data: bytes | str | None

    def depth_bytes(self) -> bytes:
        """The depth file's bytes (base64 decoded when it came in JSON)."""
        if isinstance(self.depth_data, str):
            return decode_base64(self.depth_data, field=self.depth_field)
        return self.depth_data

    def mask_bytes(self) -> bytes | None:
        """The mask file's bytes, or ``None`` without a mask."""
        if isinstance(self.mask_data, str):
            return decode_base64(self.mask_data, field=PART_MASK)
        return self.mask_data


def media_type_of(request: Request) -> str:
    """The request's media type, lower case, without parameters."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def _validation_error(exc: ValidationError, *, whole: str) -> RequestValidationError:
    """FastAPI's 422 error from pydantic's; problems of the whole document are named
    ``whole`` (``body`` for JSON, ``request`` for the multipart part)."""
    errors = []
    for error in exc.errors(include_url=False, include_context=False, include_input=False):
        location = tuple(error.get("loc", ())) or (whole,)
        errors.append({**error, "loc": location})
    return RequestValidationError(errors)


async def read_predict_input(request: Request) -> PredictInput:
    """Parse the body of a predict request of either content type (FastAPI dependency).

    A saturated server refuses (503) before reading the body.
    """
    return await _read_input(request, schemas.PredictRequest, schemas.PredictOptions)


async def read_score_input(request: Request) -> PredictInput:
    """Parse the body of a score request (``ScoreRequest`` / ``ScoreOptions``), either
    content type, as ``read_predict_input`` does a predict request's."""
    return await _read_input(request, schemas.ScoreRequest, schemas.ScoreOptions)


async def _read_input(request: Request, request_model: type[schemas.PredictOptions],
                      options_model: type[schemas.PredictOptions]) -> PredictInput:
    limiter = getattr(request.app.state, "limiter", None)
    if limiter is not None:
        limiter.check_admission()
    media_type = media_type_of(request)
    if media_type == JSON_MEDIA_TYPE or media_type.endswith("+json"):
        return await _read_json(request, request_model, options_model)
    if media_type == MULTIPART_MEDIA_TYPE:
        return await _read_multipart(request, options_model)
    request.app.state.metrics.reject(REJECT_REASON_MEDIA_TYPE)
    raise UnsupportedMediaTypeError(
        f"must be {JSON_MEDIA_TYPE} or {MULTIPART_MEDIA_TYPE}, got {media_type or 'none'!r}",
        field="Content-Type",
    )


async def _read_json(request: Request, request_model: type[schemas.PredictOptions],
                     options_model: type[schemas.PredictOptions]) -> PredictInput:
    body = await request.body()
    try:
        # Off the event loop: a body may be tens of megabytes of JSON.
        parsed: Any = await run_in_threadpool(request_model.model_validate_json, body)
    except ValidationError as exc:
        raise _validation_error(exc, whole="body") from None
    depth = parsed.depth
    options = options_model.model_construct(
        **{name: getattr(parsed, name) for name in options_model.model_fields}
    )
    return PredictInput(
        options=options,
        depth_data=depth.data,
        depth_encoding=depth.encoding,
        depth_scale=depth.scale,
        depth_dtype=depth.dtype,
        depth_width=depth.width,
        depth_height=depth.height,
        depth_field="depth.data",
        mask_data=parsed.mask,
    )


async def _part_bytes(value: UploadFile | str) -> bytes:
    if isinstance(value, UploadFile):
        return await value.read()
    return value.encode("utf-8")


def _parse_scale(text: str) -> float:
    try:
        scale = float(text)
    except ValueError:
        raise InvalidFieldError(f"must be a number, got {text[:32]!r}", field=PART_SCALE) \
            from None
    if not (math.isfinite(scale) and 0.0 < scale <= 1.0):
        raise InvalidFieldError(f"must be in (0, 1] metres per unit, got {scale!r}",
                                field=PART_SCALE)
    return scale


async def _read_multipart(request: Request,
                          options_model: type[schemas.PredictOptions]) -> PredictInput:
    settings = request.app.state.settings
    form = await request.form(max_files=MAX_FILE_PARTS, max_fields=MAX_FIELD_PARTS,
                              max_part_size=settings.max_body_bytes)
    try:
        unexpected = sorted(set(form.keys()) - MULTIPART_PARTS)
        if unexpected:
            raise InvalidFieldError(
                f"unexpected part(s) {', '.join(unexpected)}; expected "
                f"{', '.join(sorted(MULTIPART_PARTS))}", field="body")
        depth_part = form.get(PART_DEPTH)
        if not isinstance(depth_part, UploadFile):
            raise InvalidFieldError("a file part with the depth image is required",
                                    field=PART_DEPTH)
        request_part = form.get(PART_REQUEST)
        if request_part is None:
            raise InvalidFieldError("a part with the request JSON (without depth) is required",
                                    field=PART_REQUEST)
        try:
            options = options_model.model_validate_json(await _part_bytes(request_part))
        except ValidationError as exc:
            raise _validation_error(exc, whole=PART_REQUEST) from None
        scale_part = form.get(PART_SCALE)
        scale = schemas.DEFAULT_DEPTH_SCALE
        if scale_part is not None:
            scale = _parse_scale((await _part_bytes(scale_part)).decode("utf-8", "replace"))
        mask_part = form.get(PART_MASK)
        if mask_part is not None and options.mask is not None:
            raise InvalidFieldError("give the mask either as a file part or in the request "
                                    "JSON, not both", field=PART_MASK)
        mask: bytes | str | None = options.mask
        if isinstance(mask_part, UploadFile):
            mask = await mask_part.read()
        elif isinstance(mask_part, str):
            mask = mask_part  # a plain form field: base64 text, as in the JSON body
        depth_bytes = await depth_part.read()
    finally:
        await form.close()
    if not depth_bytes:
        raise DecodeError("the file part is empty", field=PART_DEPTH)
    encoding = sniff_encoding(depth_bytes)
    if encoding is None:
        raise DecodeError("is not a PNG, NPY or TIFF file", field=PART_DEPTH)
    return PredictInput(
        options=options,
        depth_data=depth_bytes,
        depth_encoding=encoding,
        depth_scale=scale,
        depth_dtype=None,
        depth_width=None,
        depth_height=None,
        depth_field=PART_DEPTH,
        mask_data=mask,
    )


def predict_request_body_openapi(request_schema: str = "PredictRequest",
                                 options_schema: str = "PredictOptions") -> dict[str, Any]:
    """The OpenAPI ``requestBody`` of predict (or, with ``ScoreRequest`` and
    ``ScoreOptions``, of score): both content types, referencing the component schemas."""
    return {
        "required": True,
        "content": {
            JSON_MEDIA_TYPE: {"schema": {"$ref": f"#/components/schemas/{request_schema}"}},
            MULTIPART_MEDIA_TYPE: {
                "schema": {
                    "type": "object",
                    "required": [PART_DEPTH, PART_REQUEST],
                    "properties": {
                        PART_DEPTH: {
                            "type": "string", "format": "binary",
                            "description": "Depth image file: 16-bit grayscale PNG, NPY "
                            "(uint16 or float32, 2-D) or 16-bit / float32 TIFF.",
                        },
                        PART_REQUEST: {
                            "$ref": f"#/components/schemas/{options_schema}",
                            "description": "The JSON body without `depth`.",
                        },
                        PART_SCALE: {
                            "type": "number", "exclusiveMinimum": 0, "maximum": 1,
                            "default": schemas.DEFAULT_DEPTH_SCALE,
                            "description": "Metres per unit of uint16 depth.",
                        },
                        PART_MASK: {
                            "type": "string", "format": "binary",
                            "description": "Optional ROI image (PNG or NPY), same size; "
                            "nonzero = may be grasped.",
                        },
                    },
                },
                "encoding": {PART_REQUEST: {"contentType": JSON_MEDIA_TYPE}},
            },
        },
    }
