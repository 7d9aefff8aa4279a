"""Sessions kept in Redis, shared by every replica that points at it: ``RedisStore`` (the ``SessionStore``)
and ``RedisSession`` (one replica's copy of a session's window).

Redis holds what a window is: the frames' codes and prepared points, their indices and answers, the
centre they are expressed around, the session's settings and times, its owner and, for a while after it
ends, why it ended. Redis expires sessions itself (PEXPIRE, refreshed on every successful request). A
replica keeps only derived things: its copy of the window, with the field, residual and last mesh the
stream made from it, tagged with the window's version (``frames_seen``: every accepted push adds one,
nothing else changes a window) and rebuilt from the stored codes when another replica moved it on.

Keys (``prefix`` "parco:"):

    parco:s:<sid>    hash, the live session; PEXPIRE = its idle TTL, at most the lifetime left
        window, idle_ttl_s, created, last_used, model, owner, center_fixed, sensor_pose   settings, times
        frames_seen (the version), last_idx, held ("4,5,6", oldest first), center, reanchors
        c:<idx> code, p:<idx> prepared points (the model's N, then the frame's held-out points, if any),
        a:<idx> the push's answer (JSON), d:<idx> points' sha256
    parco:end:<sid>  hash reason, at, idle_ttl_s, owner: why the session ends. Written ahead with the
                     expiry it will have (idle_timeout or max_lifetime), outliving the session by
                     tombstone_ttl_s; rewritten on delete and eviction. A request on an ended session
                     answers 410 from it (404 to a key other than its owner, as for an unknown id).
    parco:lru        sorted set sid -> last use (ms): the live sessions, for max_sessions and the sweep

Arrays are raw bytes: codes and points float32, ``center``, ``center_fixed`` and ``sensor_pose``
float64. Every change is one Lua script, so it is atomic: a push appends only if the window is still the
version it was encoded against (and its index is still new), else it is classified and encoded again
against the window as it now is. The scripts name keys beyond ``KEYS`` (eviction, the sweep): one Redis
server (or a primary with replicas), not Redis Cluster.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import redis

from parco.service.engine import Engine, FrameStream, PreparedFrame
from parco.service.engine.stream import WindowState
from parco.service.errors import Problem
from parco.service.keys import Caller, may_use
from parco.service.metrics import Metrics
from parco.service.schemas import FrameAck, SessionSummary
from parco.service.session import DELETED, EVICTED, IDLE, LIFETIME, Session, Snapshot, summary
from parco.service.settings import Settings
from parco.service.store import Clock, SessionStore, gone, unknown, unknown_to_delete

log = logging.getLogger("parco.service")

SCALARS = (
    "window",
    "idle_ttl_s",
    "created",
    "last_used",
    "model",
    "owner",
    "center_fixed",
    "sensor_pose",
    "frames_seen",
    "held",
    "center",
    "reanchors",
)
"""The fields a lookup reads (everything but the frames)."""

CREATE = """
local lru, prefix, sid = KEYS[1], ARGV[1], ARGV[2]
local evicted, expired = {}, {}
while redis.call('ZCARD', lru) >= tonumber(ARGV[3]) do
  local victim = redis.call('ZRANGE', lru, 0, 0)[1]
  redis.call('ZREM', lru, victim)
  local vh, ve = prefix .. 's:' .. victim, prefix .. 'end:' .. victim
  if redis.call('EXISTS', vh) == 1 then
    local idle, owner = redis.call('HGET', vh, 'idle_ttl_s'), redis.call('HGET', vh, 'owner')
    redis.call('DEL', vh, ve)
    redis.call('HSET', ve, 'reason', 'evicted', 'at', ARGV[4], 'idle_ttl_s', idle)
    if owner then redis.call('HSET', ve, 'owner', owner) end
    redis.call('PEXPIRE', ve, ARGV[5])
    evicted[#evicted + 1] = victim
  else
    expired[#expired + 1] = redis.call('HGET', ve, 'reason') or ''
  end
end
local h, e = prefix .. 's:' .. sid, prefix .. 'end:' .. sid
redis.call('HSET', h, unpack(ARGV, 11))
redis.call('PEXPIRE', h, ARGV[6])
redis.call('HSET', e, 'reason', ARGV[7], 'at', ARGV[8], 'idle_ttl_s', ARGV[10])
local owner = redis.call('HGET', h, 'owner')
if owner then redis.call('HSET', e, 'owner', owner) end
redis.call('PEXPIRE', e, ARGV[9])
redis.call('ZADD', lru, ARGV[4] * 1000, sid)
return {evicted, expired}
"""
"""A session: evict the least recently used live sessions down to max_sessions - 1 (dropping entries
Redis already expired), then write the new one, its TTL and its ending (with its owner, as every ending
keeps it). -> {evicted ids, expired reasons}"""

LOAD = """
if redis.call('EXISTS', KEYS[1]) == 0 then return false end
if redis.call('HGET', KEYS[1], 'frames_seen') == ARGV[1] then return 1 end
return redis.call('HGETALL', KEYS[1])
"""
"""The window, unless the caller's copy is of its version: nil (gone), 1 (up to date) or every field."""

PUSH = """
local h, idx = KEYS[1], ARGV[2]
if redis.call('EXISTS', h) == 0 then return 'gone' end
if ARGV[3] == '0' then
  local seen = redis.call('HGET', h, 'd:' .. idx)
  if seen then
    if seen == ARGV[4] then return 'replay' end
    return 'conflict'
  end
  local last = redis.call('HGET', h, 'last_idx')
  if last ~= '' and tonumber(idx) <= tonumber(last) then return 'stale' end
end
if redis.call('HGET', h, 'frames_seen') ~= ARGV[1] then return 'moved' end
local drop = tonumber(ARGV[9])
for i = 10, 9 + drop do
  redis.call('HDEL', h, 'c:' .. ARGV[i], 'p:' .. ARGV[i], 'a:' .. ARGV[i], 'd:' .. ARGV[i])
end
for i = 10 + drop, #ARGV, 3 do
  redis.call('HSET', h, 'c:' .. ARGV[i], ARGV[i + 1], 'p:' .. ARGV[i], ARGV[i + 2])
end
redis.call('HSET', h, 'a:' .. idx, ARGV[5], 'd:' .. idx, ARGV[4], 'held', ARGV[6], 'last_idx', idx,
  'center', ARGV[7], 'reanchors', ARGV[8], 'frames_seen', tostring(tonumber(ARGV[1]) + 1))
return 'ok'
"""
"""Compare-and-append of one frame. ARGV: the version it was encoded against, its index, whether the
server numbered it, its digest, its answer, the new held list, centre and reanchors, how many frames
drop out and their indices, then (index, code, points) of every frame to write (the new one; all of
them after a re-centring). A client's index must be new (a repeat with the same digest is a replay,
with other points a conflict) and larger than the last; any index needs the window unchanged since it
was encoded. -> ok | replay | conflict | stale | moved | gone; only ok writes."""

TOUCH = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if tonumber(ARGV[2]) > tonumber(redis.call('HGET', KEYS[1], 'last_used')) then
  redis.call('HSET', KEYS[1], 'last_used', ARGV[2])
end
redis.call('PEXPIRE', KEYS[1], ARGV[3])
redis.call('HSET', KEYS[2], 'reason', ARGV[4], 'at', ARGV[5], 'idle_ttl_s', ARGV[7])
local owner = redis.call('HGET', KEYS[1], 'owner')
if owner then redis.call('HSET', KEYS[2], 'owner', owner) end
redis.call('PEXPIRE', KEYS[2], ARGV[6])
redis.call('ZADD', KEYS[3], ARGV[2] * 1000, ARGV[1])
return 1
"""
"""A successful request: last use, TTL, the ending it will have and the LRU order. -> 1, or 0 if gone."""

DELETE = """
local live = redis.call('EXISTS', KEYS[1]) == 1
local owner = redis.call('HGET', live and KEYS[1] or KEYS[2], 'owner')
if ARGV[4] ~= '' and owner ~= ARGV[4] then return -1 end
if live then
  local idle = redis.call('HGET', KEYS[1], 'idle_ttl_s')
  redis.call('DEL', KEYS[1], KEYS[2])
  redis.call('HSET', KEYS[2], 'reason', 'deleted', 'at', ARGV[2], 'idle_ttl_s', idle)
  if owner then redis.call('HSET', KEYS[2], 'owner', owner) end
  redis.call('PEXPIRE', KEYS[2], ARGV[3])
  redis.call('ZREM', KEYS[3], ARGV[1])
  return 1
end
if redis.call('EXISTS', KEYS[2]) == 1 then return 0 end
return -1
"""
"""End a session now, if ARGV[4] is '' or the name of its owner. -> 1 (deleted), 0 (had already ended),
-1 (never known, long forgotten, or another key's: nothing changes)."""

SWEEP = """
local ended = {}
for _, sid in ipairs(redis.call('ZRANGE', KEYS[1], 0, -1)) do
  if redis.call('EXISTS', ARGV[1] .. 's:' .. sid) == 0 then
    redis.call('ZREM', KEYS[1], sid)
    ended[#ended + 1] = sid
    ended[#ended + 1] = redis.call('HGET', ARGV[1] .. 'end:' .. sid, 'reason') or ''
  end
end
return ended
"""
"""Drop the sessions Redis expired from the LRU index. -> {sid, reason, sid, reason, ...}"""


def _f64(a: np.ndarray | None) -> bytes:
    return b"" if a is None else np.ascontiguousarray(a, np.float64).tobytes()


def _ms(seconds: float) -> int:
    return max(1, math.ceil(seconds * 1000))


def _text(v: bytes | None) -> str | None:
    return None if v is None else v.decode()


class RedisSession(Session):
    """A session whose window Redis keeps: this replica's copy of it (the stream, its products and the
    bookkeeping), brought up to the stored version before every piece of work."""

    def __init__(
        self,
        store: RedisStore,
        sid: str,
        stream: FrameStream,
        idle_ttl_s: float,
        created: float,
        last_used: float | None = None,
        owner: str | None = None,
    ):
        super().__init__(sid, stream, idle_ttl_s, created, owner)
        self.store = store
        self.last_used = created if last_used is None else last_used
        self._snap_lock = threading.Lock()
        """Orders the snapshot's updates from lookups (event loop) and pushes (worker): never backwards."""

    @property
    def key(self) -> str:
        return f"{self.store.prefix}s:{self.id}"

    def refresh(self) -> None:
        """Load the stored window if it moved past this copy (410 / 404 if the session is gone)."""
        with self.store.reachable():
            reply = self.store.scripts["load"](keys=[self.key], args=[self.stream.frames_seen])
        if reply is None:
            raise self.store.ended(self.id, mark=self)
        if reply != 1:
            self._adopt(dict(zip(reply[::2], reply[1::2], strict=True)))

    def commit(self, idx: int, numbered: bool, digest: str, state: WindowState, ack: FrameAck) -> bool:
        before = self.stream.state
        new_held = [*self.held, idx][-self.window :]
        dropped = [i for i in self.held if i not in new_held]
        moved = not np.array_equal(state.center, before.center)
        write = (
            list(zip(new_held, state.frames, state.codes, strict=True))
            if moved
            else [(idx, state.frames[-1], state.codes[-1])]
        )
        args: list[Any] = [
            before.frames_seen,
            idx,
            int(numbered),
            digest,
            ack.model_dump_json(),
            ",".join(map(str, new_held)),
            _f64(state.center),
            state.reanchors,
            len(dropped),
            *dropped,
        ]
        for i, frame, code in write:
            args += [
                i,
                np.ascontiguousarray(code, np.float32).tobytes(),
                _frame_points(frame).tobytes(),
            ]
        with self.store.reachable():
            result = self.store.scripts["push"](keys=[self.key], args=args)
        if result != b"ok":
            return False  # another replica changed the window: classified again against it
        return super().commit(idx, numbered, digest, state, ack)

    def record(self, idx: int, digest: str, state: WindowState, ack: FrameAck) -> None:
        with self._snap_lock:
            super().record(idx, digest, state, ack)

    def seen(self, meta: dict[str, bytes | None]) -> None:
        """What a lookup read of the stored session: the snapshot ``info`` shows, if newer, and last use."""
        self.last_used = max(self.last_used, float(meta["last_used"] or 0.0))
        fs = int(meta["frames_seen"] or 0)
        with self._snap_lock:
            if fs > self.snapshot.frames_seen:
                held = _indices(meta["held"])
                self.snapshot = Snapshot(
                    tuple(held),
                    held[-1] if held else None,
                    fs,
                    _point(np.frombuffer(meta["center"] or b"", np.float64)),
                    int(meta["reanchors"] or 0),
                )

    def _adopt(self, fields: dict[bytes, bytes]) -> None:
        """Make the stored window (every field of the session's hash) this copy's."""
        held = _indices(fields[b"held"])
        center = np.frombuffer(fields[b"center"], np.float64).copy()
        acks = {i: FrameAck.model_validate_json(fields[b"a:%d" % i]) for i in held}
        n = self.stream.engine.points_per_frame
        frames = tuple(
            _prepared(fields[b"p:%d" % i], n, acks[i].points_received, acks[i].points_inside, center)
            for i in held
        )
        codes = tuple(np.frombuffer(fields[b"c:%d" % i], np.float32).copy() for i in held)
        state = WindowState(center, frames, codes, int(fields[b"frames_seen"]), int(fields[b"reanchors"]))
        self.stream.restore(state)
        self.held = collections.deque(held, maxlen=self.window)
        self.acks = acks
        self.digests = {i: fields[b"d:%d" % i].decode() for i in held}
        self.last_frame_idx = held[-1] if held else None
        with self._snap_lock:
            if state.frames_seen >= self.snapshot.frames_seen:
                self.snapshot = Snapshot(
                    tuple(held), self.last_frame_idx, state.frames_seen, _point(center), state.reanchors
                )


def _frame_points(frame: PreparedFrame) -> np.ndarray:
    """A frame's ``p:<idx>``: its N points, then its held-out points (float32 rows of 3)."""
    return np.ascontiguousarray(frame.kept_points, np.float32)


def _prepared(data: bytes, n: int, received: int, inside: int, center: np.ndarray) -> PreparedFrame:
    """The frame ``_frame_points`` stored: the first ``n`` rows are the model's, the rest held out."""
    x = np.frombuffer(data, np.float32).reshape(-1, 3).copy()
    return PreparedFrame(x[:n], received, inside, _point(center), x[n:] if len(x) > n else None)


class RedisStore(SessionStore):
    """Sessions in Redis at ``url``, shared by every replica that points there; see the module's key
    layout. ``prefix`` separates deployments (or tests) sharing one Redis."""

    def __init__(
        self, url: str, settings: Settings, clock: Clock, metrics: Metrics, *, prefix: str = "parco:"
    ):
        super().__init__(settings, clock, metrics)
        self.prefix = prefix
        self.redis = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=2)
        scripts = dict(create=CREATE, load=LOAD, push=PUSH, touch=TOUCH, delete=DELETE, sweep=SWEEP)
        self.scripts = {name: self.redis.register_script(src) for name, src in scripts.items()}
        self.engine: Engine | None = None
        self.model_id = ""
        self._local: collections.OrderedDict[str, RedisSession] = collections.OrderedDict()
        """This replica's copies of the sessions it served lately, most recent last (a cache: dropping
        one loses nothing but its products)."""
        self._lock = threading.Lock()

    @property
    def lru(self) -> str:
        return self.prefix + "lru"

    def bind(self, engine: Engine, model_id: str) -> None:
        self.engine, self.model_id = engine, model_id

    def close(self) -> None:
        self.redis.close()

    @contextlib.contextmanager
    def reachable(self) -> Iterator[None]:
        """Redis's connection errors as a 503 (the request may be retried: nothing was changed)."""
        try:
            yield
        except (redis.ConnectionError, redis.TimeoutError) as e:
            log.warning("session store unreachable: %s", e)
            raise Problem(
                503,
                "store-unavailable",
                "Session store unavailable",
                f"the session store (Redis) did not answer: {e}",
                headers={"Retry-After": str(self.settings.retry_after_s)},
            ) from None

    def __len__(self) -> int:
        try:
            return int(self.redis.zcard(self.lru))
        except redis.RedisError as e:  # a gauge read: report none rather than fail /metrics
            log.warning("session store unreachable: %s", e)
            return 0

    # ---- the session's ending ------------------------------------------------------------------------

    def _ending(self, s: Session, now: float) -> tuple[int, str, float, int]:
        """(TTL ms of the live hash, the reason it will end, when, TTL ms of that ending) as of a use now."""
        idle_end = max(s.last_used, now) + s.idle_ttl_s
        life_end = s.created_at + self.settings.max_lifetime_s
        reason, at = (LIFETIME, life_end) if life_end <= idle_end else (IDLE, idle_end)
        ttl = _ms(at - now)
        return ttl, reason, at, ttl + int(self.settings.tombstone_ttl_s * 1000)

    def ended(self, sid: str, end: dict[bytes, bytes] | None = None, mark: Session | None = None) -> Problem:
        """The 410 of an ended session (its reason, detail and time), or 404 once that is forgotten;
        ``mark``: this replica's copy, which then answers 410 to the requests queued on it."""
        if end is None:
            with self.reachable():
                end = self.redis.hgetall(f"{self.prefix}end:{sid}")
        self._forget(sid)
        if not end:
            return unknown(sid)
        reason = end[b"reason"].decode()
        detail = self.detail(sid, reason, float(end.get(b"idle_ttl_s") or 0.0))
        if mark is not None:
            mark.ended = (reason, detail)
        return gone(sid, reason, detail, float(end[b"at"]))

    def detail(self, sid: str, reason: str, idle_ttl_s: float) -> str:
        """What the 410 of a session that ended for ``reason`` says."""
        if reason == DELETED:
            return f"session {sid} was deleted"
        if reason == EVICTED:
            return self.eviction_detail(sid)
        return self.expiry_detail(sid, reason, idle_ttl_s)

    # ---- the interface -------------------------------------------------------------------------------

    def create(self, stream: FrameStream, idle_ttl_s: float, owner: str | None = None) -> Session:
        now = self.clock()
        s = RedisSession(self, uuid.uuid4().hex, stream, idle_ttl_s, created=now, owner=owner)
        ttl, reason, at, end_ttl = self._ending(s, now)
        fields: dict[str, Any] = {
            "window": stream.window,
            "idle_ttl_s": repr(s.idle_ttl_s),
            "created": repr(now),
            "last_used": repr(now),
            "model": self.model_id,
            "center_fixed": _f64(stream.fixed_center),
            "sensor_pose": _f64(stream.sensor_pose),
            "frames_seen": stream.frames_seen,
            "last_idx": "",
            "held": "",
            "center": _f64(stream.center),
            "reanchors": stream.reanchors,
        }
        if owner is not None:
            fields["owner"] = owner
        tomb_ms = int(self.settings.tombstone_ttl_s * 1000)
        args = [self.prefix, s.id, self.settings.max_sessions, repr(now), tomb_ms, ttl, reason, repr(at)]
        args += [end_ttl, repr(s.idle_ttl_s), *(x for kv in fields.items() for x in kv)]
        with self.reachable():
            evicted, expired = self.scripts["create"](keys=[self.lru], args=args)
        for victim in evicted:
            sid = victim.decode()
            self.metrics.sessions_ended.inc(reason=EVICTED)
            local = self._forget(sid)
            if local is not None:
                local.ended = (EVICTED, self.detail(sid, EVICTED, local.idle_ttl_s))
        for why in expired:
            if why:
                self.metrics.sessions_ended.inc(reason=why.decode())
        self.metrics.sessions_created.inc()
        self._remember(s)
        return s

    def get(self, sid: str, caller: Caller = None) -> Session:
        with self.reachable():
            pipe = self.redis.pipeline(transaction=False)
            pipe.hmget(f"{self.prefix}s:{sid}", SCALARS)
            pipe.hgetall(f"{self.prefix}end:{sid}")
            values, end = pipe.execute()
        meta = dict(zip(SCALARS, values, strict=True))
        if not may_use(caller, _text(meta["owner"] if values[0] is not None else end.get(b"owner"))):
            raise unknown(sid)  # another key's session, live or ended: as if it never was
        if values[0] is None:  # no window length: no live session
            raise self.ended(sid, end, mark=self._local.get(sid))
        if (meta["model"] or b"").decode() != self.model_id:
            raise Problem(
                409,
                "model-mismatch",
                "Session made by another model",
                f"session {sid} was created by model {_text(meta['model'])}; this replica serves "
                f"{self.model_id} (replicas sharing a store must serve the same model)",
            )
        with self._lock:
            s = self._local.get(sid)
        if s is None:
            s = self._rebuild(sid, meta)
        s.seen(meta)
        self._remember(s)
        return s

    def _rebuild(self, sid: str, meta: dict[str, bytes | None]) -> RedisSession:
        """This replica's copy of a session another process created (its window loads on first work)."""
        assert self.engine is not None, "the store looks sessions up once the engine is loaded"
        center = np.frombuffer(meta["center_fixed"] or b"", np.float64)
        pose = np.frombuffer(meta["sensor_pose"] or b"", np.float64)
        stream = self.engine.stream(
            center if center.size else None,
            int(meta["window"] or 0),
            pose.reshape(4, 4) if pose.size else None,
        )
        return RedisSession(
            self,
            sid,
            stream,
            float(meta["idle_ttl_s"] or 0.0),
            created=float(meta["created"] or 0.0),
            last_used=float(meta["last_used"] or 0.0),
            owner=_text(meta["owner"]),
        )

    def delete(self, sid: str, caller: Caller = None) -> bool:
        now = self.clock()
        keys = [f"{self.prefix}s:{sid}", f"{self.prefix}end:{sid}", self.lru]
        owner = "" if caller is None or caller.admin else caller.name  # '': any owner may delete it
        with self.reachable():
            result = self.scripts["delete"](
                keys=keys, args=[sid, repr(now), int(self.settings.tombstone_ttl_s * 1000), owner]
            )
        local = self._forget(sid)
        if result == 1:
            self.metrics.sessions_ended.inc(reason=DELETED)
            if local is not None:
                local.ended = (DELETED, self.detail(sid, DELETED, local.idle_ttl_s))
            return True
        if result == 0:
            return False
        raise unknown_to_delete(sid)

    def sessions(self) -> list[SessionSummary]:
        fields = ("owner", "frames_seen", "created", "last_used", "idle_ttl_s")
        with self.reachable():
            sids = self.redis.zrevrange(self.lru, 0, self.settings.max_sessions - 1)
            pipe = self.redis.pipeline(transaction=False)
            for sid in sids:
                pipe.hmget(f"{self.prefix}s:{sid.decode()}", fields)
            rows = pipe.execute()
        out = []
        for sid, (owner, seen, created, last_used, idle) in zip(sids, rows, strict=True):
            if created is None:  # expired by Redis, not swept from the LRU index yet
                continue
            out.append(
                summary(
                    sid.decode(),
                    _text(owner),
                    int(seen or 0),
                    float(created),
                    float(last_used or created),
                    float(idle or 0.0),
                    self.settings.max_lifetime_s,
                )
            )
        return out

    def sweep(self) -> int:
        with self.reachable():
            ended = self.scripts["sweep"](keys=[self.lru], args=[self.prefix])
        for sid, why in zip(ended[::2], ended[1::2], strict=True):
            reason = why.decode() or IDLE  # the ending is gone too only with tombstone_ttl_s = 0
            if why:
                self.metrics.sessions_ended.inc(reason=reason)
            local = self._forget(sid.decode())
            if local is not None and local.ended is None:
                local.ended = (reason, self.detail(local.id, reason, local.idle_ttl_s))
        return len(ended) // 2

    def _used(self, s: Session) -> None:
        now = self.clock()
        s.last_used = max(s.last_used, now)
        ttl, reason, at, end_ttl = self._ending(s, now)
        keys = [f"{self.prefix}s:{s.id}", f"{self.prefix}end:{s.id}", self.lru]
        with self.reachable():
            self.scripts["touch"](
                keys=keys, args=[s.id, repr(now), ttl, reason, repr(at), end_ttl, repr(s.idle_ttl_s)]
            )

    # ---- this replica's copies -----------------------------------------------------------------------

    def _remember(self, s: RedisSession) -> None:
        """Keep ``s`` as the most recent copy; copies beyond max_sessions that nothing waits on go."""
        with self._lock:
            self._local[s.id] = s
            self._local.move_to_end(s.id)
            excess = len(self._local) - self.settings.max_sessions
            for old in [c for c in self._local.values() if c.pending == 0][: max(excess, 0)]:
                del self._local[old.id]

    def _forget(self, sid: str) -> RedisSession | None:
        with self._lock:
            return self._local.pop(sid, None)


def _indices(v: bytes | None) -> list[int]:
    return [int(i) for i in (v or b"").split(b",") if i]


def _point(c: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in c)
    return x, y, z


__all__ = ["RedisSession", "RedisStore"]
