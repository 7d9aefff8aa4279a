"""The thin Python client of the ParCo-SDF inference service: ``ParcoClient`` over HTTP,
``ParcoGrpcClient`` over gRPC (the same methods, results and exceptions), and the CLI
(``parco-client``). Depends on httpx, grpcio and numpy (trimesh for ``as_trimesh=True``)."""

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
from parco.clients.grpc_client import GrpcSession, ParcoGrpcClient
from parco.core.recording import read_recording, write_recording

__all__ = [
    "APIConnectionError",
    "APIStatusError",
    "APITimeoutError",
    "AuthenticationError",
    "ConflictError",
    "FrameAck",
    "GoneError",
    "GrpcSession",
    "InvalidRequestError",
    "MeshInfo",
    "NotFoundError",
    "OverloadedError",
    "ParcoClient",
    "ParcoError",
    "ParcoGrpcClient",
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
