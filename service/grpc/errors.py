"""The service's problems as gRPC statuses: one mapping from an HTTP problem (``Problem``: status, slug,
detail) to a status code, with the problem in a ``google.rpc.ErrorInfo`` detail and its retry delay in a
``google.rpc.RetryInfo``, so a gRPC client learns exactly what an HTTP client does.

    HTTP 400 / 413 / 415 / 422  INVALID_ARGUMENT      shape, NaN, size, an out-of-range parameter
    HTTP 401                    UNAUTHENTICATED
    HTTP 403                    PERMISSION_DENIED
    HTTP 404, 410               NOT_FOUND             410: reason SESSION_GONE, metadata "reason"
    HTTP 408                    DEADLINE_EXCEEDED
    HTTP 409                    FAILED_PRECONDITION   stale frame, frame conflict, no frames yet
    HTTP 429, 503 server-busy   RESOURCE_EXHAUSTED    + RetryInfo
    HTTP 503 session-contention ABORTED               + RetryInfo
    HTTP 503 not-ready          UNAVAILABLE           + RetryInfo
    anything else               INTERNAL

``ErrorInfo``: domain ``parco.v1``, reason the slug in UPPER_SNAKE_CASE (``stale-frame`` ->
``STALE_FRAME``), metadata ``type`` (the HTTP problem type URI), ``http_status``, and the problem's
extensions (``reason`` of a 410, ``last_frame_idx`` of a 409) as strings.
"""

from __future__ import annotations

import grpc
from google.protobuf import any_pb2, duration_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_status import rpc_status

from parco.service.errors import TYPE_PREFIX, Problem

DOMAIN = "parco.v1"
"""``ErrorInfo.domain`` of every error this service sends."""

_BY_STATUS = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,
    404: grpc.StatusCode.NOT_FOUND,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    410: grpc.StatusCode.NOT_FOUND,
    413: grpc.StatusCode.INVALID_ARGUMENT,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.RESOURCE_EXHAUSTED,
}
_BY_SLUG = {
    "not-ready": grpc.StatusCode.UNAVAILABLE,
    "model-load-failed": grpc.StatusCode.UNAVAILABLE,
    "session-contention": grpc.StatusCode.ABORTED,
}


def status_code(problem: Problem) -> grpc.StatusCode:
    """The gRPC code with the meaning of ``problem``'s HTTP status (and slug, where one status means
    several things)."""
    return _BY_SLUG.get(problem.slug) or _BY_STATUS.get(problem.status, grpc.StatusCode.INTERNAL)


def reason(slug: str) -> str:
    """``ErrorInfo.reason`` of a problem slug: ``stale-frame`` -> ``STALE_FRAME``."""
    return slug.upper().replace("-", "_")


def retry_after(problem: Problem) -> float | None:
    """Seconds the client should wait before retrying (the problem's ``Retry-After``), if any."""
    value = problem.headers.get("Retry-After")
    try:
        return None if value is None else max(0.0, float(value))
    except ValueError:
        return None


def to_status(problem: Problem) -> grpc.Status:
    """``problem`` as a gRPC status with its ``ErrorInfo`` (and ``RetryInfo``) details, for
    ``context.abort_with_status``."""
    code = status_code(problem)
    metadata = {"type": TYPE_PREFIX + problem.slug, "http_status": str(problem.status)}
    metadata.update({k: str(v) for k, v in problem.extensions.items() if v is not None})
    details = [error_details_pb2.ErrorInfo(reason=reason(problem.slug), domain=DOMAIN, metadata=metadata)]
    wait = retry_after(problem)
    if wait is not None:
        seconds = int(wait)
        delay = duration_pb2.Duration(seconds=seconds, nanos=int((wait - seconds) * 1e9))
        details.append(error_details_pb2.RetryInfo(retry_delay=delay))
    packed = []
    for d in details:
        a = any_pb2.Any()
        a.Pack(d)
        packed.append(a)
    return rpc_status.to_status(status_pb2.Status(code=code.value[0], message=problem.detail, details=packed))


def message_too_large(what: str, size: int, limit: int) -> Problem:
    """413 (INVALID_ARGUMENT): ``what`` of ``size`` bytes over ``limit``."""
    return Problem(413, "body-too-large", "Request too large", f"{what} is {size} bytes; at most {limit}")


__all__ = ["DOMAIN", "message_too_large", "reason", "retry_after", "status_code", "to_status"]
