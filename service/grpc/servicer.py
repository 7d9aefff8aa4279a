"""``ReconstructionServicer``: the ``parco.v1.ReconstructionService`` calls over the same ``Service``
(engine, session store, worker pool, keys, limits, metrics) as the HTTP routes.

Each call does what its HTTP route does, through the same steps: ``parco.service.api`` for what is not
transport (authentication, readiness, session creation, resolutions, frame indices, the model's facts),
``Work`` for admission, the session's queue and lock and the worker pool, and ``Session``'s methods for
the work itself. So a session created over HTTP is usable here and the other way round, and a message
rejected here leaves the session exactly as an HTTP request rejected for the same reason would.

Every call is counted in the request metrics (``route`` the full method name, ``method="GRPC"``,
``status`` the code's name). Errors leave through ``parco.service.grpc.errors.to_status``. A call's
deadline is honoured where its work starts (``Work.deadline``).

``StreamFrames`` opens on a session (the first message), answers it with the session's state, then
takes frames, mesh and SDF-grid requests in order, one at a time: each frame gets an ack, and every
``mesh_every`` accepted frames a mesh follows. A rejected message gets a ``StreamError`` and the stream
goes on; an ended session, a wrong key or a malformed stream end it with their status.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc
import numpy as np

from parco.service import api
from parco.service.engine import Engine, InvalidInputError, Quality, Timings
from parco.service.errors import TYPE_PREFIX, Problem, from_engine, unprocessable
from parco.service.grpc import convert
from parco.service.grpc.errors import reason, retry_after, status_code, to_status
from parco.service.keys import Caller
from parco.service.session import Session
from parco.service.state import Service
from parco.service.work import Work
from parco.service.workers import Lane
from parco.v1 import reconstruction_pb2 as pb
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

log = logging.getLogger("parco.service.grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["ReconstructionService"].full_name
"""``parco.v1.ReconstructionService``."""
AUTH_HINT = "the metadata 'authorization: Bearer KEY'"
POSE_FIELD = "field 'sensor_pose'"
Req = TypeVar("Req")
Resp = TypeVar("Resp")


def _problem(e: Exception) -> Problem:
    return from_engine(e) if isinstance(e, InvalidInputError) else e  # type: ignore[return-value]


def rpc(
    fn: Callable[[ReconstructionServicer, Req, grpc.aio.ServicerContext], Awaitable[Resp]],
) -> Callable[[ReconstructionServicer, Req, grpc.aio.ServicerContext], Awaitable[Resp]]:
    """A unary call: counted in the metrics, its problems (and the engine's input errors) sent as
    statuses, anything unexpected logged and sent as INTERNAL."""
    route = f"/{SERVICE_NAME}/{fn.__name__}"

    @functools.wraps(fn)
    async def call(self: ReconstructionServicer, request: Req, context: grpc.aio.ServicerContext) -> Resp:
        t0, code = time.perf_counter(), grpc.StatusCode.OK
        try:
            return await fn(self, request, context)
        except grpc.aio.AbortError:
            raise
        except asyncio.CancelledError:  # the client cancelled the call, or its deadline passed
            code = grpc.StatusCode.CANCELLED
            raise
        except Exception as e:
            status = failure(e, route)
            code = status.code
            await context.abort_with_status(status)
            raise AssertionError("unreachable") from None  # abort_with_status raises
        finally:
            self.observe(route, code, time.perf_counter() - t0)

    return call


def failure(e: Exception, route: str) -> grpc.Status:
    """The status a call that raised ``e`` ends with: its problem's (the engine's input errors mapped as
    over HTTP), or INTERNAL for anything unexpected, which is logged with its traceback."""
    if isinstance(e, (Problem, InvalidInputError)):
        return to_status(_problem(e))
    log.error("unhandled error in %s", route, exc_info=e)
    return to_status(
        Problem(500, "internal", "Internal Server Error", "unexpected server error; it has been logged")
    )


class ReconstructionServicer(pb_grpc.ReconstructionServiceServicer):
    """The gRPC calls of one ``Service``."""

    def __init__(self, service: Service):
        self.service = service

    # ---- plumbing ------------------------------------------------------------------------------------

    def observe(self, route: str, code: grpc.StatusCode, seconds: float) -> None:
        m = self.service.metrics
        m.requests.inc(route=route, method="GRPC", status=code.name)
        m.request_seconds.observe(seconds, route=route, method="GRPC")

    def caller(self, context: grpc.aio.ServicerContext) -> Caller:
        """The call's API key (None on an open server; 401 UNAUTHENTICATED without a right one)."""
        token = None
        for key, value in context.invocation_metadata() or ():
            if key == "authorization":
                scheme, _, rest = str(value).partition(" ")
                token = rest if scheme.lower() == "bearer" else None
        return api.authenticate(self.service, token, AUTH_HINT)

    def engine(self) -> Engine:
        return api.require_engine(self.service)

    def session(self, session_id: str, caller: Caller) -> Session:
        """The session, if ``caller`` may use it (404 / 410 as over HTTP); the model must be loaded."""
        self.engine()
        return self.service.store.get(need_id(session_id), caller)

    @staticmethod
    def deadline(context: grpc.aio.ServicerContext) -> float | None:
        remaining = context.time_remaining()
        return None if remaining is None else time.monotonic() + remaining

    def work(
        self, context: grpc.aio.ServicerContext, session: Session | None = None, lane: Lane = "answers"
    ) -> Work:
        return Work(self.service, session, self.deadline(context), lane)

    def pose(self, msg: pb.Pose, has: bool) -> np.ndarray | None:
        return api.sensor_pose(convert.pose(msg, has), POSE_FIELD)

    def quality(self, request: Any) -> Quality:
        """A request's test-time ``views`` and ``blend`` (0: the server's), validated before any work."""
        return self.engine().quality(request.views or None, request.blend or None)

    def mesh_request(self, request: pb.GetMeshRequest) -> tuple[int, str, str, Quality]:
        """A mesh request's resolution, format, method and quality, each validated (before any work)."""
        resolution = api.mesh_resolution(self.service.settings, convert.resolution(request.resolution))
        fmt, method = convert.mesh_format(request.format), convert.mesh_method(request.method)
        return resolution, fmt, method, self.quality(request)

    # ---- sessions ------------------------------------------------------------------------------------

    @rpc
    async def CreateSession(self, request: pb.CreateSessionRequest, context: Any) -> pb.SessionInfo:
        caller, engine = self.caller(context), self.engine()
        body = convert.session_create(request)
        session = api.create_session(self.service, engine, caller, body, POSE_FIELD)
        return self.info(session)

    def info(self, session: Session) -> pb.SessionInfo:
        s = self.service
        return convert.session_info(session.info(s.settings.max_lifetime_s, s.model_id))

    @rpc
    async def GetSession(self, request: pb.GetSessionRequest, context: Any) -> pb.SessionInfo:
        return self.info(self.session(request.session_id, self.caller(context)))

    @rpc
    async def DeleteSession(self, request: pb.DeleteSessionRequest, context: Any) -> pb.DeleteSessionResponse:
        caller = self.caller(context)
        self.service.store.delete(need_id(request.session_id), caller)
        return pb.DeleteSessionResponse()

    @rpc
    async def ListSessions(self, request: pb.ListSessionsRequest, context: Any) -> pb.ListSessionsResponse:
        caller = self.caller(context)
        self.engine()
        return convert.session_list(api.list_sessions(self.service, caller))

    # ---- frames and answers --------------------------------------------------------------------------

    async def push(self, request: pb.PushFrameRequest, session: Session, context: Any) -> pb.FrameAck:
        points = convert.points(request.points, self.service.settings.max_points)
        pose = self.pose(request.sensor_pose, request.HasField("sensor_pose"))
        idx = request.frame_idx if request.HasField("frame_idx") else None
        async with self.work(context, session, "frames") as work:
            ack, replayed = await api.push_frame(work, points, idx, pose)
        return convert.frame_ack(ack, replayed)

    @rpc
    async def PushFrame(self, request: pb.PushFrameRequest, context: Any) -> pb.FrameAck:
        session = self.session(request.session_id, self.caller(context))
        return await self.push(request, session, context)

    async def mesh(self, request: pb.GetMeshRequest, session: Session, context: Any) -> pb.Mesh:
        resolution, fmt, method, quality = self.mesh_request(request)
        work = self.work(context, session)
        rec, data, idx = await work.run(Session.mesh, resolution, method, fmt, quality)
        return convert.mesh(rec, data, fmt, work.timings, idx)

    @rpc
    async def GetMesh(self, request: pb.GetMeshRequest, context: Any) -> pb.Mesh:
        return await self.mesh(request, self.session(request.session_id, self.caller(context)), context)

    async def sdf_grid(self, request: pb.GetSdfGridRequest, session: Session, context: Any) -> pb.SdfGrid:
        resolution = api.sdf_resolution(self.service.settings, convert.resolution(request.resolution))
        return await self.work(context, session).run(_grid, resolution, self.quality(request))

    @rpc
    async def GetSdfGrid(self, request: pb.GetSdfGridRequest, context: Any) -> pb.SdfGrid:
        return await self.sdf_grid(request, self.session(request.session_id, self.caller(context)), context)

    @rpc
    async def QuerySdf(self, request: pb.QuerySdfRequest, context: Any) -> pb.SdfValues:
        session = self.session(request.session_id, self.caller(context))
        limit = self.service.settings.max_query_points
        points = convert.points(request.points, limit, "query points")
        return await self.work(context, session).run(_values, points, limit, self.quality(request))

    @rpc
    async def Reconstruct(self, request: pb.ReconstructRequest, context: Any) -> pb.Mesh:
        caller, engine, s = self.caller(context), self.engine(), self.service.settings
        del caller  # authenticated; a stateless call belongs to nobody
        n = len(request.clouds)
        if not 1 <= n <= engine.window:
            raise unprocessable("invalid-window", f"clouds: expected 1..{engine.window} clouds (T), got {n}")
        clouds = [convert.points(c, s.max_points, f"clouds[{i}]") for i, c in enumerate(request.clouds)]
        pose = self.pose(request.sensor_pose, request.HasField("sensor_pose"))
        resolution = api.mesh_resolution(s, convert.resolution(request.resolution))
        fmt, method = convert.mesh_format(request.format), convert.mesh_method(request.method)
        quality = self.quality(request)
        work = self.work(context)
        rec, data = await work.run(
            api.reconstruct,
            engine,
            clouds,
            convert.center(request.center),
            pose,
            resolution,
            method,
            fmt,
            s.max_points,
            quality,
        )
        return convert.mesh(rec, data, fmt, work.timings, None)

    @rpc
    async def GetModel(self, request: pb.GetModelRequest, context: Any) -> pb.ModelInfo:
        self.caller(context)
        info = api.model_info(self.service, self.engine())
        return pb.ModelInfo(
            model_id=info.model_id,
            method=info.method,
            window=info.window,
            points_per_frame=info.points_per_frame,
            code_dim=info.code_dim,
            anchor=info.anchor,
            json=info.model_dump_json(),
        )

    # ---- the stream ----------------------------------------------------------------------------------

    async def StreamFrames(
        self, request_iterator: AsyncIterator[pb.StreamFramesRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamFramesResponse]:
        route = f"/{SERVICE_NAME}/StreamFrames"
        t0, code = time.perf_counter(), grpc.StatusCode.OK
        try:
            caller = self.caller(context)
            first = await anext(aiter(request_iterator), None)
            if first is None or first.WhichOneof("kind") != "open":
                raise unprocessable("invalid-stream", "the first message of a stream must be 'open'")
            opened = first.open
            session = self.session(opened.session_id, caller)
            if opened.mesh_every:  # the periodic meshes' request is checked before the stream opens
                self.mesh_request(opened.mesh)
            yield pb.StreamFramesResponse(opened=self.info(session))
            accepted = 0
            async for message in request_iterator:
                kind = message.WhichOneof("kind")
                try:
                    session = self.session(opened.session_id, caller)  # ended meanwhile: 410 ends the stream
                    if kind == "frame":
                        frame = message.frame
                        if frame.session_id and frame.session_id != opened.session_id:
                            raise unprocessable(
                                "invalid-session-id",
                                f"a frame of session {frame.session_id!r} on the stream of "
                                f"{opened.session_id!r}",
                            )
                        ack = await self.push(frame, session, context)
                        yield pb.StreamFramesResponse(ack=ack)
                        if not ack.replayed:
                            accepted += 1
                            if opened.mesh_every and accepted % opened.mesh_every == 0:
                                mesh = await self.mesh(opened.mesh, session, context)
                                yield pb.StreamFramesResponse(periodic_mesh=mesh)
                    elif kind == "mesh":
                        yield pb.StreamFramesResponse(mesh=await self.mesh(message.mesh, session, context))
                    elif kind == "sdf_grid":
                        grid = await self.sdf_grid(message.sdf_grid, session, context)
                        yield pb.StreamFramesResponse(sdf_grid=grid)
                    else:
                        raise unprocessable(
                            "invalid-stream", f"unexpected {kind or 'empty'} message on an open stream"
                        )
                except (Problem, InvalidInputError) as e:
                    problem = _problem(e)
                    if problem.status in (401, 404, 410):  # nothing more can succeed on this stream
                        raise problem from None
                    yield pb.StreamFramesResponse(error=stream_error(problem, message))
        except grpc.aio.AbortError:
            raise
        except Exception as e:
            status = failure(e, route)
            code = status.code
            await context.abort_with_status(status)
        finally:
            self.observe(route, code, time.perf_counter() - t0)


def need_id(session_id: str) -> str:
    """A request's session id (422 when it is empty: proto3 strings default to "")."""
    if not session_id:
        raise unprocessable("invalid-session-id", "session_id is empty")
    return session_id


def stream_error(problem: Problem, message: pb.StreamFramesRequest) -> pb.StreamError:
    """A rejected stream message's answer (the stream goes on)."""
    err = pb.StreamError(
        code=status_code(problem).value[0],
        message=problem.detail,
        reason=reason(problem.slug),
        http_status=problem.status,
        type=TYPE_PREFIX + problem.slug,
    )
    if message.WhichOneof("kind") == "frame" and message.frame.HasField("frame_idx"):
        err.frame_idx = message.frame.frame_idx
    wait = retry_after(problem)
    if wait is not None:
        err.retry_after_s = wait
    return err


# ---- work on a worker thread (under the session's lock where there is one) -------------------------


def _grid(session: Session, resolution: int, quality: Quality, *, timings: Timings) -> pb.SdfGrid:
    grid, idx, residual = session.sdf_grid(resolution, quality, timings=timings)
    with timings.stage("serialize"):
        return convert.sdf_grid(session.id, grid, idx, residual, resolution)


def _values(
    session: Session, points: np.ndarray, max_points: int, quality: Quality, *, timings: Timings
) -> pb.SdfValues:
    values, idx, residual = session.sdf(points, max_points, quality, timings=timings)
    return convert.sdf_values(session.id, values, idx, residual)


__all__ = ["SERVICE_NAME", "ReconstructionServicer", "stream_error"]
