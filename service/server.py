"""The HTTP server ``parco serve`` runs: uvicorn's options from ``Settings``, and uvicorn's h11 protocol
with the deadlines it lacks.

uvicorn closes a connection idle *between* requests (``timeout_keep_alive``), but sets no deadline on a
fresh connection that never sends a request, none on a request's head, and none on the rest of a body it
discards after an early answer: a client sending a header byte a second, or a body it never finishes,
held its connection forever. ``GuardedH11Protocol`` adds them:

- a fresh connection that sends nothing for ``keep_alive_timeout_s`` is closed, as an idle one is;
- a request line and headers must be complete within ``header_timeout_s`` of the connection opening (or
  of the previous response): otherwise a 408 problem (if part of a request came) and the connection
  closes;
- after an answer sent before its request's body ended (an early 401 / 404 / 413), the rest of the body
  is read and discarded for at most ``body_timeout_s`` plus its size over ``body_min_rate``, and at most
  ``max_drain_bytes``: then the connection closes.

Malformed requests (h11's 400s: bad framing, a head over ``max_header_bytes``) are answered as problem
details too. The deadline of a body the app reads is the app's (``parco.service.app.RequestContext``),
and so is the access log: uvicorn's own (``uvicorn.access``, the raw path with its session ids, at info)
is off, whatever handlers that logger has.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from parco.service.errors import PROBLEM_JSON, TYPE_PREFIX
from parco.service.settings import Settings

log = logging.getLogger("parco.service")


def problem_bytes(status: int, slug: str, title: str, detail: str) -> bytes:
    """A problem+json body for an answer written by the server, outside any request's handling."""
    doc = {"type": TYPE_PREFIX + slug, "title": title, "status": status, "detail": detail, "instance": ""}
    return json.dumps(doc).encode()


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline, an idle deadline on fresh connections and a bounded
    discard of unread bodies (``uvicorn_options`` makes a subclass with the settings' values)."""

    header_timeout_s: float = 4.0
    body_timeout_s: float = 4.0
    body_min_rate: int = 256 * 1024
    max_drain_bytes: int = 256 * 2**20

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.access_log = False  # uvicorn turns it on per connection if its logger has a handler
        self._guard: asyncio.TimerHandle | None = None
        self._phase = "head"
        """head: waiting for a request's line and headers; request: the app has it; drain: discarding
        the rest of a body after its answer."""
        self._head_bytes = 0
        self._drained = 0
        self._drain_deadline = 0.0

    # ---- the phases of a connection
    def _await_head(self) -> None:
        """Wait for the next request: the header deadline, and the idle one if nothing comes."""
        self._phase, self._head_bytes = "head", 0
        self._arm(self.loop.time() + self.header_timeout_s, self._head_timed_out)
        if self.timeout_keep_alive_task is None:
            self.timeout_keep_alive_task = self.loop.call_later(
                self.timeout_keep_alive, self.timeout_keep_alive_handler
            )

    def _start_drain(self) -> None:
        self._phase, self._drained = "drain", 0
        self._drain_deadline = self.loop.time() + self.body_timeout_s
        self._arm(self._drain_deadline, self._drain_timed_out)

    def _follow(self, n: int) -> None:
        """After ``n`` bytes were handled (or a response completed): which phase the connection is in."""
        if self.transport.is_closing():
            self._disarm()
            return
        theirs, ours = self.conn.their_state, self.conn.our_state
        if theirs is h11.IDLE and ours is h11.IDLE:
            if self._phase != "head":  # a new cycle began
                self._await_head()
            self._head_bytes += n
        elif theirs is h11.SEND_BODY and ours in (h11.DONE, h11.MUST_CLOSE):
            if self._phase != "drain":
                self._start_drain()
                return
            self._drained += n
            if self._drained > self.max_drain_bytes:
                self._close("the unread rest of a body is over max_drain_bytes")
                return
            self._drain_deadline += n / self.body_min_rate
            self._arm(self._drain_deadline, self._drain_timed_out)
        elif self._phase != "request":
            self._phase = "request"
            self._disarm()

    # ---- uvicorn's hooks
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._await_head()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._follow(len(data))

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow(0)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def send_400_response(self, msg: str) -> None:
        """h11 refused the request (its line, headers, size or framing): a problem, then close."""
        body = problem_bytes(
            400,
            "malformed-request",
            "Malformed request",
            "the request is not valid HTTP/1.1 (request line, headers, their size at most "
            f"{self.config.h11_max_incomplete_event_size} bytes, or the chunked framing)",
        )
        headers = [
            (b"content-type", PROBLEM_JSON.encode()),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        try:
            for event in (
                h11.Response(status_code=400, headers=headers),
                h11.Data(data=body),
                h11.EndOfMessage(),
            ):
                self.transport.write(self.conn.send(event))
        except h11.LocalProtocolError:  # mid-response: nothing more can be said on this connection
            pass
        self.transport.close()

    # ---- the deadlines
    def _arm(self, when: float, fn: Any) -> None:
        self._disarm()
        self._guard = self.loop.call_at(when, fn)

    def _disarm(self) -> None:
        if self._guard is not None:
            self._guard.cancel()
            self._guard = None

    def _close(self, why: str) -> None:
        log.info("closing the connection of %s: %s", self.client, why)
        if not self.transport.is_closing():
            self.transport.close()

    def _head_timed_out(self) -> None:
        self._guard = None
        if self._head_bytes and not self.transport.is_closing():  # part of a request came: say why
            body = problem_bytes(
                408,
                "header-timeout",
                "Request Timeout",
                f"the request line and headers did not arrive within {self.header_timeout_s:g} s",
            )
            self.transport.write(
                b"HTTP/1.1 408 Request Timeout\r\ncontent-type: " + PROBLEM_JSON.encode() + b"\r\n"
                b"content-length: " + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n" + body
            )
        self._close(f"no complete request head within {self.header_timeout_s:g} s")

    def _drain_timed_out(self) -> None:
        self._guard = None
        self._close("the unread rest of a body did not arrive in time")


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """``uvicorn.run`` / ``uvicorn.Config`` keyword arguments of a server on ``settings``."""
    protocol = type(
        "ParcoH11Protocol",
        (GuardedH11Protocol,),
        {
            "header_timeout_s": settings.header_timeout_s,
            "body_timeout_s": settings.body_timeout_s,
            "body_min_rate": settings.body_min_rate,
            "max_drain_bytes": settings.max_drain_bytes,
        },
    )
    return {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "http": protocol,
        "timeout_keep_alive": settings.keep_alive_timeout_s,
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "timeout_graceful_shutdown": 10,
        "access_log": False,  # the app logs each request, by route template (parco.service.access)
    }


class BackgroundServer:
    """uvicorn serving ``app`` in a thread of this process (``parco demo``, the tests): a context
    manager that returns once the app has started (its lifespan ran) and stops it on exit. The socket
    is bound here, so ``port`` 0 picks a free port and ``url`` names it; ``config`` goes to
    ``uvicorn.Config`` (``uvicorn_options(settings)`` serves the way ``parco serve`` does)."""

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0, **config: Any):
        import socket
        import threading

        import uvicorn

        self.app = app
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        bound_host, bound_port = self.sock.getsockname()[:2]
        self.url = f"http://{bound_host}:{bound_port}"
        self.server = uvicorn.Server(uvicorn.Config(app, **{"lifespan": "on", **config}))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> BackgroundServer:
        import time

        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(15)
        try:
            self.sock.close()
        except OSError:
            pass


__all__ = ["BackgroundServer", "GuardedH11Protocol", "problem_bytes", "uvicorn_options"]
