"""``Work``: the one way a route runs work. A route gets one per request from a dependency
(``parco.service.routes.deps``) and calls it instead of doing its own plumbing::

    rec, data, idx = await work.run(Session.mesh, resolution, method, format)

``run`` admits the request to its worker lane (``frames`` for pushes, ``answers`` for the rest; 503
past the lane's limit, ``parco.service.workers``), queues it on its session (429 past
``max_pending_per_session``, 410 if the session ended meanwhile; a success marks the session used),
runs ``fn(session, *args, timings=...)`` on a worker thread under the session's lock (``fn(*args,
timings=...)`` for work without a session), and maps the engine's typed input errors to problems
(``parco.service.errors.from_engine``). A route with a body reads it first, unadmitted (its pace is the
client's, bounded by the body deadline of ``parco.service.app.RequestContext``), and is admitted when
the whole body is handed to a worker to parse; the admission lasts until the block ends::

    async with work:
        body = await work.parse(read_points, request, limit, max_body_bytes)
        ack, replayed = await work.run(Session.push, body.points, ...)

So slow uploads hold no admission slot: ``max_in_flight`` counts requests whose bodies are in.
Every stage lands in ``work.timings``, the request's one timing record (``Server-Timing``, the stage
metrics).

A ``deadline`` (``time.monotonic()``; gRPC calls carry one) is honoured where work starts: work whose
deadline has passed by the time it is admitted or reaches its worker is not started (408
``deadline-exceeded``, gRPC DEADLINE_EXCEEDED), so the session is left as it was. Work already running
when the deadline passes runs to its end: a push may then have landed, and a retry with the same
``frame_idx`` replays its answer.

Work whose client has gone is not started either. An HTTP request passes ``disconnected`` (its
``Request.is_disconnected``): from admission until the work reaches its worker, the connection is
checked every ``DISCONNECT_POLL_S``, and work whose client closed it meanwhile (a client that timed out
waiting behind its session's earlier requests) is dropped before it starts (``ClientDisconnect``: no
answer, 499 in the access log and the metrics), so it holds neither a worker nor its session's turn.
Without that, one abandoned mesh delays every later request of its session by a mesh's time. (gRPC
needs no poll: a cancelled call's handler is cancelled, and work not yet on a worker with it.)

Work that is already running when its client goes (or its gRPC call is cancelled) stops at its next
checkpoint (``parco.service.engine.cancel``: between a window's test-time views, before its blend and
before its mesh), with the same answer (499, or the cancelled call); what it finished, a window's
refined views, is kept for the session's next request. Only reads stop early: a push runs to its end.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

from starlette.requests import ClientDisconnect

from parco.service.engine import Engine, InvalidInputError, WorkCancelledError
from parco.service.engine.cancel import cancellable
from parco.service.errors import Problem, from_engine
from parco.service.session import Session
from parco.service.settings import Settings
from parco.service.state import Service
from parco.service.workers import Lane

T = TypeVar("T")

DISCONNECT_POLL_S = 0.1
"""How often (s) a waiting HTTP request's connection is checked."""


class Work:
    """One request's way through admission, its session's queue and lock, and the worker pool."""

    def __init__(
        self,
        service: Service,
        session: Session | None = None,
        deadline: float | None = None,
        lane: Lane = "answers",
        disconnected: Callable[[], Awaitable[bool]] | None = None,
    ):
        self.service = service
        self.session = session
        """The session the work runs on (None: stateless work, e.g. ``/v1/reconstruct``)."""
        self.lane: Lane = lane
        """The worker lane it is admitted to and runs on: "frames" for pushes, "answers" for the rest
        (``parco.service.workers``)."""
        self.deadline = deadline
        """``time.monotonic()`` after which work not yet started is refused (None: no deadline)."""
        self.timings = service.timings()
        """The request's timing record."""
        self.disconnected = disconnected
        """Whether the client has closed the connection (HTTP; None: not watched)."""
        self._gone = threading.Event()  # set by the watch; read where the work starts, on its worker
        self._admission: contextlib.AsyncExitStack | None = None
        self._admitted = False

    @property
    def settings(self) -> Settings:
        return self.service.settings

    @property
    def engine(self) -> Engine:
        """The loaded engine (the dependency that made this ``Work`` answered 503 before it was)."""
        assert self.service.engine is not None
        return self.service.engine

    async def __aenter__(self) -> Work:
        """Open the request's admission scope: admitted by the first ``run`` (or a parse handed to a
        worker), held until the block ends."""
        self._admission = contextlib.AsyncExitStack()
        self._admitted = False
        return self

    async def __aexit__(self, *exc: object) -> None:
        stack, self._admission = self._admission, None
        if stack is not None:
            await stack.aclose()

    def _check_deadline(self) -> None:
        """Nothing started for a client that has gone (``ClientDisconnect``); 408 ``deadline-exceeded``
        once the work's deadline has passed (nothing has been done)."""
        if self._gone.is_set():
            raise ClientDisconnect()
        if self.deadline is not None and time.monotonic() >= self.deadline:
            raise Problem(
                408,
                "deadline-exceeded",
                "Deadline exceeded",
                "the call's deadline passed before its work started; nothing was done",
            )

    async def _admit(self) -> None:
        """Take one of the lane's slots for the rest of the block (503 when none is free)."""
        assert self._admission is not None
        self._check_deadline()
        if not self._admitted:
            await self._admission.enter_async_context(self.service.pool.admit(self.lane))
            self._admitted = True

    async def parse(self, read: Callable[..., Awaitable[T]], *args: Any, **kwargs: Any) -> T:
        """``await read(*args, run=..., **kwargs)``: the body read on the event loop, unadmitted, then
        parsed on a worker once admitted (``run`` admits; stage ``parse``, kept out of
        ``Server-Timing``); inside ``async with work``."""
        assert self._admission is not None, "parse a body inside 'async with work'"
        with self.timings.stage("parse", in_header=False):
            return await read(*args, run=self._parse_on_worker, **kwargs)

    async def _parse_on_worker(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        await self._admit()  # the body is in: from here on the request holds a slot
        return await self.service.pool.run(fn, *args, lane=self.lane, **kwargs)

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn([session,] *args, timings=self.timings)`` admitted, queued on the session, under its lock,
        on a worker thread; the engine's input errors come back as problems."""
        if self._admission is None:
            async with self:
                return await self.run(fn, *args)
        await self._admit()
        async with self._watching():
            if self.session is None:
                return await self._on_worker(fn, *args)
            async with self.service.store.use(self.session):
                return await self._on_worker(self._locked, fn, *args)

    @contextlib.asynccontextmanager
    async def _watching(self) -> AsyncIterator[None]:
        """While the block runs (the wait for the session and for a worker), poll ``disconnected`` and set
        ``_gone`` once the client has closed the connection. Only after the body is in: Starlette's
        check reads (and drops) a message, which must not be a body chunk."""
        if self.disconnected is None:
            yield
            return
        check = self.disconnected

        async def watch() -> None:
            while not await check():
                await asyncio.sleep(DISCONNECT_POLL_S)
            self._gone.set()

        task = asyncio.create_task(watch())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def _locked(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        assert self.session is not None
        with self.session.mutex:
            return fn(self.session, *args, **kwargs)

    def _in_time(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` unless the deadline passed while the work waited (worker thread),
        stopped at the engine's next checkpoint once the client has gone."""
        self._check_deadline()
        with cancellable(self._gone):
            return fn(*args, **kwargs)

    async def _on_worker(self, fn: Callable[..., T], *args: Any) -> T:
        try:
            return await self.service.pool.run(self._in_time, fn, *args, lane=self.lane, timings=self.timings)
        except InvalidInputError as e:
            raise from_engine(e) from None
        except WorkCancelledError:
            raise ClientDisconnect() from None  # nobody to answer: 499
        except asyncio.CancelledError:  # the caller was cancelled (a gRPC call): stop its work too
            self._gone.set()
            raise


__all__ = ["Work"]
