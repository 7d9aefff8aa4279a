"""Session state and scheduling: the store of live sessions (TTLs, LRU cap, tombstones), the bounded
worker pool, and ``Service``, the one object a request reaches everything through.

A session is a ``FrameStream`` (the encoded codes of its last T frames) plus the bookkeeping that makes
pushes ordered and idempotent. Work on one session is serialised twice: an ``asyncio.Lock`` queues its
requests on the event loop without holding a worker thread, and a ``threading.Lock`` inside the worker
keeps the state consistent even if an awaiting request is cancelled. Different sessions run at once on
``workers`` threads (numpy and onnxruntime release the GIL). Admission is bounded: past
``max_in_flight`` requests the service answers 503, past ``max_pending_per_session`` on one session 429,
both with ``Retry-After``, instead of queueing without bound.

Time comes from an injectable ``clock`` (seconds since the epoch), so tests drive expiry.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import hashlib
import threading
import time
import uuid
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any, TypeVar

import numpy as np
from parco.service.engine import Engine, FrameStream, Reconstruction, Residual
from parco.service.errors import Problem, overloaded
from parco.service.metrics import Metrics
from parco.service.settings import Settings

Clock = Callable[[], float]
T = TypeVar("T")
IDLE, LIFETIME, EVICTED, DELETED = "idle_timeout", "max_lifetime", "evicted", "deleted"
END_REASONS = (IDLE, LIFETIME, EVICTED, DELETED)


def iso(t: float) -> str:
    """Epoch seconds -> ISO 8601 UTC with milliseconds."""
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def model_id(engine: Engine) -> str:
    """A stable id of the loaded model: its method and a digest of the graphs' sha256s."""
    m = engine.manifest
    digest = hashlib.sha256("".join(f"{r}:{e.sha256};" for r, e in sorted(m.files.items())).encode())
    return f"{m.method}-{digest.hexdigest()[:12]}"


class Session:
    """One client's stream: cached frame codes, frame-index bookkeeping, locks and times."""

    def __init__(self, sid: str, stream: FrameStream, idle_ttl_s: float, now: float):
        self.id = sid
        self.stream = stream
        """The engine's sliding window of cached codes (and the session's centre)."""
        self.idle_ttl_s = float(idle_ttl_s)
        self.created_at = now
        self.last_used = now
        """Last successful request (failed requests leave the session exactly as it was, expiry included)."""
        self.queue = asyncio.Lock()
        """Orders this session's requests on the event loop."""
        self.mutex = threading.Lock()
        """Guards the state below inside the worker thread."""
        self.pending = 0
        """Requests waiting for or holding ``queue``."""
        self.ended: tuple[str, str] | None = None
        """(reason, detail) once the session is gone; queued requests then answer 410."""
        self.last_frame_idx: int | None = None
        self.frames_seen = 0
        """Frames accepted since creation."""
        self.held: collections.deque[int] = collections.deque(maxlen=stream.window)
        """Frame indices of the codes in the window, oldest first."""
        self.acks: dict[int, dict[str, Any]] = {}
        """The response of each held frame's push, replayed on a repeated frame_idx."""
        self.version = 0
        """Bumped per accepted frame: keys the mesh cache."""
        self.snapshot: tuple[list[int], int | None, int] = ([], None, 0)
        """(held, last_frame_idx, frames_seen), swapped in whole after each frame: ``info`` reads it from the
        event loop without waiting for a worker that holds ``mutex``."""
        self._mesh: tuple[tuple[int, int, str], Reconstruction] | None = None
        self._mesh_bytes: dict[str, bytes] = {}
        self._residual: tuple[int, Residual] | None = None
        """(version, the window's observation residual): computed once per window."""

    @property
    def window(self) -> int:
        return self.stream.window

    def expires_at(self, max_lifetime_s: float) -> float:
        return min(self.last_used + self.idle_ttl_s, self.created_at + max_lifetime_s)

    def expiry_reason(self, now: float, max_lifetime_s: float) -> str | None:
        if now >= self.created_at + max_lifetime_s:
            return LIFETIME
        if now >= self.last_used + self.idle_ttl_s:
            return IDLE
        return None

    @property
    def center_mode(self) -> str:
        """How the domain is placed: "fixed" (a client's centre, or a fixed-anchor model) or "observed"."""
        st = self.stream
        follows = st.fixed_center is None and st.engine.anchor_mode == "observed_median"
        return "observed" if follows else "fixed"

    def info(self, max_lifetime_s: float, model: str) -> dict[str, Any]:
        held, last, seen = self.snapshot
        pose = self.stream.sensor_pose
        return {
            "id": self.id,
            "window": self.window,
            "frames_held": len(held),
            "frames_seen": seen,
            "last_frame_idx": last,
            "frame_indices": list(held),
            "center": [float(v) for v in self.stream.center],
            "center_mode": self.center_mode,
            "reanchors": int(self.stream.reanchors),
            "sensor_pose": None if pose is None else pose.tolist(),
            "idle_ttl_s": self.idle_ttl_s,
            "created_at": iso(self.created_at),
            "last_used_at": iso(self.last_used),
            "expires_at": iso(self.expires_at(max_lifetime_s)),
            "model_id": model,
        }

    # ---- frames (called in a worker thread, under ``mutex``) -----------------------------------------

    def classify(self, frame_idx: int | None) -> tuple[str, int]:
        """("new" | "replay" | "stale", the index the frame gets)."""
        if frame_idx is None:
            return "new", 0 if self.last_frame_idx is None else self.last_frame_idx + 1
        if frame_idx in self.acks:
            return "replay", frame_idx
        if self.last_frame_idx is not None and frame_idx <= self.last_frame_idx:
            return "stale", frame_idx
        return "new", frame_idx

    def add_frame(
        self, points: np.ndarray, frame_idx: int, sensor_pose: np.ndarray | None = None
    ) -> dict[str, Any]:
        """Encode and append one frame (``sensor_pose``: its world-from-sensor transform, default the
        session's); the engine validates fully before it changes anything."""
        prepared = self.stream.add_frame(points, sensor_pose)  # raises (state untouched) on a bad cloud
        if len(self.held) == self.held.maxlen:
            self.acks.pop(self.held[0], None)
        self.held.append(frame_idx)
        self.last_frame_idx = frame_idx
        self.frames_seen += 1
        self.version += 1
        self._mesh = None
        self.snapshot = (list(self.held), frame_idx, self.frames_seen)
        ack = {
            "session_id": self.id,
            "frame_idx": frame_idx,
            "frames_held": len(self.held),
            "window": self.window,
            "frames_seen": self.frames_seen,
            "points_received": prepared.n_input,
            "points_inside": prepared.n_inside,
        }
        self.acks[frame_idx] = ack
        return ack

    def residual(self) -> Residual:
        """The current window's observation residual (|SDF| at its newest frame), once per window."""
        if self._residual is None or self._residual[0] != self.version:
            self._residual = (self.version, self.stream.residual())
        return self._residual[1]

    def mesh(self, resolution: int, method: str) -> Reconstruction:
        """The current window's surface with its residual; the last one is cached until the next frame."""
        key = (self.version, resolution, method)
        if self._mesh is None or self._mesh[0] != key:
            # ``FrameStream.mesh`` without recomputing the residual the session already holds
            st = self.stream
            rec = st.engine.mesh(st.field(), resolution, method, st.center)
            rec.residual = self.residual()
            self._mesh = (key, rec)
            self._mesh_bytes = {}
        return self._mesh[1]

    def mesh_bytes(self, rec: Reconstruction, fmt: str) -> bytes:
        """``rec.to_bytes(fmt)``, cached with the mesh (``rec`` must be this session's cached mesh)."""
        if fmt not in self._mesh_bytes:
            self._mesh_bytes[fmt] = rec.to_bytes(fmt)
        return self._mesh_bytes[fmt]


class SessionStore:
    """Live sessions in LRU order, with idle / lifetime expiry, a global cap and tombstones for 410s."""

    def __init__(self, settings: Settings, clock: Clock, metrics: Metrics):
        self.settings, self.clock, self.metrics = settings, clock, metrics
        self._live: collections.OrderedDict[str, Session] = collections.OrderedDict()
        self._tombs: collections.OrderedDict[str, tuple[str, str, float]] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._live)

    def _end(self, s: Session, reason: str, detail: str, now: float) -> None:
        self._live.pop(s.id, None)
        s.ended = (reason, detail)
        self._tombs[s.id] = (reason, detail, now)
        self._tombs.move_to_end(s.id)
        while len(self._tombs) > self.settings.max_tombstones:
            self._tombs.popitem(last=False)
        self.metrics.sessions_ended.inc(reason=reason)

    def _expiry_detail(self, s: Session, reason: str) -> str:
        if reason == IDLE:
            return f"session {s.id} expired after {s.idle_ttl_s:g} s without a request (idle_ttl_s)"
        return f"session {s.id} reached the maximum lifetime of {self.settings.max_lifetime_s:g} s"

    def sweep(self) -> int:
        """End idle sessions past their TTL or lifetime, forget old tombstones; returns how many ended."""
        now = self.clock()
        ended = 0
        with self._lock:
            for s in list(self._live.values()):
                reason = s.expiry_reason(now, self.settings.max_lifetime_s)
                if reason and s.pending == 0:
                    self._end(s, reason, self._expiry_detail(s, reason), now)
                    ended += 1
            horizon = now - self.settings.tombstone_ttl_s
            while self._tombs and next(iter(self._tombs.values()))[2] < horizon:
                self._tombs.popitem(last=False)
        return ended

    def create(self, stream: FrameStream, idle_ttl_s: float) -> Session:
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
                self._end(
                    victim,
                    EVICTED,
                    f"session {victim.id} was evicted to make room for a new session "
                    f"(max_sessions={self.settings.max_sessions}, least recently used first)",
                    now,
                )
            s = Session(uuid.uuid4().hex, stream, idle_ttl_s, now)
            self._live[s.id] = s
        self.metrics.sessions_created.inc()
        return s

    def get(self, sid: str) -> Session:
        """The live session ``sid``; 404 if never known, 410 with the reason if it ended."""
        self.sweep()
        with self._lock:
            s = self._live.get(sid)
            if s is not None:
                return s
            tomb = self._tombs.get(sid)
        if tomb is not None:
            raise gone(sid, tomb[0], tomb[1], tomb[2])
        raise Problem(
            404,
            "unknown-session",
            "Unknown session",
            f"no session {sid!r}; create one with POST /v1/sessions",
        )

    def delete(self, sid: str) -> bool:
        """End ``sid`` (reason "deleted"); False if it had already ended (DELETE is idempotent)."""
        with self._lock:
            s = self._live.get(sid)
            if s is not None:
                self._end(s, DELETED, f"session {sid} was deleted", self.clock())
                return True
            if sid in self._tombs:
                return False
        raise Problem(404, "unknown-session", "Unknown session", f"no session {sid!r}")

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
                with self._lock:
                    s.last_used = max(s.last_used, self.clock())
                    if s.id in self._live:
                        self._live.move_to_end(s.id)
        finally:
            s.pending -= 1


def gone(sid: str, reason: str, detail: str, at: float) -> Problem:
    return Problem(410, "session-gone", "Session ended", f"{detail} (at {iso(at)})", reason=reason)


class WorkerPool:
    """A fixed pool of inference threads behind a bounded admission counter (503 when full)."""

    def __init__(self, threads: int, max_in_flight: int, retry_after_s: int, metrics: Metrics):
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="parco-worker")
        self.max_in_flight, self.retry_after_s, self.metrics = max_in_flight, retry_after_s, metrics
        self.in_flight = 0

    @contextlib.asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        if self.in_flight >= self.max_in_flight:
            self.metrics.rejected.inc(reason="busy")
            raise overloaded(
                503,
                "server-busy",
                f"{self.in_flight} requests are in flight "
                f"(max_in_flight={self.max_in_flight}); retry shortly",
                self.retry_after_s,
            )
        self.in_flight += 1
        try:
            yield
        finally:
            self.in_flight -= 1

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, functools.partial(fn, *args, **kwargs))

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


class Service:
    """What every request reaches: settings, the engine once loaded, sessions, workers, metrics, clock."""

    def __init__(self, settings: Settings, clock: Clock = time.time, engine: Engine | None = None):
        self.settings = settings
        self.clock = clock
        self.engine: Engine | None = None
        self.model_id = ""
        self.load_error: str | None = None
        self.metrics = Metrics(
            sessions_active=lambda: len(self.store),
            in_flight=lambda: self.pool.in_flight,
            model_loaded=lambda: float(self.engine is not None),
        )
        self.store = SessionStore(settings, clock, self.metrics)
        self.pool = WorkerPool(settings.workers, settings.max_in_flight, settings.retry_after_s, self.metrics)
        if engine is not None:
            self.set_engine(engine)

    def set_engine(self, engine: Engine) -> None:
        self.model_id = model_id(engine)
        self.engine = engine

    def stage(self, name: str, t0: float) -> float:
        """Record a stage that started at ``t0`` (perf_counter); returns now."""
        t = time.perf_counter()
        self.metrics.stage_seconds.observe(t - t0, stage=name)
        return t


__all__ = [
    "DELETED",
    "END_REASONS",
    "EVICTED",
    "IDLE",
    "LIFETIME",
    "Clock",
    "Service",
    "Session",
    "SessionStore",
    "WorkerPool",
    "gone",
    "iso",
    "model_id",
]
