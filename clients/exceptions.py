"""The client's exception tree: one class per kind of failure a caller handles differently.

ParcoError
├── APIConnectionError           the request did not get an answer (refused, reset, DNS ...)
│   └── APITimeoutError          ... within the timeout
└── APIStatusError               the server answered 4xx / 5xx: status_code, message, request_id, problem
    ├── InvalidRequestError      400, 415, 422: the request is wrong (body, shape, NaN, resolution ...)
    ├── AuthenticationError      401
    ├── PermissionDeniedError    403: the key may not do this (listing sessions needs an admin key)
    ├── NotFoundError            404: unknown session (or another key's)
    ├── ConflictError            409: stale frame_idx, or no frames yet
    ├── GoneError                410: the session ended (``reason``: idle_timeout, max_lifetime, ...)
    ├── TooLargeError            413: too many points or too large a body
    ├── OverloadedError          429, 503: retry after ``retry_after`` seconds
    └── ServerError              other 5xx
"""

from __future__ import annotations

from typing import Any


class ParcoError(Exception):
    """Base of every error the client raises."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class APIConnectionError(ParcoError):
    """No answer from the server (connection refused or reset, name not resolved, ...)."""


class APITimeoutError(APIConnectionError):
    """No answer within the client's timeout."""


class APIStatusError(ParcoError):
    """The server answered with an error status; ``message`` is its problem ``detail``."""

    def __init__(
        self,
        status_code: int,
        message: str,
        request_id: str | None = None,
        problem: dict[str, Any] | None = None,
        retry_after: float | None = None,
    ):
        super().__init__(message)
        self.status_code = status_code
        self.request_id = request_id
        self.problem = problem or {}
        """The RFC 9457 problem document (type, title, status, detail, instance, ...)."""
        self.retry_after = retry_after
        """Seconds from the Retry-After header, if any."""

    @property
    def type(self) -> str:
        return str(self.problem.get("type", "about:blank"))

    def __str__(self) -> str:
        rid = f" (request {self.request_id})" if self.request_id else ""
        return f"{self.status_code}: {self.message}{rid}"


class InvalidRequestError(APIStatusError):
    """400, 415, 422: malformed body, wrong content type, wrong shape, NaN/Inf, out-of-range parameter."""


class AuthenticationError(APIStatusError):
    """401: missing or wrong API key."""


class PermissionDeniedError(APIStatusError):
    """403: the API key may not do this (e.g. a client key listing sessions)."""


class NotFoundError(APIStatusError):
    """404: unknown session (or route); a session another API key created answers the same."""


class ConflictError(APIStatusError):
    """409: a stale frame_idx, or a session with no frames yet."""


class GoneError(APIStatusError):
    """410: the session ended; ``reason`` says why (idle_timeout, max_lifetime, evicted, deleted)."""

    @property
    def reason(self) -> str | None:
        return self.problem.get("reason")


class TooLargeError(APIStatusError):
    """413: too many points or too large a body."""


class OverloadedError(APIStatusError):
    """429 (this session has too many pending requests) or 503 (server saturated or not ready)."""


class ServerError(APIStatusError):
    """5xx other than 503."""


_BY_STATUS: dict[int, type[APIStatusError]] = {
    400: InvalidRequestError,
    401: AuthenticationError,
    403: PermissionDeniedError,
    404: NotFoundError,
    409: ConflictError,
    410: GoneError,
    413: TooLargeError,
    415: InvalidRequestError,
    422: InvalidRequestError,
    429: OverloadedError,
    503: OverloadedError,
}


def error_class(status_code: int) -> type[APIStatusError]:
    """The exception class for an error status."""
    if status_code in _BY_STATUS:
        return _BY_STATUS[status_code]
    return ServerError if status_code >= 500 else APIStatusError


__all__ = [
    "APIConnectionError",
    "APIStatusError",
    "APITimeoutError",
    "AuthenticationError",
    "ConflictError",
    "GoneError",
    "InvalidRequestError",
    "NotFoundError",
    "OverloadedError",
    "ParcoError",
    "PermissionDeniedError",
    "ServerError",
    "TooLargeError",
    "error_class",
]
