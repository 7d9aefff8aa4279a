"""Where sessions live: the ``SessionStore`` interface, and ``MemoryStore``, the embedded default that
keeps them in this process (LRU order, idle and lifetime expiry, the ``max_sessions`` cap: the least
recently used idle session is evicted for a new one, and tombstones, so an ended session answers 410
with its reason for a while instead of 404). ``parco.service.redis_store.RedisStore`` keeps them in Redis
instead, shared by every replica. A session, and its tombstone, keep the name of the key that created it:
to any other client key a lookup answers exactly as for an id never known (404). Time comes from an
injectable ``clock`` (seconds since the epoch), so tests drive the in-process expiry.
"""

from __future__ import annotations

import abc
import collections
import contextlib
import threading
import uuid
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING, NamedTuple

from parco.service.engine import FrameStream
from parco.service.errors import Problem, overloaded
from parco.service.keys import Caller, may_use
from parco.service.metrics import Metrics
from parco.service.schemas import SessionSummary
from parco.service.session import DELETED, EVICTED, IDLE, Session, iso
from parco.service.settings import Settings

if TYPE_CHECKING:
    from parco.service.engine import Engine

Clock = Callable[[], float]
StoreFactory = Callable[[Settings, Clock, Metrics], "SessionStore"]
"""How a ``Service`` makes its store: ``open_store``, or e.g. ``functools.partial(RedisStore, url)``."""


class SessionStore(abc.ABC):
    """Sessions by id: create, look up (404 never known or another key's, 410 ended), delete, list,
    expire, and the queue a request waits in before it runs on its session (``use``)."""

    def __init__(self, settings: Settings, clock: Clock, metrics: Metrics):
        self.settings, self.clock, self.metrics = settings, clock, metrics

    @abc.abstractmethod
    def __len__(self) -> int:
        """Live sessions."""

    @abc.abstractmethod
    def create(self, stream: FrameStream, idle_ttl_s: float, owner: str | None = None) -> Session:
        """A new session on an empty ``stream`` (its window length, centre and pose are the session's),
        owned by the key named ``owner``."""

    @abc.abstractmethod
    def get(self, sid: str, caller: Caller = None) -> Session:
        """The live session ``sid``; 404 if never known or ``caller`` may not use it (``may_use``: the
        same answer, so another key's session does not show), 410 with the reason if it ended."""

    @abc.abstractmethod
    def delete(self, sid: str, caller: Caller = None) -> bool:
        """End ``sid`` (reason "deleted"); False if it had already ended (DELETE is idempotent), 404 if
        it was never known or ``caller`` may not use it (then nothing changes)."""

    @abc.abstractmethod
    def sessions(self) -> list[SessionSummary]:
        """Every live session (at most max_sessions), most recently used first."""

    @abc.abstractmethod
    def sweep(self) -> int:
        """End sessions past their idle TTL or lifetime, forget old tombstones; how many ended."""

    @abc.abstractmethod
    def _used(self, s: Session) -> None:
        """Mark a request on ``s`` successful: it counts as activity (LRU order, idle TTL)."""

    def bind(self, engine: Engine, model_id: str) -> None:  # noqa: B027 - a hook, empty by default
        """The loaded engine and its id, for stores that rebuild sessions another process created."""

    def close(self) -> None:  # noqa: B027 - a hook, empty by default
        """Let go of connections (the in-process store has none)."""

    @contextlib.asynccontextmanager
    async def use(self, s: Session) -> AsyncIterator[Session]:
        """Queue on the session (429 past max_pending_per_session); on success mark it used (LRU, TTL)."""
        if s.pending >= self.settings.max_pending_per_session:
            self.metrics.rejected.inc(reason="session_busy")
            raise overloaded(
                429,
                "session-busy",
                f"session {s.id} already has {s.pending} requests pending "
                f"(max_pending_per_session={self.settings.max_pending_per_session})",
                self.settings.retry_after_s,
            )
        s.pending += 1
        try:
            async with s.queue:
                if s.ended is not None:
                    raise gone(s.id, s.ended[0], s.ended[1], self.clock())
                yield s
                self._used(s)
        finally:
            s.pending -= 1

    def expiry_detail(self, sid: str, reason: str, idle_ttl_s: float) -> str:
        """The 410 detail of a session that ended by itself."""
        if reason == IDLE:
            return f"session {sid} expired after {idle_ttl_s:g} s without a request (idle_ttl_s)"
        return f"session {sid} reached the maximum lifetime of {self.settings.max_lifetime_s:g} s"

    def eviction_detail(self, sid: str) -> str:
        return (
            f"session {sid} was evicted to make room for a new session "
            f"(max_sessions={self.settings.max_sessions}, least recently used first)"
        )


class Tomb(NamedTuple):
    """What an ended session leaves behind for its 410s."""

    reason: str
    detail: str
    at: float
    owner: str | None


class MemoryStore(SessionStore):
    """Live sessions of this process in LRU order, with idle / lifetime expiry, a global cap and
    tombstones for 410s. Nothing is serialised: a session is the object the requests work on."""

    def __init__(self, settings: Settings, clock: Clock, metrics: Metrics):
        super().__init__(settings, clock, metrics)
        self._live: collections.OrderedDict[str, Session] = collections.OrderedDict()
        self._tombs: collections.OrderedDict[str, Tomb] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._live)

    def _end(self, s: Session, reason: str, detail: str, now: float) -> None:
        self._live.pop(s.id, None)
        s.ended = (reason, detail)
        self._tombs[s.id] = Tomb(reason, detail, now, s.owner)
        self._tombs.move_to_end(s.id)
        while len(self._tombs) > self.settings.max_tombstones:
            self._tombs.popitem(last=False)
        self.metrics.sessions_ended.inc(reason=reason)

    def sweep(self) -> int:
        now = self.clock()
        ended = 0
        with self._lock:
            for s in list(self._live.values()):
                reason = s.expiry_reason(now, self.settings.max_lifetime_s)
                if reason and s.pending == 0:
                    self._end(s, reason, self.expiry_detail(s.id, reason, s.idle_ttl_s), now)
                    ended += 1
            horizon = now - self.settings.tombstone_ttl_s
            while self._tombs and next(iter(self._tombs.values())).at < horizon:
                self._tombs.popitem(last=False)
        return ended

    def create(self, stream: FrameStream, idle_ttl_s: float, owner: str | None = None) -> Session:
        self.sweep()
        now = self.clock()
        with self._lock:
            while len(self._live) >= self.settings.max_sessions:
                victim = next((s for s in self._live.values() if s.pending == 0), None)
                if victim is None:
                    raise overloaded(
                        503,
                        "session-capacity",
                        f"all {self.settings.max_sessions} sessions "
                        "(max_sessions) are busy; none can be evicted now",
                        self.settings.retry_after_s,
                    )
                self._end(victim, EVICTED, self.eviction_detail(victim.id), now)
            s = Session(uuid.uuid4().hex, stream, idle_ttl_s, now, owner)
            self._live[s.id] = s
        self.metrics.sessions_created.inc()
        return s

    def get(self, sid: str, caller: Caller = None) -> Session:
        self.sweep()
        with self._lock:
            s = self._live.get(sid)
            if s is not None and may_use(caller, s.owner):
                return s
            tomb = self._tombs.get(sid)
        if tomb is not None and may_use(caller, tomb.owner):
            raise gone(sid, tomb.reason, tomb.detail, tomb.at)
        raise unknown(sid)

    def delete(self, sid: str, caller: Caller = None) -> bool:
        with self._lock:
            s = self._live.get(sid)
            if s is not None and may_use(caller, s.owner):
                self._end(s, DELETED, f"session {sid} was deleted", self.clock())
                return True
            tomb = self._tombs.get(sid)
            if tomb is not None and may_use(caller, tomb.owner):
                return False
        raise unknown_to_delete(sid)

    def sessions(self) -> list[SessionSummary]:
        self.sweep()
        with self._lock:
            live = list(reversed(self._live.values()))
        return [s.summary(self.settings.max_lifetime_s) for s in live]

    def _used(self, s: Session) -> None:
        with self._lock:
            s.last_used = max(s.last_used, self.clock())
            if s.id in self._live:
                self._live.move_to_end(s.id)


def gone(sid: str, reason: str, detail: str, at: float) -> Problem:
    return Problem(410, "session-gone", "Session ended", f"{detail} (at {iso(at)})", reason=reason)


def unknown(sid: str) -> Problem:
    return Problem(
        404,
        "unknown-session",
        "Unknown session",
        f"no session {sid!r}; create one with POST /v1/sessions",
    )


def unknown_to_delete(sid: str) -> Problem:
    """The 404 of deleting an id never known (or another key's session)."""
    return Problem(404, "unknown-session", "Unknown session", f"no session {sid!r}")


def open_store(settings: Settings, clock: Clock, metrics: Metrics) -> SessionStore:
    """The store the settings ask for: Redis at ``redis_url`` (shared by every replica that points
    there), else this process's memory."""
    if settings.redis_url is None:
        return MemoryStore(settings, clock, metrics)
    from parco.service.redis_store import RedisStore  # the redis client is the optional extra 'redis'

    return RedisStore(settings.redis_url.get_secret_value(), settings, clock, metrics)


__all__ = [
    "Clock",
    "MemoryStore",
    "SessionStore",
    "StoreFactory",
    "Tomb",
    "gone",
    "open_store",
    "unknown",
    "unknown_to_delete",
]
