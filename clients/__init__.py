"""The thin Python client of the ParCo-SDF inference service (``ParcoClient``) and its CLI
(``parco-client``). Depends on httpx and numpy only (trimesh for ``as_trimesh=True``)."""

import importlib.metadata

try:
    __version__ = importlib.metadata.version("parco-sdf")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a bare checkout
    __version__ = "0.0.0"

from clients.client import FrameAck, MeshInfo, ParcoClient, Session, SessionInfo
from clients.exceptions import (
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
    ServerError,
    TooLargeError,
)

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
    "ServerError",
    "Session",
    "SessionInfo",
    "TooLargeError",
    "__version__",
]
