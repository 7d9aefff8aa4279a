"""Cooperative cancellation: engine work whose caller has gone stops at its next checkpoint.

The service runs each request's work under ``cancellable(event)`` (``parco.service.work.Work``: the
event is set once its HTTP client closes the connection, or its gRPC call is cancelled); the engine's
long paths call ``check(token)`` between their stages: before each test-time view is encoded and
refined, before a blend is weighed and before a surface is meshed. Work that finds its event set
raises ``WorkCancelledError`` there. What it finished stays where it would have been kept (a window's
refined views, ``FrameStream``), so the session's next request does not do it again, and nothing else
changes: only reads are cancellable (a push is never stopped half way).

The event travels in a context variable of the thread that runs the work; code that hands work to other
threads (the views' pool) reads ``token()`` first and passes it on."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from contextvars import ContextVar

from parco.service.engine.errors import WorkCancelledError

_TOKEN: ContextVar[threading.Event | None] = ContextVar("parco_cancel_token", default=None)


@contextlib.contextmanager
def cancellable(event: threading.Event | None) -> Iterator[None]:
    """Run the block's engine work so that it stops at a checkpoint once ``event`` is set (None: never)."""
    reset = _TOKEN.set(event)
    try:
        yield
    finally:
        _TOKEN.reset(reset)


def token() -> threading.Event | None:
    """The calling thread's cancellation event (None outside ``cancellable``)."""
    return _TOKEN.get()


def check(event: threading.Event | None) -> None:
    """A checkpoint: ``WorkCancelledError`` once ``event`` is set."""
    if event is not None and event.is_set():
        raise WorkCancelledError("the work was withdrawn while it ran: its caller has gone")


__all__ = ["cancellable", "check", "token"]
