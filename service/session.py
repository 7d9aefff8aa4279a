"""One client's streaming session: the engine's ``FrameStream`` plus the bookkeeping that makes pushes
ordered and idempotent, and the session's answers (its mesh, SDF grid and distances).

Work on a session is serialised twice: an ``asyncio.Lock`` (``queue``) orders its requests on the event
loop without holding a worker thread, and a ``threading.Lock`` (``mutex``) inside the worker keeps the
state consistent even if an awaiting request is cancelled. The methods marked "worker" run in a worker
thread under ``mutex`` (``parco.service.work.Work.run`` takes both locks); each writes its stages into
the request's ``Timings``. The derived products of a window (field, residual, last mesh) are cached by
the stream, which drops them when the window changes.

``Session`` keeps its window in this process. A store that keeps windows elsewhere, shared by replicas
(``parco.service.redis_store``), subclasses it and overrides the three steps a push is made of:
``refresh`` (bring this copy up to the stored window), ``digest`` (what identifies a frame's points) and
``commit`` (store an accepted frame, unless another replica changed the window first).
"""

from __future__ import annotations

import asyncio
import collections
import hashlib
import threading
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from parco.service.engine import FrameStream, Grid, Quality, Reconstruction, Residual, SdfValues, Timings
from parco.service.engine.engine import as_point
from parco.service.engine.stream import WindowState
from parco.service.errors import Problem
from parco.service.schemas import FrameAck, SessionInfo, SessionSummary

IDLE, LIFETIME, EVICTED, DELETED = "idle_timeout", "max_lifetime", "evicted", "deleted"
END_REASONS = (IDLE, LIFETIME, EVICTED, DELETED)
MAX_PUSH_ATTEMPTS = 16
"""Encodings one push may try when other replicas keep changing the window under it (then 503)."""


def iso(t: float) -> str:
    """Epoch seconds -> ISO 8601 UTC with milliseconds."""
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def expires_at(created: float, last_used: float, idle_ttl_s: float, max_lifetime_s: float) -> float:
    """When a session ends unless used again: its idle TTL after its last use, or its lifetime."""
    return min(last_used + idle_ttl_s, created + max_lifetime_s)


def summary(
    sid: str,
    owner: str | None,
    frames_seen: int,
    created: float,
    last_used: float,
    idle_ttl_s: float,
    max_lifetime_s: float,
) -> SessionSummary:
    """A session's line in the list of sessions (from its stored facts: no window needed)."""
    return SessionSummary(
        id=sid,
        owner=owner,
        frames_seen=frames_seen,
        created_at=iso(created),
        last_used_at=iso(last_used),
        expires_at=iso(expires_at(created, last_used, idle_ttl_s, max_lifetime_s)),
    )


def no_frames(sid: str) -> Problem:
    return Problem(
        409,
        "no-frames",
        "Session has no frames",
        f"session {sid} has no frames yet; push a frame to /v1/sessions/{sid}/frames first",
    )


@dataclass(frozen=True)
class Snapshot:
    """What ``info`` reads of a window, swapped in whole after each frame: the event loop reads it
    without waiting for a worker that holds ``mutex``."""

    held: tuple[int, ...]
    """Frame indices in the window, oldest first."""
    last_frame_idx: int | None
    frames_seen: int
    """Frames accepted: the window's version (a newer snapshot has more)."""
    center: tuple[float, float, float]
    """World point (m) at the model origin."""
    reanchors: int


def points_digest(world: np.ndarray) -> str:
    """sha256 of a frame's world points (float64): a repeated frame index replays only with these."""
    return hashlib.sha256(np.ascontiguousarray(world, np.float64).tobytes()).hexdigest()


class Session:
    """One client's stream: frame-index bookkeeping, replayed answers, locks and times."""

    def __init__(
        self, sid: str, stream: FrameStream, idle_ttl_s: float, now: float, owner: str | None = None
    ):
        self.id = sid
        self.stream = stream
        """The engine's sliding window of cached codes (its centre, its frame count, its products)."""
        self.idle_ttl_s = float(idle_ttl_s)
        self.created_at = now
        self.last_used = now
        """Last successful request (failed requests leave the session exactly as it was, expiry included)."""
        self.owner = owner
        """The name of the API key that created it (None: made on a server without keys); only that key
        and admin keys may use it (``parco.service.keys.may_use``)."""
        self.queue = asyncio.Lock()
        """Orders this session's requests on the event loop."""
        self.mutex = threading.Lock()
        """Guards the state below inside the worker thread."""
        self.pending = 0
        """Requests waiting for or holding ``queue``."""
        self.ended: tuple[str, str] | None = None
        """(reason, detail) once the session is gone; queued requests then answer 410."""
        self.last_frame_idx: int | None = None
        self.held: collections.deque[int] = collections.deque(maxlen=stream.window)
        """Frame indices of the codes in the window, oldest first."""
        self.acks: dict[int, FrameAck] = {}
        """The answer to each held frame's push, replayed on a repeated frame_idx."""
        self.digests: dict[int, str] = {}
        """Each held frame's ``digest``: a repeat of its index replays only with the same points."""
        self.snapshot = Snapshot((), None, 0, as_point(stream.center), 0)

    @property
    def window(self) -> int:
        return self.stream.window

    def expires_at(self, max_lifetime_s: float) -> float:
        return expires_at(self.created_at, self.last_used, self.idle_ttl_s, max_lifetime_s)

    def expiry_reason(self, now: float, max_lifetime_s: float) -> str | None:
        if now >= self.created_at + max_lifetime_s:
            return LIFETIME
        if now >= self.last_used + self.idle_ttl_s:
            return IDLE
        return None

    @property
    def center_mode(self) -> str:
        """How the domain is placed: "fixed" (a client's centre, or a fixed-anchor model) or "observed"."""
        return "observed" if self.stream.follows else "fixed"

    def info(self, max_lifetime_s: float, model_id: str) -> SessionInfo:
        """The session's state (event loop: reads the snapshot, never waits for a worker)."""
        snap = self.snapshot
        pose = self.stream.sensor_pose
        return SessionInfo(
            id=self.id,
            window=self.window,
            frames_held=len(snap.held),
            frames_seen=snap.frames_seen,
            last_frame_idx=snap.last_frame_idx,
            frame_indices=list(snap.held),
            center=list(snap.center),
            center_mode=self.center_mode,
            reanchors=snap.reanchors,
            sensor_pose=None if pose is None else pose.tolist(),
            idle_ttl_s=self.idle_ttl_s,
            created_at=iso(self.created_at),
            last_used_at=iso(self.last_used),
            expires_at=iso(self.expires_at(max_lifetime_s)),
            model_id=model_id,
        )

    def summary(self, max_lifetime_s: float) -> SessionSummary:
        """The session's line in the list of sessions."""
        return summary(
            self.id,
            self.owner,
            self.snapshot.frames_seen,
            self.created_at,
            self.last_used,
            self.idle_ttl_s,
            max_lifetime_s,
        )

    # ---- where the window is kept (worker; overridden by a shared store's sessions) -------------------

    def refresh(self) -> None:
        """Bring this copy of the window up to the kept one (here it is the kept one)."""

    def digest(self, world: np.ndarray) -> str:
        """What identifies a frame's points, so that only an identical repeat replays."""
        return points_digest(world)

    def commit(self, idx: int, numbered: bool, digest: str, state: WindowState, ack: FrameAck) -> bool:
        """Keep an accepted frame ``idx`` (``numbered``: the server chose the index) whose window is now
        ``state``; False when the kept window changed since ``refresh`` and the push must be classified
        again (never, in this process: the session's lock orders its pushes)."""
        self.stream.restore(state)
        self.record(idx, digest, state, ack)
        return True

    def record(self, idx: int, digest: str, state: WindowState, ack: FrameAck) -> None:
        """This copy's bookkeeping of an accepted frame (the stream already holds ``state``)."""
        if len(self.held) == self.held.maxlen:
            dropped = self.held[0]
            self.acks.pop(dropped, None)
            self.digests.pop(dropped, None)
        self.held.append(idx)
        self.last_frame_idx = idx
        self.acks[idx] = ack
        self.digests[idx] = digest
        self.snapshot = Snapshot(
            tuple(self.held), idx, state.frames_seen, as_point(state.center), state.reanchors
        )

    # ---- frames (worker) -----------------------------------------------------------------------------

    def classify(self, frame_idx: int | None, digest: str) -> tuple[str, int]:
        """("new" | "replay" | "stale" | "conflict", the index the frame gets); "conflict": a repeat of
        a held index with other points (another ``digest``)."""
        if frame_idx is None:
            return "new", 0 if self.last_frame_idx is None else self.last_frame_idx + 1
        if frame_idx in self.acks:
            if self.digests.get(frame_idx) != digest:
                return "conflict", frame_idx
            return "replay", frame_idx
        if self.last_frame_idx is not None and frame_idx <= self.last_frame_idx:
            return "stale", frame_idx
        return "new", frame_idx

    def push(
        self,
        points: np.ndarray,
        frame_idx: int | None,
        sensor_pose: np.ndarray | None,
        max_points: int,
        *,
        timings: Timings,
    ) -> tuple[FrameAck, bool]:
        """Validate one cloud (N, 3) meters (in the sensor's frame of ``sensor_pose``, default the
        session's), then append it as frame ``frame_idx`` (default last + 1) or replay that frame's
        answer; (the answer, whether it was replayed). Nothing changes unless the frame is accepted: the
        engine validates the cloud before the index is looked at, and fully before the window changes.
        Where replicas share the window, a push that lost a race to another is classified again."""
        world = self.stream.to_world(points, sensor_pose, max_points)
        digest = self.digest(world)
        for _ in range(MAX_PUSH_ATTEMPTS):
            self.refresh()
            kind, idx = self.classify(frame_idx, digest)
            if kind == "replay":
                return self.acks[idx], True
            if kind == "stale":
                raise Problem(
                    409,
                    "stale-frame",
                    "Frame out of order",
                    f"frame_idx {idx} is older than the session's last frame {self.last_frame_idx}; "
                    "frames must arrive in increasing frame_idx order (a repeat of a frame still in "
                    "the window with the same points is replayed)",
                    last_frame_idx=self.last_frame_idx,
                )
            if kind == "conflict":
                raise Problem(
                    409,
                    "frame-conflict",
                    "Frame index already used",
                    f"frame_idx {idx} is already in the session's window with other points; a repeat is "
                    "replayed only with the same points (send new frames with a larger frame_idx)",
                    last_frame_idx=self.last_frame_idx,
                )
            with timings.stage("encode"):
                state, prepared = self.stream.advance(world)
            ack = FrameAck(
                session_id=self.id,
                frame_idx=idx,
                frames_held=len(state.codes),
                window=self.window,
                frames_seen=state.frames_seen,
                points_received=prepared.n_input,
                points_inside=prepared.n_inside,
            )
            if self.commit(idx, frame_idx is None, digest, state, ack):
                return ack, False
        raise Problem(
            503,
            "session-contention",
            "Session changed too often",
            f"session {self.id}'s window changed under {MAX_PUSH_ATTEMPTS} encodings of this frame "
            "(other replicas pushing to it at once); retry",
            headers={"Retry-After": "1"},
        )

    # ---- answers (worker) ----------------------------------------------------------------------------

    def _newest(self) -> int:
        """The newest frame's index (of the kept window); 409 before the first frame."""
        self.refresh()
        if self.last_frame_idx is None:
            raise no_frames(self.id)
        return self.last_frame_idx

    def mesh(
        self, resolution: int, method: str, fmt: str, quality: Quality | None = None, *, timings: Timings
    ) -> tuple[Reconstruction, bytes, int]:
        """The current window's surface at ``quality`` (default the engine's; world meters, with its
        residual), its file in ``fmt`` and the newest frame's index; the surface and its files are
        cached until the next frame."""
        idx = self._newest()
        rec = self.stream.mesh(resolution, method, timings, quality)
        return rec, rec.file(fmt, timings), idx

    def sdf_grid(
        self, resolution: int, quality: Quality | None = None, *, timings: Timings
    ) -> tuple[Grid, int, Residual]:
        """The current window's SDF at ``quality`` on a ``resolution``^3 lattice over the domain (meters),
        the newest frame's index and the window's observation residual."""
        idx = self._newest()
        with timings.stage("sdf_grid"):
            grid = self.stream.field(quality).grid(resolution)
        return grid, idx, self.stream.residual(quality)

    def sdf(
        self, points: np.ndarray, max_points: int, quality: Quality | None = None, *, timings: Timings
    ) -> tuple[SdfValues, int, Residual]:
        """Signed distances (meters) of the current window's SDF at ``quality`` at (Q, 3) world points
        (validated by the engine, at most ``max_points``), the newest frame's index and the window's
        residual."""
        idx = self._newest()
        with timings.stage("query"):
            values = self.stream.field(quality).query(points, max_points)
        return values, idx, self.stream.residual(quality)

    def observed_points(self, *, timings: Timings) -> tuple[np.ndarray, int]:
        """The newest frame's points as the model saw them (inside the domain, at its trained count),
        mapped back to world meters, (N, 3) float32, and that frame's index."""
        idx = self._newest()
        with timings.stage("points"):
            state = self.stream.state
            world = self.stream.engine.frame.to_world(state.frames[-1].points, state.center)
        return world, idx


__all__ = [
    "DELETED",
    "END_REASONS",
    "EVICTED",
    "IDLE",
    "LIFETIME",
    "Session",
    "Snapshot",
    "expires_at",
    "iso",
    "no_frames",
    "summary",
]
