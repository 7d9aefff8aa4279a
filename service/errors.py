"""Every error the service answers, as RFC 9457 problem details (``application/problem+json``).

Routes raise ``Problem`` (or one of the engine's typed errors, mapped here to a status); the handlers
installed by ``install_handlers`` turn them, FastAPI's validation errors and unknown routes into one
JSON shape: ``type``, ``title``, ``status``, ``detail`` (names the problem and how to fix it),
``instance`` (the request path) and ``request_id``, plus extensions such as ``reason`` on 410.
Anything unexpected is logged with its traceback by the ASGI middleware in ``parco.service.app`` and
answered with a generic 500.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from parco.service.engine.errors import (
    InvalidCenterError,
    InvalidInputError,
    InvalidMeshRequestError,
    InvalidPointsError,
    InvalidQualityError,
    InvalidSensorPoseError,
    InvalidWindowError,
    NonFinitePointsError,
    NoPointsError,
    PointsShapeError,
    TooFewPointsError,
    TooManyPointsError,
)

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:parco:problem:"
log = logging.getLogger("parco.service")


class ProblemModel(BaseModel):
    """RFC 9457 problem details, as every error response carries them."""

    type: str = Field(description="Problem type URI, e.g. urn:parco:problem:too-many-points.")
    title: str = Field(description="Short summary of the problem type.")
    status: int = Field(description="HTTP status code.")
    detail: str = Field(description="What exactly is wrong with this request and how to fix it.")
    instance: str = Field(description="The request path.")
    request_id: str | None = Field(None, description="Also in the X-Request-ID response header.")
    reason: str | None = Field(
        None, description="410 only: why the session ended (idle_timeout, max_lifetime, evicted, deleted)."
    )
    last_frame_idx: int | None = Field(None, description="409 stale-frame only: the session's newest frame.")


class Problem(Exception):
    """An expected error: status, a stable slug naming its kind, and a message naming the problem."""

    def __init__(
        self,
        status: int,
        slug: str,
        title: str,
        detail: str,
        headers: dict[str, str] | None = None,
        **extensions: Any,
    ):
        super().__init__(detail)
        self.status, self.slug, self.title, self.detail = status, slug, title, detail
        self.headers = dict(headers or {})
        self.extensions = extensions


def bad_request(slug: str, detail: str) -> Problem:
    return Problem(400, slug, "Malformed request body", detail)


def unprocessable(slug: str, detail: str) -> Problem:
    return Problem(422, slug, "Invalid request", detail)


def too_large(slug: str, detail: str) -> Problem:
    return Problem(413, slug, "Request too large", detail)


def unsupported_media_type(detail: str, slug: str = "unsupported-media-type") -> Problem:
    """415: a Content-Type, or an encoding inside the body (``unsupported-compression``), not accepted."""
    return Problem(415, slug, "Unsupported media type", detail)


def overloaded(status: int, slug: str, detail: str, retry_after_s: int) -> Problem:
    title = "Too many requests for this session" if status == 429 else "Server busy"
    return Problem(status, slug, title, detail, headers={"Retry-After": str(int(retry_after_s))})


def from_engine(e: InvalidInputError) -> Problem:
    """The engine's typed input errors -> HTTP status and slug (its message already names the problem).

    The one mapping: ``parco.service.work.Work`` applies it to everything it runs, and the handler
    installed by ``install_handlers`` to the engine calls made on the event loop (a session's centre)."""
    if isinstance(e, TooManyPointsError):
        return too_large("too-many-" + e.what.replace(" ", "-"), str(e))
    if isinstance(e, NoPointsError):
        return unprocessable("no-points", str(e))
    if isinstance(e, PointsShapeError):
        return unprocessable("invalid-shape", str(e))
    if isinstance(e, NonFinitePointsError):
        return unprocessable("non-finite-points", str(e))
    if isinstance(e, TooFewPointsError):
        return unprocessable("too-few-points", str(e))
    if isinstance(e, InvalidPointsError):
        return unprocessable("invalid-points", str(e))
    if isinstance(e, InvalidCenterError):
        return unprocessable("invalid-center", str(e))
    if isinstance(e, InvalidSensorPoseError):
        return unprocessable("invalid-sensor-pose", str(e))
    if isinstance(e, InvalidWindowError):
        return unprocessable("invalid-window", str(e))
    if isinstance(e, InvalidMeshRequestError):
        return unprocessable("invalid-mesh-request", str(e))
    if isinstance(e, InvalidQualityError):
        return unprocessable("invalid-" + e.what, str(e))
    return unprocessable("invalid-input", str(e))


def problem_response(
    request: Request | None,
    status: int,
    slug: str | None,
    title: str,
    detail: str,
    headers: dict[str, str] | None = None,
    path: str = "",
    request_id: str | None = None,
    **extensions: Any,
) -> JSONResponse:
    if request is not None:
        path = request.url.path
        request_id = getattr(request.state, "request_id", None)
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug if slug else "about:blank",
        "title": title,
        "status": status,
        "detail": detail,
        "instance": path,
        "request_id": request_id,
    }
    body.update({k: v for k, v in extensions.items() if v is not None})
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


def _loc(loc: tuple[Any, ...]) -> str:
    where = {"query": "query parameter", "path": "path parameter", "body": "body field", "header": "header"}
    if not loc:
        return "request"
    head, rest = str(loc[0]), ".".join(str(x) for x in loc[1:])
    return f"{where.get(head, head)} {rest!r}" if rest else where.get(head, head)


def install_handlers(app: FastAPI) -> None:
    """Route ``Problem``, engine input errors, validation errors and HTTP errors to problem+json."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, e: Problem) -> JSONResponse:
        return problem_response(request, e.status, e.slug, e.title, e.detail, e.headers, **e.extensions)

    @app.exception_handler(InvalidInputError)
    async def _engine(request: Request, e: InvalidInputError) -> JSONResponse:
        p = from_engine(e)
        return problem_response(request, p.status, p.slug, p.title, p.detail)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, e: RequestValidationError) -> JSONResponse:
        errors = e.errors()
        if any(err.get("type") == "json_invalid" for err in errors):
            return problem_response(
                request,
                400,
                "malformed-json",
                "Malformed request body",
                "the body is not valid JSON: "
                + "; ".join(str(err.get("ctx", {}).get("error", err.get("msg"))) for err in errors),
            )
        parts = [f"{_loc(tuple(err.get('loc', ())))}: {err.get('msg')}" for err in errors]
        return problem_response(request, 422, "validation-error", "Invalid request", "; ".join(parts))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException) -> JSONResponse:
        slug = {404: "not-found", 405: "method-not-allowed"}.get(e.status_code, "http-error")
        detail = e.detail if isinstance(e.detail, str) else str(e.detail)
        if e.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}; see /docs for the API"
        elif e.status_code == 405:
            detail = f"method {request.method} is not allowed on {request.url.path}"
        return problem_response(
            request, e.status_code, slug, _reason(e.status_code), detail, dict(e.headers or {})
        )


def _reason(status: int) -> str:
    from http import HTTPStatus

    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries documenting problem+json bodies for these statuses."""
    text = {
        400: "Malformed body (invalid JSON, .npy, .npz or PLY; raw float32 length not a multiple of 12).",
        401: "Missing or wrong API key (Authorization: Bearer KEY).",
        403: "The API key may not do this (listing sessions needs an admin key).",
        404: "Unknown session id (a session another API key created answers the same).",
        408: "The body did not arrive in time (body_timeout_s plus 1 s per body_min_rate bytes).",
        409: "Stale frame_idx (older than the session's last frame), a frame_idx already in the window "
        "with other points, or the session has no frames yet.",
        410: "The session ended: idle timeout, maximum lifetime, evicted by the session cap, or deleted "
        "(`reason` says which).",
        413: "Body larger than max_body_bytes, or more points than max_points / max_query_points "
        "(checked from Content-Length and the .npy header before the body is read).",
        415: "Content-Type is not one of the documented body formats.",
        422: "Valid syntax, invalid values: wrong shape, NaN/Inf, too few points in the model domain, "
        "resolution or window out of range, a sensor_pose that is not a 4x4 rigid transform.",
        429: "Too many requests pending on this session; retry after Retry-After seconds.",
        503: "Server saturated (max_in_flight) or the model is not loaded yet; retry after "
        "Retry-After seconds.",
    }
    schema = ProblemModel.model_json_schema()
    return {s: {"description": text[s], "content": {PROBLEM_JSON: {"schema": schema}}} for s in statuses}


__all__ = [
    "PROBLEM_JSON",
    "Problem",
    "ProblemModel",
    "bad_request",
    "from_engine",
    "install_handlers",
    "overloaded",
    "problem_response",
    "problem_responses",
    "too_large",
    "unprocessable",
    "unsupported_media_type",
]
