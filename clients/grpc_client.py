"""``ParcoGrpcClient``: the Python client over gRPC (``parco.v1``), with ``ParcoClient``'s methods, its
result types (``SessionInfo``, ``FrameAck``, ``MeshInfo`` ...) and its exception tree.

    from parco.clients import ParcoGrpcClient

    with ParcoGrpcClient("127.0.0.1:50051") as client, client.create_session() as session:
        for cloud in clouds:                         # (N, 3) world meters, oldest first
            session.push(cloud)                      # unary PushFrame
        glb = session.mesh(format="glb", resolution=128)

        with session.stream() as stream:             # one bidirectional StreamFrames call
            for f, cloud in enumerate(more_clouds, start=100):
                ack = stream.push(cloud, frame_idx=f)
            glb, info = stream.mesh_with_info()

Clouds travel as packed little-endian float32 bytes. A status becomes the exception an HTTP client
would get for the same problem: the server's ``google.rpc.ErrorInfo`` detail carries the HTTP status
and the problem's type (``APIStatusError.status_code`` and ``.problem`` are filled from it), its
``RetryInfo`` the retry delay (``retry_after``). UNAVAILABLE and DEADLINE_EXCEEDED without such a detail
(no server answered, or the client's deadline passed) are ``APIConnectionError`` / ``APITimeoutError``.
Only idempotent calls are retried, as ``ParcoClient`` does (reads, deletes, a push with an explicit
``frame_idx``, ``query`` and ``reconstruct``), on connection errors and on RESOURCE_EXHAUSTED /
UNAVAILABLE / ABORTED with a retry delay, at most ``max_retries`` times.
"""

from __future__ import annotations

import json
import os
import queue
import random
import time
from collections.abc import Callable, Sequence
from typing import Any

import grpc
import numpy as np
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_status import rpc_status

from parco.clients.client import (
    DEFAULT_MAX_RETRIES,
    DEFAULT_TIMEOUT,
    MAX_RETRY_WAIT,
    Conveniences,
    FrameAck,
    MeshInfo,
    SessionConveniences,
    SessionInfo,
    SessionSummary,
    _points,
    _pose,
)
from parco.clients.exceptions import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    GoneError,
    ParcoError,
    error_class,
)
from parco.v1 import MESH_FORMATS, MESH_METHODS, REFINEMENTS
from parco.v1 import reconstruction_pb2 as pb
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

DEFAULT_TARGET = "127.0.0.1:50051"
MAX_MESSAGE_BYTES = 256 * 2**20
"""Largest message the client sends or takes (a big mesh or SDF grid)."""
METHOD_NAMES = {v: k for k, v in MESH_METHODS.items()}
REFINEMENT_NAMES = {v: k for k, v in REFINEMENTS.items()}
_HTTP_OF_CODE = {
    grpc.StatusCode.INVALID_ARGUMENT: 422,
    grpc.StatusCode.UNAUTHENTICATED: 401,
    grpc.StatusCode.PERMISSION_DENIED: 403,
    grpc.StatusCode.NOT_FOUND: 404,
    grpc.StatusCode.FAILED_PRECONDITION: 409,
    grpc.StatusCode.RESOURCE_EXHAUSTED: 503,
    grpc.StatusCode.ABORTED: 503,
    grpc.StatusCode.UNAVAILABLE: 503,
    grpc.StatusCode.DEADLINE_EXCEEDED: 408,
}
"""The HTTP status of a code, where the server sent no ErrorInfo saying which (e.g. a message too large,
refused by gRPC itself)."""
_RETRIED = (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.ABORTED)


def cloud(points: Any, name: str = "points") -> pb.PointCloud:
    """(N, 3) points as a ``PointCloud``: packed little-endian float32."""
    p = _points(points, name).astype("<f4", copy=False)
    return pb.PointCloud(data=p.tobytes(), shape=list(p.shape))


def pose_msg(pose: Any) -> pb.Pose:
    return pb.Pose(matrix=_pose(pose).ravel().tolist())


def mesh_info(m: pb.Mesh) -> MeshInfo:
    """The facts of a ``Mesh`` message as ``MeshInfo`` (what the HTTP headers give)."""
    r = m.residual if m.HasField("residual") else None
    method = METHOD_NAMES.get(m.method, "")
    return MeshInfo(
        empty=m.empty,
        genus=m.genus,
        components=m.components,
        watertight=m.watertight,
        n_vertices=m.vertices,
        n_faces=m.faces,
        resolution=m.resolution,
        method=method,
        frame_idx=m.frame_idx if m.HasField("frame_idx") else None,
        timings={t.stage: t.ms / 1e3 for t in m.timings},
        residual_median_mm=None if r is None else r.median_mm,
        residual_p90_mm=None if r is None else r.p90_mm,
        fits=None if r is None else r.fits,
        center=list(m.center) or None,
        feedforward_residual_mm=(
            r.feedforward_median_mm if r is not None and r.HasField("feedforward_median_mm") else None
        ),
        refinement=None if r is None else REFINEMENT_NAMES.get(r.refinement),
        view=None if r is None else int(r.view),
        blend=None if r is None or not r.blend else int(r.blend),
        views=None if r is None or not r.views else int(r.views),
        surface_variation=(
            r.surface_variation if r is not None and r.HasField("surface_variation") else None
        ),
        refine_frames=int(r.refine_frames) if r is not None and r.HasField("refine_frames") else None,
        scale=float(r.scale) if r is not None and r.HasField("scale") else None,
        companion=r.companion if r is not None and r.HasField("companion") else None,
    )


def frame_ack(a: pb.FrameAck) -> FrameAck:
    return FrameAck(
        session_id=a.session_id,
        frame_idx=a.frame_idx,
        frames_held=a.frames_held,
        window=a.window,
        frames_seen=a.frames_seen,
        points_received=a.points_received,
        points_inside=a.points_inside,
        replayed=a.replayed,
    )


def session_info(m: pb.SessionInfo) -> SessionInfo:
    return SessionInfo(
        id=m.id,
        window=m.window,
        frames_held=m.frames_held,
        frames_seen=m.frames_seen,
        last_frame_idx=m.last_frame_idx if m.HasField("last_frame_idx") else None,
        frame_indices=list(m.frame_indices),
        center=list(m.center),
        idle_ttl_s=m.idle_ttl_s,
        created_at=m.created_at,
        last_used_at=m.last_used_at,
        expires_at=m.expires_at,
        model_id=m.model_id,
        center_mode=m.center_mode,
        reanchors=m.reanchors,
        sensor_pose=(
            np.reshape(m.sensor_pose.matrix, (4, 4)).tolist() if m.HasField("sensor_pose") else None
        ),
    )


def status_error(code: grpc.StatusCode, message: str, details: Sequence[Any] = ()) -> ParcoError:
    """The client exception of a status and its details (``google.protobuf.Any`` each)."""
    info, wait = None, None
    for d in details:
        if d.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            d.Unpack(info)
        elif d.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            r = error_details_pb2.RetryInfo()
            d.Unpack(r)
            wait = r.retry_delay.seconds + r.retry_delay.nanos / 1e9
    if info is None:
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return APITimeoutError(f"no answer within the deadline: {message}")
        if code == grpc.StatusCode.UNAVAILABLE:
            return APIConnectionError(f"no gRPC server answered: {message}")
        status = _HTTP_OF_CODE.get(code, 500)
        problem: dict[str, Any] = {"status": status, "detail": message, "grpc_code": code.name}
    else:
        meta = dict(info.metadata)
        status = int(meta.get("http_status", _HTTP_OF_CODE.get(code, 500)))
        problem = {"type": meta.get("type", "about:blank"), "status": status, "detail": message}
        problem.update({k: v for k, v in meta.items() if k not in ("type", "http_status")})
        if "last_frame_idx" in problem:
            problem["last_frame_idx"] = int(problem["last_frame_idx"])
        problem["grpc_code"] = code.name
    return error_class(status)(status, message, None, problem, wait)


def stream_error(e: pb.StreamError) -> APIStatusError:
    """The exception of a rejected stream message (what the unary call would have raised)."""
    problem: dict[str, Any] = {"type": e.type, "status": e.http_status, "detail": e.message}
    problem["grpc_code"] = next((c.name for c in grpc.StatusCode if c.value[0] == e.code), "UNKNOWN")
    if e.HasField("frame_idx"):
        problem["frame_idx"] = e.frame_idx
    wait = e.retry_after_s if e.HasField("retry_after_s") else None
    return error_class(e.http_status)(e.http_status, e.message, None, problem, wait)


def rpc_error(e: grpc.RpcError) -> ParcoError:
    """A failed call's exception (with the server's details where it sent them)."""
    status = rpc_status.from_call(e) if isinstance(e, grpc.Call) else None
    details = list(status.details) if status is not None else []
    return status_error(e.code(), e.details() or "", details)  # type: ignore[attr-defined]


class ParcoGrpcClient(Conveniences):
    """A gRPC channel to one ParCo-SDF service.

    ``target`` defaults to ``$PARCO_GRPC_TARGET`` (else 127.0.0.1:50051), ``api_key`` to
    ``$PARCO_API_KEY``; ``timeout`` is every call's deadline in seconds. ``channel`` replaces the
    client's own (a secure channel, say; the client then does not close it).
    """

    def __init__(
        self,
        target: str | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        api_key: str | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        channel: grpc.Channel | None = None,
    ):
        self.target = target or os.environ.get("PARCO_GRPC_TARGET") or DEFAULT_TARGET
        api_key = api_key if api_key is not None else os.environ.get("PARCO_API_KEY")
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {api_key}"),) if api_key else ()
        )
        self._own = channel is None
        self.channel = channel or grpc.insecure_channel(
            self.target,
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        self.stub = pb_grpc.ReconstructionServiceStub(self.channel)
        self._health = health_pb2_grpc.HealthStub(self.channel)
        self._sleep: Callable[[float], None] = time.sleep

    # ---- plumbing ------------------------------------------------------------------------------------

    def _backoff(self, attempt: int) -> float:
        return min(MAX_RETRY_WAIT, 0.25 * 2**attempt) * (0.75 + 0.5 * random.random())

    def call(self, method: str, request: Any, *, idempotent: bool) -> Any:
        """``stub.<method>(request)`` with the key and deadline; idempotent calls are retried on
        connection errors and on the retryable statuses; failures raise the typed exceptions."""
        attempt = 0
        while True:
            try:
                return getattr(self.stub, method)(request, timeout=self.timeout, metadata=self.metadata)
            except grpc.RpcError as e:
                err = rpc_error(e)
                retry = isinstance(err, APIConnectionError) and not isinstance(err, APITimeoutError)
                retry = retry or (e.code() in _RETRIED and getattr(err, "retry_after", None) is not None)
                if not idempotent or not retry or attempt >= self.max_retries:
                    raise err from None
                wait = getattr(err, "retry_after", None)
                self._sleep(min(MAX_RETRY_WAIT, self._backoff(attempt) if wait is None else wait))
                attempt += 1

    def close(self) -> None:
        if self._own:
            self.channel.close()

    def __enter__(self) -> ParcoGrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- API -----------------------------------------------------------------------------------------

    def health(self, service: str = "") -> dict[str, Any]:
        """``grpc.health.v1.Health/Check``: ``{"status": "SERVING" | "NOT_SERVING" | ...}``."""
        try:
            r = self._health.Check(health_pb2.HealthCheckRequest(service=service), timeout=self.timeout)
        except grpc.RpcError as e:
            raise rpc_error(e) from None
        return {"status": health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)}

    def ready(self) -> bool:
        """True when the health service says SERVING (the model is loaded); no retries: a poll."""
        try:
            return self.health()["status"] == "SERVING"
        except ParcoError:
            return False

    def model(self) -> dict[str, Any]:
        """``GetModel``: the loaded model and the service's limits (the HTTP /v1/model document)."""
        return json.loads(self.call("GetModel", pb.GetModelRequest(), idempotent=True).json)

    def create_session(
        self,
        window: int | None = None,
        center: Sequence[float] | None = None,
        idle_ttl_s: float | None = None,
        sensor_pose: Any = None,
    ) -> GrpcSession:
        """``CreateSession`` (not retried: a retry could create a second session)."""
        req = pb.CreateSessionRequest(
            window=window or 0,
            center=[] if center is None else [float(c) for c in center],
            idle_ttl_s=idle_ttl_s or 0.0,
        )
        if sensor_pose is not None:
            req.sensor_pose.CopyFrom(pose_msg(sensor_pose))
        info = self.call("CreateSession", req, idempotent=False)
        return GrpcSession(self, info.id)

    def session(self, session_id: str) -> GrpcSession:
        """A handle on an existing session (no call is made); one made over HTTP works too."""
        return GrpcSession(self, session_id)

    def sessions(self) -> list[SessionSummary]:
        """``ListSessions`` (admin keys: ``PermissionDeniedError`` for a client key)."""
        doc = self.call("ListSessions", pb.ListSessionsRequest(), idempotent=True)
        return [
            SessionSummary(
                id=s.id,
                owner=s.owner or None,
                frames_seen=s.frames_seen,
                created_at=s.created_at,
                last_used_at=s.last_used_at,
                expires_at=s.expires_at,
            )
            for s in doc.sessions
        ]

    def reconstruct_with_info(
        self,
        frames: Sequence[Any],
        *,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        center: Sequence[float] | None = None,
        sensor_pose: Any = None,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        """``Reconstruct``: the newest frame's surface from a whole window of clouds (oldest first);
        ``views`` / ``blend``: the call's test-time quality (None: the server's)."""
        req = pb.ReconstructRequest(
            clouds=[cloud(f, f"frames[{i}]") for i, f in enumerate(frames)],
            format=MESH_FORMATS[format],
            resolution=resolution or 0,
            method=MESH_METHODS[method],
            center=[] if center is None else [float(c) for c in center],
            **quality_fields(views, blend),
        )
        if sensor_pose is not None:
            req.sensor_pose.CopyFrom(pose_msg(sensor_pose))
        m = self.call("Reconstruct", req, idempotent=True)
        return m.data, mesh_info(m)


def quality_fields(views: int | None, blend: int | None) -> dict[str, int]:
    """A call's test-time quality as the request messages' ``views`` / ``blend`` fields (0: the
    server's), as ``quality_params`` gives the HTTP query."""
    return {"views": views or 0, "blend": blend or 0}


def _mesh_request(
    session_id: str,
    format: str,
    resolution: int | None,
    method: str,
    views: int | None = None,
    blend: int | None = None,
) -> pb.GetMeshRequest:
    return pb.GetMeshRequest(
        session_id=session_id,
        format=MESH_FORMATS[format],
        resolution=resolution or 0,
        method=MESH_METHODS[method],
        **quality_fields(views, blend),
    )


def _push_request(
    session_id: str, points: Any, frame_idx: int | None, sensor_pose: Any
) -> pb.PushFrameRequest:
    req = pb.PushFrameRequest(session_id=session_id, points=cloud(points))
    if frame_idx is not None:
        req.frame_idx = int(frame_idx)
    if sensor_pose is not None:
        req.sensor_pose.CopyFrom(pose_msg(sensor_pose))
    return req


class GrpcSession(SessionConveniences):
    """One streaming session over gRPC (``Session``'s methods); a context manager that deletes it."""

    def __init__(self, client: ParcoGrpcClient, session_id: str):
        self.client = client
        self.id = session_id

    def __repr__(self) -> str:
        return f"GrpcSession({self.id!r})"

    def info(self) -> SessionInfo:
        return session_info(
            self.client.call("GetSession", pb.GetSessionRequest(session_id=self.id), idempotent=True)
        )

    def push(self, points: Any, frame_idx: int | None = None, sensor_pose: Any = None) -> FrameAck:
        """``PushFrame``: one (N, 3) cloud (world meters, or the sensor's frame with ``sensor_pose``).
        Retried only with an explicit ``frame_idx``."""
        req = _push_request(self.id, points, frame_idx, sensor_pose)
        return frame_ack(self.client.call("PushFrame", req, idempotent=frame_idx is not None))

    def mesh_with_info(
        self,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        req = _mesh_request(self.id, format, resolution, method, views, blend)
        m = self.client.call("GetMesh", req, idempotent=True)
        return m.data, mesh_info(m)

    def sdf_grid(
        self, resolution: int = 64, *, views: int | None = None, blend: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """(grid (R, R, R) float32 meters indexed [ix, iy, iz], origin (3,) meters, voxel size meters)."""
        req = pb.GetSdfGridRequest(session_id=self.id, resolution=resolution, **quality_fields(views, blend))
        g = self.client.call("GetSdfGrid", req, idempotent=True)
        r = g.resolution
        return np.frombuffer(g.sdf, "<f4").reshape(r, r, r).copy(), np.array(g.origin), g.voxel_size

    def query(self, points: Any, *, views: int | None = None, blend: int | None = None) -> np.ndarray:
        """Signed distances (Q,) float32, meters (negative inside), at (Q, 3) world points."""
        req = pb.QuerySdfRequest(session_id=self.id, points=cloud(points), **quality_fields(views, blend))
        v = self.client.call("QuerySdf", req, idempotent=True)
        return np.frombuffer(v.sdf, "<f4").copy()

    def stream(
        self,
        mesh_every: int = 0,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> FrameStream:
        """A bidirectional ``StreamFrames`` call on this session (a context manager); with ``mesh_every``
        the server sends a mesh after every that many accepted frames (``FrameStream.meshes``), at the
        test-time quality ``views`` / ``blend`` (None: the server's)."""
        return FrameStream(self, mesh_every, _mesh_request(self.id, format, resolution, method, views, blend))

    def close(self) -> None:
        """``DeleteSession`` (idempotent; a session that already ended is fine)."""
        try:
            self.client.call("DeleteSession", pb.DeleteSessionRequest(session_id=self.id), idempotent=True)
        except GoneError:
            pass


_END = object()


class FrameStream:
    """One ``StreamFrames`` call used in lockstep: each ``push`` sends a frame and returns its ack, each
    ``mesh_with_info`` / ``sdf_grid`` asks and returns the answer. A rejected message raises the same
    exception as the unary call would, and the stream stays open; an ended session closes it."""

    def __init__(self, session: GrpcSession, mesh_every: int, mesh: pb.GetMeshRequest):
        self.session = session
        self.meshes: list[tuple[bytes, MeshInfo]] = []
        """Meshes the server sent unasked (every ``mesh_every`` frames), oldest first."""
        self._requests: queue.Queue[Any] = queue.Queue()
        self._requests.put(
            pb.StreamFramesRequest(
                open=pb.StreamOpen(session_id=session.id, mesh_every=mesh_every, mesh=mesh)
            )
        )
        client = session.client
        self._call = client.stub.StreamFrames(iter(self._requests.get, _END), metadata=client.metadata)
        self.opened = session_info(self._expect("opened"))
        """The session's state when the stream began."""

    def _next(self) -> pb.StreamFramesResponse:
        try:
            return next(self._call)
        except StopIteration:
            raise APIConnectionError("the server ended the stream") from None
        except grpc.RpcError as e:
            raise rpc_error(e) from None

    def _expect(self, kind: str) -> Any:
        """Read answers until one of ``kind``; unasked meshes are kept, a ``StreamError`` raises."""
        while True:
            r = self._next()
            got = r.WhichOneof("kind")
            if got == kind:
                return getattr(r, kind)
            if got == "periodic_mesh":
                self.meshes.append((r.periodic_mesh.data, mesh_info(r.periodic_mesh)))
            elif got == "error":
                raise stream_error(r.error)

    def push(self, points: Any, frame_idx: int | None = None, sensor_pose: Any = None) -> FrameAck:
        self._requests.put(pb.StreamFramesRequest(frame=_push_request("", points, frame_idx, sensor_pose)))
        return frame_ack(self._expect("ack"))

    def mesh_with_info(
        self,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        req = _mesh_request("", format, resolution, method, views, blend)
        self._requests.put(pb.StreamFramesRequest(mesh=req))
        m = self._expect("mesh")
        return m.data, mesh_info(m)

    def close(self) -> None:
        """End the stream (the session stays)."""
        self._requests.put(_END)
        try:
            for r in self._call:  # drain what the server still sends
                if r.WhichOneof("kind") == "periodic_mesh":
                    self.meshes.append((r.periodic_mesh.data, mesh_info(r.periodic_mesh)))
        except grpc.RpcError:
            pass

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "DEFAULT_TARGET",
    "FrameStream",
    "GrpcSession",
    "ParcoGrpcClient",
    "rpc_error",
    "status_error",
    "stream_error",
]
