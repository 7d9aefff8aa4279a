"""Cooperative cancellation (``service/engine/cancel.py``): a read whose client has gone stops at the
engine's next checkpoint, keeps the views it finished for the next request, and changes nothing else."""

from __future__ import annotations

import threading
import time

import grpc
import httpx
import numpy as np
import pytest

import parco.service.engine.engine as engine_module
from parco.service.engine import Engine, EngineConfig, WorkCancelledError
from parco.service.engine.cancel import cancellable
from parco.service.engine.refine import RefineConfig
from parco.service.engine.siren import BlockPool
from parco.v1 import reconstruction_pb2 as pb
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

# one view after another (view_workers=1), so "the first view refined" is well defined
CFG = EngineConfig(
    workers=1,
    view_workers=1,
    encoder_threads=1,
    refine=RefineConfig(steps=10, reference_points=128, guard_resolution=16),
    views=3,
    blend=2,
)


@pytest.fixture(scope="module")
def engine(service_bundle):
    e = Engine.load(service_bundle, CFG)
    yield e
    e.close()


def _count_refinements(monkeypatch, after=None):
    """Count ``refine_path`` calls; ``after(n)`` runs after the n-th."""
    calls = []
    original = engine_module.refine_path

    def counted(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(1)
        if after is not None:
            after(len(calls))
        return out

    monkeypatch.setattr(engine_module, "refine_path", counted)
    return calls


def _stream(engine, clouds):
    s = engine.stream()
    for c in clouds:
        s.add_frame(c)
    return s


def test_cancelled_work_stops_at_a_checkpoint_and_keeps_the_views_it_finished(
    engine, band_clouds, monkeypatch
):
    gone = threading.Event()
    calls = _count_refinements(monkeypatch, after=lambda n: gone.set() if n == 1 else None)
    stream = _stream(engine, band_clouds[:3])
    with cancellable(gone), pytest.raises(WorkCancelledError, match="withdrawn"):
        stream.mesh(resolution=16)
    assert len(calls) == 1  # the first view was refined, then the work stopped
    rec = stream.mesh(resolution=16)  # the next request: only the two views left are refined
    assert len(calls) == 3
    fresh = _stream(engine, band_clouds[:3])
    x = np.random.default_rng(0).uniform(-0.4, 0.4, (128, 3)).astype(np.float32)
    np.testing.assert_array_equal(stream.field().sdf(x), fresh.field().sdf(x))  # the same surface
    assert rec.residual == fresh.residual()

    with cancellable(gone), pytest.raises(WorkCancelledError):  # gone before it starts: nothing is done
        _stream(engine, band_clouds[1:4]).mesh(resolution=16)
    assert len(calls) == 3 + 3  # ``fresh`` above refined its three
    with cancellable(gone), pytest.raises(WorkCancelledError):
        engine.reconstruct(band_clouds[:3], resolution=16)
    with cancellable(threading.Event()):  # an event never set changes nothing
        assert engine.reconstruct(band_clouds[:3], resolution=16).residual == rec.residual


def test_block_pool_each_lets_every_item_end_before_it_raises():
    pool = BlockPool(2)
    ended = threading.Event()

    def task(i: int) -> int:
        if i == 0:
            raise RuntimeError("first")
        time.sleep(0.2)
        ended.set()
        return i

    try:
        with pytest.raises(RuntimeError, match="first"):
            pool.each(task, [0, 1])
        assert ended.is_set()  # nothing of the call runs on after it
    finally:
        pool.close()


def _blocking_first_refinement(monkeypatch):
    """``refine_path`` whose first call waits for ``release`` (so a client can give up meanwhile)."""
    release, started = threading.Event(), threading.Event()

    def after(n: int) -> None:
        if n == 1:
            started.set()
            assert release.wait(30)

    return _count_refinements(monkeypatch, after), release, started


def _count_499(metrics: str) -> int:
    from parco.bench.loadtest import count_499

    return count_499(metrics).get("/v1/sessions/{session_id}/mesh", 0)


def test_a_mesh_whose_client_goes_while_it_runs_stops_and_its_views_are_kept(
    live_server, engine, band_clouds, monkeypatch
):
    calls, release, started = _blocking_first_refinement(monkeypatch)
    with live_server(engine=engine, views=3, blend=2) as srv, httpx.Client(base_url=srv.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        for c in band_clouds[:3]:
            assert http.post(f"/v1/sessions/{sid}/frames", json={"points": c.tolist()}).is_success
        before = http.get(f"/v1/sessions/{sid}").json()
        with pytest.raises(httpx.ReadTimeout):
            http.get(f"/v1/sessions/{sid}/mesh", params={"resolution": 16}, timeout=1.0)
        assert started.is_set()  # it timed out while its mesh ran
        time.sleep(0.5)  # a few polls: the server notices the closed connection
        release.set()
        deadline = time.monotonic() + 30
        while _count_499(http.get("/metrics").text) < 1:
            assert time.monotonic() < deadline, "the abandoned mesh was not counted as 499"
            time.sleep(0.05)
        assert len(calls) == 1  # stopped before the second view
        assert http.get(f"/v1/sessions/{sid}").json() == before
        r = http.get(f"/v1/sessions/{sid}/mesh", params={"resolution": 16})
        assert r.status_code == 200 and r.headers["parco-views"] == "3"
        assert len(calls) == 3  # the first view was kept: two more refined, not three


def test_a_cancelled_grpc_call_stops_its_work(live_server, engine, band_clouds, monkeypatch):
    calls, release, started = _blocking_first_refinement(monkeypatch)
    with live_server(engine=engine, views=3, blend=2, grpc=True, grpc_port=0) as srv:
        http = httpx.Client(base_url=srv.url, timeout=60)
        sid = http.post("/v1/sessions").json()["id"]
        for c in band_clouds[:3]:
            assert http.post(f"/v1/sessions/{sid}/frames", json={"points": c.tolist()}).is_success
        channel = grpc.insecure_channel(f"127.0.0.1:{srv.app.state.grpc.port}")
        stub = pb_grpc.ReconstructionServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            stub.GetMesh(pb.GetMeshRequest(session_id=sid, resolution=16), timeout=1.0)
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED and started.is_set()
        cancelled = 'route="/parco.v1.ReconstructionService/GetMesh",status="CANCELLED"'
        deadline = time.monotonic() + 30
        while cancelled not in http.get("/metrics").text:  # the server's side of the call was cancelled
            assert time.monotonic() < deadline, "the server did not see the call cancelled"
            time.sleep(0.05)
        release.set()
        # The session's next request waits until the cancelled work has ended (the session's lock).
        assert http.get(f"/v1/sessions/{sid}/points").status_code == 200
        assert len(calls) == 1  # it stopped before the second view
        http.close()
        m = stub.GetMesh(pb.GetMeshRequest(session_id=sid, resolution=16), timeout=60)
        assert m.residual.views == 3 and len(calls) == 3
        channel.close()
