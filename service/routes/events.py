"""``/v1/sessions/{id}/events``: a server-sent event stream (``text/event-stream``) that announces each
new frame of a session and its end, so a live view (``/viewer``) knows when to fetch the mesh again.

The stream opens with the session's newest frame, if it has one (unless the client's
``Last-Event-ID`` says it saw it), then sends::

    id: 7                           the session's frames_seen (its window's version)
    event: frame
    data: {"frame_idx": 41, "frames_seen": 7, "frames_held": 4}

for each newer frame (frames that arrive within one poll are announced once, as the newest), an SSE
comment (``: keep-alive``) every ``HEARTBEAT_S`` seconds so that proxies keep the connection, and, when
the session ends, ``event: ended`` with ``{"status": 410, "reason": "deleted", "detail": ...}`` (the
reason of the 410 problem every other route then answers), after which the stream closes. An unknown
session is an ordinary 404 problem, and an ended one a 410, before the stream starts.

New frames are found by looking the session up in the store every ``POLL_S`` seconds on the event loop
(``SessionStore.get``: the in-process store reads its own sessions; the Redis store reads the stored
version and refreshes the session's snapshot from it, so frames pushed to other replicas show too).
A look-up is not a use: a watched session still expires when nothing else uses it.

Streams are bounded apart from compute: at most ``max_event_streams`` per process (503 + Retry-After
past it), and they hold no ``max_in_flight`` admission slot. One ends when its client disconnects and
when the server shuts down: uvicorn waits on shutdown for every response to finish and tells a
streaming one nothing, so ``EventStreams`` hooks ``uvicorn.Server.shutdown`` to end the streams of the
app that server serves first (``end_streams_on_shutdown``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import weakref
from collections.abc import AsyncIterator, Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import JSONResponse, StreamingResponse

from parco.service.errors import Problem, problem_response, problem_responses
from parco.service.keys import Caller
from parco.service.routes.deps import CallerDep, Route, ServiceDep, SessionDep, require_api_key
from parco.service.state import Service

router = APIRouter(
    prefix="/v1/sessions", tags=["events"], dependencies=[Depends(require_api_key)], route_class=Route
)

EVENT_STREAM = "text/event-stream"
POLL_S = 0.2
"""Seconds between looks at the session."""
HEARTBEAT_S = 15.0
"""Seconds of silence after which the stream sends a comment line."""
RETRY_MS = 2000
"""The reconnection delay the stream suggests to EventSource clients."""


class EventStreams:
    """The open event streams of one app: at most ``limit`` at once, and the way to end them all."""

    def __init__(self, limit: int):
        self.limit = limit
        self._open: dict[asyncio.Event, asyncio.AbstractEventLoop] = {}
        """Each open stream's stop signal, and the loop it runs on."""
        self._lock = threading.Lock()
        _REGISTRIES.add(self)
        end_streams_on_shutdown()

    def __len__(self) -> int:
        return len(self._open)

    @contextlib.contextmanager
    def slot(self) -> Iterator[asyncio.Event | None]:
        """A stream's stop signal for the block, or None when ``limit`` streams are open already."""
        stop = asyncio.Event()
        with self._lock:
            if len(self._open) >= self.limit:
                stop = None
            else:
                self._open[stop] = asyncio.get_running_loop()
        try:
            yield stop
        finally:
            if stop is not None:
                with self._lock:
                    self._open.pop(stop, None)

    def end_all(self) -> None:
        """Tell every open stream to end (from any thread)."""
        with self._lock:
            streams = list(self._open.items())
        for stop, loop in streams:
            with contextlib.suppress(RuntimeError):  # its loop is closed: that stream is gone already
                loop.call_soon_threadsafe(stop.set)


_REGISTRIES: weakref.WeakSet[EventStreams] = weakref.WeakSet()
"""Every app's ``EventStreams`` in this process (for a server whose app cannot be told)."""


def streams_of(request: Request, service: Service) -> EventStreams:
    """The app's ``EventStreams``, made on first use."""
    state = request.app.state
    streams = getattr(state, "event_streams", None)
    if streams is None:
        streams = state.event_streams = EventStreams(service.settings.max_event_streams)
    return streams


def _served_streams(server: Any) -> list[EventStreams]:
    """The ``EventStreams`` of the app a uvicorn server serves (through its middleware, each of which
    keeps the next as ``.app``), or every app's when that is not known."""
    app = getattr(server.config, "loaded_app", None) or server.config.app
    for _ in range(32):
        streams = getattr(getattr(app, "state", None), "event_streams", None)
        if isinstance(streams, EventStreams):
            return [streams]
        app = getattr(app, "app", None)
        if app is None:
            break
    return list(_REGISTRIES)


def end_streams_on_shutdown() -> None:
    """Make a uvicorn server that shuts down end its app's event streams first (once per process).

    uvicorn's shutdown waits for every open response to complete, and its h11 protocol answers a
    streaming response's ``receive`` with ``http.disconnect`` only once the response is complete, so an
    endless stream would hold the shutdown (forever, without ``timeout_graceful_shutdown``)."""
    try:
        import uvicorn
    except ImportError:  # pragma: no cover - served by another server: nothing to hook
        return
    original = uvicorn.Server.shutdown
    if getattr(original, "ends_event_streams", False):
        return

    async def shutdown(self: uvicorn.Server, sockets: Any = None) -> None:
        for streams in _served_streams(self):
            streams.end_all()
        await original(self, sockets=sockets)

    shutdown.ends_event_streams = True  # type: ignore[attr-defined]
    uvicorn.Server.shutdown = shutdown  # type: ignore[method-assign]


def sse(event: str | None = None, data: Any = None, id: int | None = None, retry: int | None = None) -> bytes:
    """One server-sent event (``data`` as JSON on one line)."""
    lines = []
    if retry is not None:
        lines.append(f"retry: {retry}")
    if id is not None:
        lines.append(f"id: {id}")
    if event is not None:
        lines.append(f"event: {event}")
    if data is not None:
        lines.append("data: " + json.dumps(data, separators=(",", ":")))
    return ("\n".join(lines) + "\n\n").encode()


HEARTBEAT = b": keep-alive\n\n"


class SessionEvents(StreamingResponse):
    """The event stream of one session: an ASGI response that takes a slot of ``EventStreams`` (or
    answers the 503 problem), then announces frames until the session ends, the client disconnects or
    the server shuts down."""

    media_type = EVENT_STREAM

    def __init__(
        self, request: Request, service: Service, sid: str, caller: Caller, last_event_id: int | None
    ):
        super().__init__(
            (),
            media_type=EVENT_STREAM,
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )
        self.request, self.service, self.sid, self.caller = request, service, sid, caller
        self.seen = -1 if last_event_id is None else last_event_id
        """frames_seen of the newest frame announced (or the client's Last-Event-ID)."""
        self.streams = streams_of(request, service)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        with self.streams.slot() as stop:
            if stop is None:
                await self.busy()(scope, receive, send)
                return
            watcher = asyncio.create_task(self.until_disconnect(receive, stop))
            try:
                await send({"type": "http.response.start", "status": 200, "headers": self.raw_headers})
                async for chunk in self.events(stop):
                    await send({"type": "http.response.body", "body": chunk, "more_body": True})
                await send({"type": "http.response.body", "body": b"", "more_body": False})
            finally:
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await watcher

    def busy(self) -> JSONResponse:
        """The 503 problem of one stream too many."""
        s = self.service.settings
        self.service.metrics.rejected.inc(reason="event_streams")
        detail = (
            f"{len(self.streams)} event streams are open (max_event_streams={s.max_event_streams}); "
            "retry shortly"
        )
        return problem_response(
            self.request,
            503,
            "event-streams-busy",
            "Server busy",
            detail,
            headers={"Retry-After": str(int(s.retry_after_s))},
        )

    @staticmethod
    async def until_disconnect(receive: Any, stop: asyncio.Event) -> None:
        """Read the request's messages until the client disconnects, then ``stop``."""
        while (await receive())["type"] != "http.disconnect":
            pass
        stop.set()

    async def events(self, stop: asyncio.Event) -> AsyncIterator[bytes]:
        """The stream's bytes: each new frame, heartbeats, and the end of the session."""
        loop = asyncio.get_running_loop()
        yield sse(retry=RETRY_MS)
        quiet_until = loop.time() + HEARTBEAT_S
        while not stop.is_set():
            try:
                snap = self.service.store.get(self.sid, self.caller).snapshot
            except Problem as p:
                if p.status != 503:  # 503: the shared store did not answer; look again
                    reason = p.extensions.get("reason")
                    yield sse("ended", {"status": p.status, "reason": reason, "detail": p.detail})
                    return
            else:
                if snap.frames_seen > self.seen and snap.last_frame_idx is not None:
                    self.seen = snap.frames_seen
                    frame = {
                        "frame_idx": snap.last_frame_idx,
                        "frames_seen": snap.frames_seen,
                        "frames_held": len(snap.held),
                    }
                    yield sse("frame", frame, id=snap.frames_seen)
                    quiet_until = loop.time() + HEARTBEAT_S
            if loop.time() >= quiet_until:
                yield HEARTBEAT
                quiet_until = loop.time() + HEARTBEAT_S
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(POLL_S):
                    await stop.wait()


def last_event_id(
    value: Annotated[
        str | None,
        Header(
            alias="Last-Event-ID",
            description="frames_seen of the last frame event received (EventSource sends it when it "
            "reconnects): that frame is not announced again.",
        ),
    ] = None,
) -> int | None:
    """The ``Last-Event-ID`` header as a number (anything else: none)."""
    try:
        return None if value is None else int(value)
    except ValueError:
        return None


@router.get(
    "/{session_id}/events",
    status_code=200,
    response_class=SessionEvents,
    responses={
        200: {
            "description": "Server-sent events: 'frame' (data: frame_idx, frames_seen, frames_held) for "
            "the newest frame on connect and each newer one, ': keep-alive' comments every 15 s, and "
            "'ended' (data: status, reason, detail) when the session ends; then the stream closes.",
            "content": {EVENT_STREAM: {"schema": {"type": "string"}}},
        },
        **problem_responses(401, 404, 410, 503),
    },
)
async def get_events(
    request: Request,
    service: ServiceDep,
    caller: CallerDep,
    session: SessionDep,
    seen: Annotated[int | None, Depends(last_event_id)],
) -> SessionEvents:
    """A server-sent event stream announcing each new frame of the session, and its end."""
    return SessionEvents(request, service, session.id, caller, seen)


__all__ = [
    "EVENT_STREAM",
    "HEARTBEAT_S",
    "POLL_S",
    "EventStreams",
    "SessionEvents",
    "end_streams_on_shutdown",
    "router",
    "sse",
    "streams_of",
]
