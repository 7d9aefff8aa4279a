"""The Redis session store, through two apps that share one Redis (each with its own engine and store,
served by uvicorn in threads): a window pushed to one is the other's, down to the mesh bytes; racing
pushes keep it consistent; Redis expires sessions itself and an ended session answers 410 with its
reason everywhere; a rejected push changes no key. ``test_replicas`` does the same with processes."""

from __future__ import annotations

import contextlib
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import redis

from parco.clients import ConflictError, GoneError, NotFoundError, ParcoClient
from parco.clients.client import npy_bytes
from parco.service.app import create_app
from parco.service.engine import Engine, EngineConfig
from parco.service.store import MemoryStore
from tests.service.conftest import LiveServer, test_settings

Q = (np.random.default_rng(5).uniform(-0.2, 0.2, (200, 3)) + np.array([0.0, 0.0, 0.12])).astype(np.float32)
"""Query points around the domain (world meters; float32, as the client sends them)."""


@pytest.fixture(scope="module")
def engines(service_bundle):
    """Three engines of the test model served as a canonical model (each window centred on its newest
    cloud, re-centred when the band moves): replica A's, replica B's and the single-process reference."""
    engines = [Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1)) for _ in range(3)]
    for e in engines:
        e.anchor_mode = "observed_median"
    yield engines
    for e in engines:
        e.close()


@pytest.fixture
def replicas(redis_settings, engines):
    """``replicas(**settings)``: two live servers (A, B) sharing the test's Redis, on the real clock
    (Redis's expiry and the sessions' times agree)."""

    @contextlib.contextmanager
    def run(**overrides):
        settings = redis_settings(**overrides)
        with contextlib.ExitStack() as stack:
            yield tuple(
                stack.enter_context(LiveServer(create_app(settings, engine=e, clock=time.time)))
                for e in engines[:2]
            )

    return run


def reference(engine: Engine, clouds, window: int):
    """The single-process answer: one stream fed the same clouds (float32, as the client sends them)."""
    stream = engine.stream(None, window)
    for c in clouds:
        stream.add_frame(np.asarray(c, np.float32))
    return stream


def keys_of(url: str) -> dict:
    """Every key with its full content (what a rejected request must not touch)."""
    r = redis.Redis.from_url(url)
    out = {}
    for k in r.keys("*"):
        kind = r.type(k).decode()
        value = r.hgetall(k) if kind == "hash" else r.zrange(k, 0, -1, withscores=True)
        out[k] = (kind, value)
    return out


def test_the_default_store_keeps_sessions_in_this_process(service_bundle, service_engine):
    app = create_app(test_settings(service_bundle), engine=service_engine)
    assert type(app.state.service.store) is MemoryStore


def test_frames_pushed_to_a_are_b_s_window_down_to_the_mesh_bytes(replicas, engines, band_clouds):
    with replicas() as (a, b), ParcoClient(a.url) as ca, ParcoClient(b.url) as cb:
        assert type(a.service.store).__name__ == "RedisStore"
        sa = ca.create_session(window=3)
        sb = cb.session(sa.id)
        for f, cloud in enumerate(band_clouds[:5]):
            assert sa.push(cloud, frame_idx=f).frame_idx == f
        ref = reference(engines[2], band_clouds[:5], 3)
        assert sb.mesh("ply", 32) == ref.mesh(32).to_bytes("ply")
        assert sb.mesh("glb", 32) == ref.mesh(32).to_bytes("glb")
        np.testing.assert_array_equal(sb.query(Q), ref.field().sdf_world(Q))
        info = sb.info()
        assert info == sa.info()
        assert info.frame_indices == [2, 3, 4] and info.frames_seen == 5
        assert info.center == [float(v) for v in ref.center] and info.reanchors == ref.reanchors
        # the residual, held-out points and all, is the one the stored window gives
        doc = httpx.get(
            f"{b.url}/v1/sessions/{sa.id}/sdf", params={"resolution": 16, "format": "json"}
        ).json()
        assert ref.residual().held_out_median_mm is not None
        assert doc["residual"] == ref.residual().to_dict()

        # alternate replicas, moving the band 5 cm: both re-centre on it, so every held frame is re-encoded
        moved = [c + np.array([0.05, 0.0, 0.0]) for c in band_clouds[5:8]]
        for f, cloud in enumerate(moved, start=5):
            (sb if f % 2 else sa).push(cloud, frame_idx=f)
        ref = reference(engines[2], band_clouds[:5] + moved, 3)
        assert ref.reanchors >= 1
        assert sa.mesh("ply", 32) == ref.mesh(32).to_bytes("ply")
        np.testing.assert_array_equal(sb.query(Q), ref.field().sdf_world(Q))
        info = sa.info()
        assert info == sb.info() and info.reanchors == ref.reanchors and info.frames_seen == 8
        assert info.center == [float(v) for v in ref.center]

        # a repeat replays on either replica with the same points, and is a conflict with others
        again = sb.push(moved[-1], frame_idx=7)
        assert again.replayed and again.frames_seen == 8
        info = sa.info()  # a replay counts as activity; a conflict does not
        with pytest.raises(ConflictError) as e:
            sa.push(moved[0], frame_idx=7)
        assert e.value.status_code == 409 and "other points" in e.value.message
        assert sa.info() == info


def test_racing_pushes_on_two_replicas_keep_the_window_consistent(replicas, engines, band_clouds):
    with (
        replicas() as (a, b),
        ParcoClient(a.url, max_retries=0) as ca,
        ParcoClient(b.url, max_retries=0) as cb,
    ):
        sid = ca.create_session().id
        sessions = [ca.session(sid), cb.session(sid)]
        order = list(np.random.default_rng(0).permutation(24))

        def push(i):
            try:
                return "ok", sessions[i % 2].push(band_clouds[i % 8], frame_idx=int(i)).frame_idx
            except ConflictError:
                return "stale", int(i)

        with ThreadPoolExecutor(8) as pool:
            results = list(pool.map(push, order))
        info = sessions[1].info()
        accepted = sorted(i for kind, i in results if kind == "ok")
        assert info.last_frame_idx == 23  # the largest index can never be stale
        assert info.frame_indices == accepted[-4:] and info.frames_seen == len(accepted) == len(set(accepted))
        # the window is the one a single process makes of the accepted frames, in index order
        ref = reference(engines[2], [band_clouds[i % 8] for i in accepted], 4)
        np.testing.assert_array_equal(sessions[0].query(Q), ref.field().sdf_world(Q))

        # frames the servers number: each gets its own index, none is lost
        s2 = ca.create_session(window=2)
        both = [ca.session(s2.id), cb.session(s2.id)]
        with ThreadPoolExecutor(4) as pool:
            idx = list(pool.map(lambda i: both[i % 2].push(band_clouds[i % 8]).frame_idx, range(12)))
        assert sorted(idx) == list(range(12))
        info = both[0].info()
        assert info.frames_seen == 12 and info.frame_indices == [10, 11]


def test_a_rejected_request_changes_no_key(replicas, redis_url, band_clouds):
    with replicas() as (a, b), httpx.Client(base_url=b.url) as http, ParcoClient(a.url) as ca:
        s = ca.create_session(window=2)
        s.push(band_clouds[0], frame_idx=4)
        s.push(band_clouds[1], frame_idx=5)
        r = redis.Redis.from_url(redis_url)
        before, ttl = keys_of(redis_url), r.pttl(f"parco:s:{s.id}")
        npy = {"Content-Type": "application/x-npy"}

        def frame(points, **params):
            body = npy_bytes(np.asarray(points, np.float64))
            return http.post(f"/v1/sessions/{s.id}/frames", params=params, content=body, headers=npy)

        bad = band_clouds[2].copy()
        bad[3] = np.nan
        answers = [
            frame(bad, frame_idx=6).status_code,  # NaN
            frame(band_clouds[2], frame_idx=3).status_code,  # stale
            frame(band_clouds[2], frame_idx=5).status_code,  # a held index with other points
            frame(np.zeros((5000, 3)), frame_idx=6).status_code,  # too many points
            frame(band_clouds[2][:3], frame_idx=6).status_code,  # too few points
            frame(band_clouds[2], frame_idx=6, sensor_pose="1,2,3").status_code,  # a bad pose
            http.post(f"/v1/sessions/{s.id}/frames", content=b"junk", headers=npy).status_code,
            http.get(f"/v1/sessions/{s.id}/mesh", params={"resolution": 9999}).status_code,
            http.get(f"/v1/sessions/{s.id}").status_code,  # reading is not activity
        ]
        assert answers == [422, 409, 409, 413, 422, 422, 400, 422, 200]
        assert keys_of(redis_url) == before
        assert r.pttl(f"parco:s:{s.id}") <= ttl  # not refreshed
        assert s.push(band_clouds[2], frame_idx=6).frame_idx == 6  # a good one changes it
        assert keys_of(redis_url) != before


def test_redis_expires_sessions_and_every_replica_answers_410_with_the_reason(
    replicas, redis_url, band_clouds
):
    with (
        replicas(idle_ttl_s=3.0, tombstone_ttl_s=3.0, max_sessions=2, sweep_interval_s=0.2) as (a, b),
        ParcoClient(a.url) as ca,
        ParcoClient(b.url) as cb,
    ):
        # TTLs of seconds, with margins for a loaded machine: a request may take a second here
        r = redis.Redis.from_url(redis_url)
        s = ca.create_session()
        s.push(band_clouds[0])
        assert 0 < r.pttl(f"parco:s:{s.id}") <= 3000
        time.sleep(1.5)
        cb.session(s.id).push(band_clouds[1])  # activity on B keeps it alive for A
        time.sleep(1.5)
        assert s.info().frames_seen == 2
        time.sleep(3.5)  # idle for longer than its TTL: Redis dropped it
        for c in (ca, cb):
            with pytest.raises(GoneError) as e:
                c.session(s.id).info()
            assert e.value.reason == "idle_timeout" and "3 s without a request" in e.value.message
        time.sleep(3.2)  # the ending is forgotten too
        with pytest.raises(NotFoundError):
            cb.session(s.id).info()

        # deleted on A: gone on B; deleting again is fine
        d = ca.create_session(idle_ttl_s=30)
        d.close()
        with pytest.raises(GoneError) as e:
            cb.session(d.id).push(band_clouds[0])
        assert e.value.reason == "deleted"
        cb.session(d.id).close()

        # max_sessions=2 across replicas: the least recently used session is evicted for a new one
        first, second = ca.create_session(idle_ttl_s=30), cb.create_session(idle_ttl_s=30)
        first.push(band_clouds[0])  # second is now the least recently used
        cb.create_session(idle_ttl_s=30)
        with pytest.raises(GoneError) as e:
            ca.session(second.id).info()
        assert e.value.reason == "evicted" and "max_sessions=2" in e.value.message
        assert first.info().frames_seen == 1

        # each ending is counted once, by the replica that saw it
        def ended(reason):
            return sum(srv.service.metrics.sessions_ended.value(reason=reason) for srv in (a, b))

        assert ended("deleted") == 1 and ended("evicted") == 1 and ended("idle_timeout") == 1


def test_the_lifetime_ends_a_busy_session(replicas, band_clouds):
    lifetime = 3.0
    with replicas(idle_ttl_s=30, max_lifetime_s=lifetime) as (a, b), ParcoClient(a.url) as ca:
        t0 = time.monotonic()
        s = ca.create_session()
        # Pushed to for the first half of its lifetime (never idle), paced by the clock rather than
        # by a count of pushes, which a slow machine can stretch past the lifetime.
        pushed = 0
        while time.monotonic() - t0 < lifetime / 2:
            s.push(band_clouds[pushed % len(band_clouds)])
            pushed += 1
            time.sleep(0.1)
        assert pushed >= 2
        time.sleep(max(0.0, t0 + lifetime + 0.5 - time.monotonic()))
        with ParcoClient(b.url) as cb, pytest.raises(GoneError) as e:
            cb.session(s.id).mesh("ply", 16)
        assert e.value.reason == "max_lifetime" and "3 s" in e.value.message
