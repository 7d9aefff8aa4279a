"""Session semantics through the server: idle TTL, maximum lifetime and LRU eviction with a controlled
clock (410 with the reason), ordering under concurrent pushes, parallel sessions, and saturation
(503 / 429 with Retry-After)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from parco.clients import ConflictError, GoneError, NotFoundError, OverloadedError, ParcoClient
from parco.service.engine import Engine, load_bundle


def metric(url: str, line_start: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    for line in text.splitlines():
        if line.startswith(line_start + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_idle_ttl_lifetime_eviction_and_tombstones(live_server, band_clouds):
    with (
        live_server(
            idle_ttl_s=10, max_lifetime_s=100, max_sessions=2, tombstone_ttl_s=50, sweep_interval_s=3600
        ) as srv,
        ParcoClient(srv.url) as c,
    ):
        clock = srv.clock
        # idle TTL: a failed request does not keep a session alive, a successful one does
        a = c.create_session()
        a.push(band_clouds[0], frame_idx=5)
        clock.advance(9)
        with pytest.raises(ConflictError):
            a.push(band_clouds[1], frame_idx=3)  # stale: rejected, so not activity
        clock.advance(1.5)
        with pytest.raises(GoneError) as e:
            a.info()
        assert e.value.reason == "idle_timeout" and "10 s without a request" in e.value.message
        with pytest.raises(GoneError):
            a.push(band_clouds[1])
        a.close()  # ending an ended session is fine

        # a per-session TTL
        b = c.create_session(idle_ttl_s=30)
        assert b.info().idle_ttl_s == 30
        clock.advance(20)
        b.push(band_clouds[0])  # still alive at 20 s of 30
        info = b.info()
        assert info.expires_at > info.last_used_at

        # LRU eviction at max_sessions = 2: the least recently used idle session goes
        d = c.create_session()
        clock.advance(1)
        b.push(band_clouds[1])  # b used after d: d is now the LRU
        e_ = c.create_session()
        with pytest.raises(GoneError) as e:
            d.info()
        assert e.value.reason == "evicted" and "max_sessions=2" in e.value.message
        assert b.info().frames_held == 2 and e_.info().frames_held == 0

        # maximum lifetime, however active the session is
        for _ in range(8):
            clock.advance(9)
            b.push(band_clouds[2])
        clock.advance(9)  # 102 s after b's creation
        with pytest.raises(GoneError) as e:
            b.info()
        assert e.value.reason == "max_lifetime" and "100 s" in e.value.message

        # tombstones are forgotten after tombstone_ttl_s: then the id is unknown
        clock.advance(51)
        with pytest.raises(NotFoundError):
            b.info()
        assert metric(srv.url, 'parco_sessions_ended_total{reason="evicted"}') == 1
        assert metric(srv.url, 'parco_sessions_ended_total{reason="idle_timeout"}') >= 1
        assert metric(srv.url, 'parco_sessions_ended_total{reason="max_lifetime"}') == 1
        assert metric(srv.url, "parco_sessions_created_total") == 4


def test_concurrent_pushes_keep_frames_in_order(server, band_clouds):
    with ParcoClient(server.url, max_retries=0) as c, ThreadPoolExecutor(8) as pool:
        s = c.create_session()
        order = list(np.random.default_rng(0).permutation(24))

        def push(i):
            try:
                return "ok", s.push(band_clouds[i % 8], frame_idx=int(i)).frame_idx
            except ConflictError:
                return "stale", int(i)

        results = list(pool.map(push, order))
        info = s.info()
        accepted = [i for kind, i in results if kind == "ok"]
        assert all(kind in ("ok", "stale") for kind, _ in results)
        assert info.last_frame_idx == 23  # the largest index can never be stale
        assert info.frame_indices == sorted(accepted)[-4:]  # applied in increasing order, the last 4 held
        assert info.frames_seen == len(accepted) == len(set(accepted))

        # without indices the server numbers them: every push gets its own, none lost
        s2 = c.create_session(window=2)
        idx = list(pool.map(lambda i: s2.push(band_clouds[i % 8]).frame_idx, range(12)))
        assert sorted(idx) == list(range(12))
        info = s2.info()
        assert info.frames_seen == 12 and info.frame_indices == [10, 11]
        s.close()
        s2.close()


def test_parallel_sessions_do_not_mix(server, service_engine, band_clouds):
    rng = np.random.default_rng(2)
    q = rng.uniform(-0.2, 0.2, (300, 3)) + np.array([0.0, 0.0, 0.12])
    plans = [[band_clouds[(k + j) % 8] for j in range(3)] for k in range(4)]
    with ParcoClient(server.url) as c:
        sessions = [c.create_session(window=3) for _ in plans]

        def run(k):
            for f, cloud in enumerate(plans[k]):
                sessions[k].push(cloud, frame_idx=f)
            return sessions[k].query(q), sessions[k].mesh(format="ply", resolution=16)

        with ThreadPoolExecutor(4) as pool:
            out = list(pool.map(run, range(4)))
        for k, (d, _) in enumerate(out):
            st = service_engine.stream(None, 3)
            for cloud in plans[k]:
                st.add_frame(cloud)
            np.testing.assert_allclose(d, st.field().sdf_world(q), atol=1e-6)
        assert len({m for _, m in out}) == 4  # four different windows, four different meshes
        for s in sessions:
            s.close()


class GatedEngine(Engine):
    """Holds every encode until ``gate`` opens, so a test decides when requests pile up."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.gate, self.entered = threading.Event(), threading.Event()

    def encode_prepared(self, frame):
        self.entered.set()
        assert self.gate.wait(20), "the test never opened the gate"
        return super().encode_prepared(frame)

    def hold(self) -> None:
        self.gate.clear()
        self.entered.clear()


class GatedMeshEngine(Engine):
    """Holds every mesh until ``gate`` opens; pushes (encodes) go through."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.gate, self.entered = threading.Event(), threading.Event()

    def mesh(self, *args, **kwargs):
        self.entered.set()
        assert self.gate.wait(20), "the test never opened the gate"
        return super().mesh(*args, **kwargs)


@pytest.fixture(scope="module")
def gated_engine(service_bundle):
    e = GatedEngine(load_bundle(service_bundle))
    yield e
    e.gate.set()
    e.close()


def wait_until(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_saturation_answers_503_and_429_with_retry_after(live_server, gated_engine, band_clouds):
    cloud, eng = band_clouds[0], gated_engine
    with (
        live_server(engine=eng, max_frames_in_flight=1, retry_after_s=2) as srv,
        ParcoClient(srv.url, max_retries=0) as c,
        ThreadPoolExecutor(2) as pool,
    ):
        a, b = c.create_session(), c.create_session()
        eng.hold()
        fut = pool.submit(a.push, cloud)
        assert eng.entered.wait(10)  # a's push is inside the encoder: the one admission slot is taken
        with pytest.raises(OverloadedError) as e:
            b.push(cloud)
        eng.gate.set()
        assert fut.result().frame_idx == 0
        assert e.value.status_code == 503 and e.value.retry_after == 2.0
        assert "max_frames_in_flight=1" in e.value.message
        assert b.info().frames_held == 0 and b.push(cloud).frame_idx == 0  # free again
        assert metric(srv.url, 'parco_rejected_total{reason="busy"}') == 1

    with (
        live_server(engine=eng, max_pending_per_session=1, retry_after_s=1) as srv,
        ParcoClient(srv.url, max_retries=0) as c,
        ParcoClient(srv.url, max_retries=2) as patient,
        ThreadPoolExecutor(2) as pool,
    ):
        a = c.create_session()
        eng.hold()
        fut = pool.submit(a.push, cloud, 0)
        assert eng.entered.wait(10)
        with pytest.raises(OverloadedError) as e:
            a.push(cloud, frame_idx=1)
        assert e.value.status_code == 429 and e.value.retry_after == 1.0
        assert "max_pending_per_session=1" in e.value.message
        # the patient client retries its idempotent push after Retry-After, and then it goes through
        rejected = srv.service.metrics.rejected
        t0 = time.monotonic()
        fut2 = pool.submit(patient.session(a.id).push, cloud, 2)
        wait_until(lambda: rejected.value(reason="session_busy") == 2)
        eng.gate.set()
        assert fut.result().frame_idx == 0
        assert fut2.result().frame_idx == 2 and time.monotonic() - t0 >= 0.9
        assert a.info().frame_indices == [0, 2]


def test_readiness_before_and_after_loading(live_server, tmp_path):
    with live_server(engine=None, model_dir=tmp_path / "missing") as srv:
        deadline = time.monotonic() + 10
        while srv.service.load_error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        r = httpx.get(f"{srv.url}/readyz")
        assert r.status_code == 503 and r.headers["retry-after"] and "failed to load" in r.json()["detail"]
        assert "missing manifest.json" in r.json()["detail"]
        assert httpx.get(f"{srv.url}/healthz").status_code == 503
        assert httpx.post(f"{srv.url}/v1/sessions").status_code == 503
        assert metric(srv.url, "parco_model_loaded") == 0

    with live_server(engine=None) as srv, ParcoClient(srv.url) as c:  # loads the bundle in the lifespan
        c.wait_ready(timeout=30)
        assert httpx.get(f"{srv.url}/readyz").json()["model_id"].startswith("parco-")
        assert metric(srv.url, "parco_model_loaded") == 1
        assert c.health() == {"status": "ok"}


def test_api_key(live_server):
    from parco.clients import AuthenticationError

    with live_server(api_key="s3cret") as srv:
        with ParcoClient(srv.url, api_key="wrong") as c, pytest.raises(AuthenticationError) as e:
            c.create_session()
        assert e.value.status_code == 401 and "Bearer" in e.value.message
        with ParcoClient(srv.url, api_key="s3cret") as c:
            assert c.create_session().info().frames_held == 0
        assert httpx.get(f"{srv.url}/healthz").status_code == 200  # probes stay open
        assert httpx.get(f"{srv.url}/v1/model").status_code == 401


def test_meshes_that_fill_every_answer_slot_do_not_hold_back_pushes(live_server, service_bundle, band_clouds):
    """Two lanes: a mesh holding the one answer slot (and a worker) leaves pushes their own slots and
    threads, so other sessions' frames still go in at once, while another mesh is refused 503."""
    eng = GatedMeshEngine(load_bundle(service_bundle))
    try:
        with (
            live_server(engine=eng, max_in_flight=1, workers=1, retry_after_s=1) as srv,
            ParcoClient(srv.url, max_retries=0) as c,
            ThreadPoolExecutor(1) as pool,
        ):
            a, b = c.create_session(), c.create_session()
            a.push(band_clouds[0])
            b.push(band_clouds[0])
            fut = pool.submit(a.mesh, "ply", 16)
            assert eng.entered.wait(10)  # a's mesh holds the answers lane
            t0 = time.monotonic()
            assert [b.push(band_clouds[k]).frame_idx for k in (1, 2, 3)] == [1, 2, 3]
            assert time.monotonic() - t0 < 5  # not behind the held mesh (it waits up to 20 s)
            with pytest.raises(OverloadedError) as e:
                b.mesh("ply", 16)
            assert e.value.status_code == 503 and "max_in_flight=1" in e.value.message
            eng.gate.set()
            assert fut.result()[:3] == b"ply"
            assert b.info().frames_seen == 4 and b.mesh("ply", 16)[:3] == b"ply"
    finally:
        eng.gate.set()
        eng.close()
