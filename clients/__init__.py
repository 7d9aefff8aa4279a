"""The thin Python client of the ParCo-SDF inference service (``ParcoClient``) and its CLI
(``parco-client``). Depends on httpx and numpy only (trimesh for ``as_trimesh=True``)."""

from parco import __version__
from parco.clients.client import FrameAck, MeshInfo, ParcoClient, Session, SessionInfo, SessionSummary
from parco.clients.exceptions import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    AuthenticationError,
    ConflictError,
    GoneError,
    InvalidRequestError,
    NotFoundError,
    OverloadedError,
    ParcoError,
    PermissionDeniedError,
    ServerError,
    TooLargeError,
)
from parco.core.recording import read_recording, write_recording

__all__ = [
    "APIConnectionError",
    "APIStatusError",
    "APITimeoutError",
    "AuthenticationError",
    "ConflictError",
    "FrameAck",
    "GoneError",
    "InvalidRequestError",
    "MeshInfo",
    "NotFoundError",
    "OverloadedError",
    "ParcoClient",
    "ParcoError",
    "PermissionDeniedError",
    "ServerError",
    "Session",
    "SessionInfo",
    "SessionSummary",
    "TooLargeError",
    "__version__",
    "read_recording",
    "write_recording",
]
