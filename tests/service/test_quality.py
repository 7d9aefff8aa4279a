"""A request's test-time quality (``Engine.quality``, the ``views`` and ``blend`` parameters): fewer views
or less blending than the server's, for a faster answer; never more; the same surface an engine of that
many views serves; each view of a window refined once whatever the qualities asked for."""

from __future__ import annotations

import dataclasses

import grpc
import httpx
import numpy as np
import pytest

import parco.service.engine.engine as engine_module
import parco.service.engine.stream as stream_module
from parco.clients import InvalidRequestError, ParcoClient, ParcoGrpcClient
from parco.service.engine import Engine, EngineConfig, InvalidQualityError, Quality
from parco.service.engine.refine import RefineConfig
from parco.v1 import reconstruction_pb2 as pb
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

GUARD = RefineConfig(steps=10, reference_points=128, guard_resolution=16)
CFG = EngineConfig(workers=1, encoder_threads=1, refine=GUARD, views=3, blend=2)


@pytest.fixture(scope="module")
def engine(service_bundle):
    e = Engine.load(service_bundle, CFG)
    yield e
    e.close()


def test_quality_is_the_engines_unless_a_request_asks_for_less(engine):
    assert engine.default_quality == engine.quality() == Quality(3, 2)
    assert engine.quality(views=1) == Quality(1, 1)  # one view: nothing to blend
    assert engine.quality(views=2) == Quality(2, 2)
    assert engine.quality(blend=1) == Quality(3, 1)
    assert engine.quality(views=np.int64(2), blend=1) == Quality(2, 1)
    for kwargs, what in (
        ({"views": 4}, "views"),  # more than the engine's own
        ({"views": 0}, "views"),
        ({"views": True}, "views"),
        ({"views": 1.0}, "views"),
        ({"blend": 3}, "blend"),
        ({"blend": 0}, "blend"),
    ):
        with pytest.raises(InvalidQualityError, match=f"^{what} must be a whole number between 1 and") as e:
            engine.quality(**kwargs)
        assert e.value.what == what
    assert "between 1 and 3 (this server's views), got 4" in str(_error(engine, views=4))
    with pytest.raises(InvalidQualityError, match="views must be"):  # however the quality was made
        engine.reconstruct([np.zeros((300, 3))], quality=Quality(4, 1))
    # A blend beyond the views asked for is the views, as the engine's setting is.
    assert Engine(engine.bundle, dataclasses.replace(CFG, views=1)).default_quality == Quality(1, 1)


def _error(engine, **kwargs):
    try:
        engine.quality(**kwargs)
    except InvalidQualityError as e:
        return e
    raise AssertionError("no error")


def test_fewer_views_serve_what_an_engine_of_that_many_views_serves(service_bundle, engine, band_clouds):
    """Per quality, the stream's field and the stateless reconstruction are bit for bit those of an
    engine configured with that many views and that blend."""
    stream = engine.stream()
    for c in band_clouds[:3]:
        stream.add_frame(c)
    x = np.random.default_rng(0).uniform(-0.4, 0.4, (256, 3)).astype(np.float32)
    for q in (Quality(1, 1), Quality(2, 1), Quality(3, 1), Quality(2, 2), Quality(3, 2)):
        other = Engine.load(service_bundle, dataclasses.replace(CFG, views=q.views, blend=q.blend))
        try:
            ref = other.stream()
            for c in band_clouds[:3]:
                ref.add_frame(c)
            np.testing.assert_array_equal(stream.field(q).sdf(x), ref.field().sdf(x), err_msg=str(q))
            got, want = stream.residual(q), ref.residual()
            assert got == want and got.views == q.views, q
            rec = engine.reconstruct(band_clouds[:3], resolution=16, quality=q)
            assert rec.residual == other.reconstruct(band_clouds[:3], resolution=16).residual
        finally:
            other.close()


def test_each_view_of_a_window_is_refined_once_whatever_the_qualities(engine, band_clouds, monkeypatch):
    refined = []
    original = engine_module.refine_path
    monkeypatch.setattr(engine_module, "refine_path", lambda *a, **k: refined.append(1) or original(*a, **k))
    stream = engine.stream()
    for c in band_clouds[:2]:
        stream.add_frame(c)
    one = stream.field(Quality(1, 1))
    assert len(refined) == 1
    served = stream.field()  # the engine's three views: two more refined, the first reused
    assert len(refined) == 3
    assert stream.field(Quality(1, 1)) is one and stream.field() is served
    two = stream.field(Quality(2, 1))
    assert len(refined) == 3  # both views were refined already
    assert two.view in (0, 1) and stream.residual(Quality(2, 1)).views == 2
    # At most QUALITIES_KEPT products per window, the most recently asked for.
    assert stream._window is not None
    assert (
        list(stream._window.served)
        == [Quality(1, 1), Quality(3, 2), Quality(2, 1)][-stream_module.QUALITIES_KEPT :]
    )
    stream.add_frame(band_clouds[2])  # a new window: refined anew
    stream.field(Quality(1, 1))
    assert len(refined) == 4


def test_quality_over_http_grpc_and_both_clients(service_bundle, live_server, engine, band_clouds):
    """``views`` / ``blend`` query parameters (and gRPC fields) reach the engine, are reported back, and a
    request for more than the server's own is a 422 naming the parameter that changes nothing."""
    with live_server(engine=engine, views=3, blend=2, grpc=True, grpc_port=0) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            sid = http.post("/v1/sessions").json()["id"]
            for c in band_clouds[:3]:
                assert http.post(f"/v1/sessions/{sid}/frames", json={"points": c.tolist()}).is_success
            path = f"/v1/sessions/{sid}"
            before = http.get(path).json()
            default = http.get(f"{path}/mesh", params={"resolution": 16, "format": "ply"})
            assert (default.headers["parco-views"], default.headers["parco-blend"]) in (
                ("3", "2"),
                ("3", "1"),
            )
            fast = http.get(f"{path}/mesh", params={"resolution": 16, "format": "ply", "views": 1})
            assert (fast.headers["parco-views"], fast.headers["parco-blend"], fast.headers["parco-view"]) == (
                "1",
                "1",
                "0",
            )
            for params, slug, text in (
                ({"views": 4}, "invalid-views", "views must be a whole number between 1 and 3"),
                ({"views": 0}, "invalid-views", "got 0"),
                ({"blend": 3}, "invalid-blend", "blend must be a whole number between 1 and 2"),
            ):
                for r in (
                    http.get(f"{path}/mesh", params={"resolution": 16, **params}),
                    http.get(f"{path}/sdf", params={"resolution": 16, **params}),
                    http.post(f"{path}/sdf", params=params, json={"points": band_clouds[0][:5].tolist()}),
                    http.post("/v1/reconstruct", params=params, json=[band_clouds[0].tolist()]),
                ):
                    assert r.status_code == 422, r.text
                    assert r.json()["type"].endswith(slug) and text in r.json()["detail"], r.text
            r = http.get(f"{path}/mesh", params={"views": "many"})
            assert r.status_code == 422 and "views" in r.text
            assert http.get(path).json() == before  # the refused requests changed nothing
            again = http.get(f"{path}/mesh", params={"resolution": 16, "format": "ply"})
            assert again.content == default.content  # the default's surface, not the last one asked for
            q = http.post(f"{path}/sdf", params={"views": 1}, json={"points": band_clouds[0][:5].tolist()})
            assert q.json()["residual"]["views"] == 1 and q.headers["parco-views"] == "1"
            grid = http.get(f"{path}/sdf", params={"resolution": 16, "views": 2, "blend": 1})
            assert grid.status_code == 200 and grid.headers["parco-views"] == "2"
            rec = http.post(
                "/v1/reconstruct",
                params={"views": 2, "resolution": 16},
                json=[c.tolist() for c in band_clouds[:3]],
            )
            assert rec.status_code == 200 and rec.headers["parco-views"] == "2"
            model = http.get("/v1/model").json()
            assert (model["views"], model["blend"]) == (3, 2)

        with ParcoClient(srv.url, max_retries=0) as c:
            s = c.session(sid)
            _, info = s.mesh_with_info("ply", 16, views=1)
            assert (info.views, info.blend, info.view) == (1, 1, 0)
            _, info = s.mesh_with_info("ply", 16)
            assert info.views == 3
            ref = engine.stream()
            for cloud in band_clouds[:3]:
                ref.add_frame(cloud)
            pts = band_clouds[0][:5]
            want = ref.field(Quality(1, 1)).sdf_world(pts, ref.center)
            np.testing.assert_allclose(s.query(pts, views=1), want, atol=1e-6)
            with pytest.raises(InvalidRequestError, match="views must be a whole number"):
                s.mesh(views=4)
            grid, _, _ = s.sdf_grid(16, views=1)
            assert grid.shape == (16, 16, 16)
            _, info = c.reconstruct_with_info(band_clouds[:3], resolution=16, views=1)
            assert info.views == 1

        target = f"127.0.0.1:{srv.app.state.grpc.port}"
        with ParcoGrpcClient(target, timeout=60, max_retries=0) as g:
            gs = g.session(sid)
            _, info = gs.mesh_with_info("ply", 16, views=1)
            assert (info.views, info.blend) == (1, 1)
            _, info = gs.mesh_with_info("ply", 16)
            assert info.views == 3
            with pytest.raises(InvalidRequestError, match="blend must be a whole number"):
                gs.mesh(blend=3)
            with gs.stream(mesh_every=1, resolution=16, format="ply", views=1) as st:
                st.push(band_clouds[3])
                _, info = st.mesh_with_info("ply", 16, views=2, blend=1)
                assert (info.views, info.blend) == (2, 1)
            assert st.meshes and st.meshes[0][1].views == 1
            _, info = g.reconstruct_with_info(band_clouds[:3], resolution=16, views=2)
            assert info.views == 2

        channel = grpc.insecure_channel(target)
        stub = pb_grpc.ReconstructionServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            stub.GetMesh(pb.GetMeshRequest(session_id=sid, resolution=16, views=4), timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "between 1 and 3" in e.value.details()
        opened = iter(
            [
                pb.StreamFramesRequest(
                    open=pb.StreamOpen(session_id=sid, mesh_every=1, mesh=pb.GetMeshRequest(views=9))
                )
            ]
        )
        with pytest.raises(grpc.RpcError) as e:
            list(stub.StreamFrames(opened, timeout=30))  # refused before the stream opens
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "views must be" in e.value.details()
        channel.close()
