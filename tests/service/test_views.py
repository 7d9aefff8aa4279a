"""Test-time views (``service/engine/views.py``): the window turned, encoded and refined in several
orientations, the view that explains the newest frame best served, in the window's own frame."""

from __future__ import annotations

import argparse
import dataclasses

import httpx
import numpy as np
import pytest

from parco.clients import ParcoClient
from parco.service.cli import add_parser, settings_from_args
from parco.service.engine import Engine, EngineConfig
from parco.service.engine.refine import RefineConfig
from parco.service.engine.views import MAX_VIEWS, view_rotations
from parco.service.settings import Settings

# blend=1: the views' tests are about the view served; the blend's tests set it.
CFG = EngineConfig(workers=1, encoder_threads=1, refine=RefineConfig(steps=10, reference_points=128), blend=1)


@pytest.fixture(scope="module")
def engines(service_bundle):
    one, three = (Engine.load(service_bundle, dataclasses.replace(CFG, views=v)) for v in (1, 3))
    yield one, three
    one.close()
    three.close()


def test_view_rotations_are_proper_seeded_and_start_with_the_identity():
    r = view_rotations(5)
    assert r.shape == (5, 3, 3)
    np.testing.assert_array_equal(r[0], np.eye(3))
    for m in r:
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m) == pytest.approx(1.0)
    assert np.abs(r[1:] - np.eye(3)).max() > 0.1  # the other views are turned
    np.testing.assert_array_equal(view_rotations(5), r)  # the same engine, the same views
    np.testing.assert_array_equal(view_rotations(3), r[:3])  # fewer views: a prefix of the same set
    for bad in (0, MAX_VIEWS + 1):
        with pytest.raises(ValueError, match="views must be between"):
            view_rotations(bad)


def _view(engine: Engine, frames, v: int, refine: bool = True):
    """View ``v`` of a prepared window, made by hand: its frames turned by R_v, encoded, refined."""
    r = engine.rotations[v].astype(np.float32)
    turned = [dataclasses.replace(f, points=f.points @ r.T) for f in frames]
    f = engine.field(engine.aggregate(engine.encode_frames(turned)), frames[-1].center, v)
    return f.refine_to(frames[-1]) if refine else f


def test_a_turned_view_answers_in_the_window_frame(engines, band_clouds):
    _, e = engines
    frames = e.prepare_window(band_clouds[:3])
    f = _view(e, frames, 2, refine=False)
    r = e.rotations[2]
    h = e.frame.half_extent
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5 * h, 0.5 * h, (200, 3)).astype(np.float32)  # inside the cube in both frames
    np.testing.assert_allclose(f.sdf(x), f.sdf_local(x @ r.T.astype(np.float32)), atol=1e-5)

    # The gradient is the window frame's, inside and beyond the view's cube (the corners).
    corners = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1]], np.float32) * 0.98 * h
    for pts in (x[:20], corners):
        val, grad = f.sdf_and_grad(pts)
        np.testing.assert_allclose(val, f.sdf(pts), atol=1e-6)
        eps = 1e-3
        for k in range(3):
            d = np.zeros(3, np.float32)
            d[k] = eps
            numeric = (f.sdf(pts + d).astype(np.float64) - f.sdf(pts - d)) / (2 * eps)
            np.testing.assert_allclose(grad[:, k], numeric, atol=2e-2, rtol=2e-2)

    # Beyond the view's cube the field is at least the distance to it: no surface is invented there.
    y = corners.astype(np.float64) @ r.T
    beyond = np.linalg.norm(np.maximum(np.abs(y) - h, 0), axis=1)
    assert (beyond > 0).any()
    assert (f.sdf(corners) >= beyond - 1e-6).all()

    # The mesh is made in the view's cube and turned back: it lies on the field's zero level set and
    # its normals are the window frame's gradient directions.
    rec = e.mesh(f, resolution=32)
    assert not rec.is_empty
    verts = e.frame.to_model(rec.mesh.vertices, np.asarray(rec.center))
    voxel = 2 * h / 31
    inner = np.abs(verts.astype(np.float64) @ r.T).max(axis=1) < h - voxel  # not the cube's cut faces
    assert inner.sum() > 100
    assert np.abs(f.sdf(verts[inner])).max() < 0.5 * voxel
    cos = np.sum(rec.mesh.vertex_normals[inner] * f.normals(verts[inner]), axis=1)
    assert np.median(cos) > 0.99


def test_the_engine_serves_the_view_that_fits_the_newest_frame_best(engines, band_clouds):
    one, three = engines
    clouds = band_clouds[:3]
    frames = three.prepare_window(clouds)
    by_hand = [three.residual(_view(three, frames, v), frames[-1]).median_mm for v in range(3)]
    assert len(set(np.round(by_hand, 6))) > 1  # the views differ: the choice means something

    rec = three.reconstruct(clouds, resolution=24)
    assert rec.residual.view == int(np.argmin(by_hand))
    assert rec.residual.median_mm == pytest.approx(min(by_hand), abs=1e-6)
    assert rec.residual.to_dict()["view"] == rec.residual.view
    assert "views" in rec.timings

    # One view is the window as sent, exactly the single-view engine, and never worse than it.
    single = one.reconstruct(clouds, resolution=24)
    assert single.residual.view == 0 and "views" not in single.timings
    assert single.residual.median_mm == pytest.approx(by_hand[0], abs=1e-6)
    assert rec.residual.median_mm <= single.residual.median_mm

    # A stream of the same frames serves the same view and the same surface.
    stream = three.stream(window=3)
    for c in clouds:
        stream.add_frame(c)
    got = stream.mesh(24)
    assert got.residual.view == rec.residual.view
    np.testing.assert_allclose(got.mesh.vertices, rec.mesh.vertices, atol=1e-5)


def test_a_view_whose_surface_has_no_hole_is_served_only_when_every_view_has_none(
    service_bundle, band_clouds, monkeypatch
):
    import parco.service.engine.engine as engine_module

    guarded = dataclasses.replace(CFG, views=3, refine=dataclasses.replace(CFG.refine, guard_resolution=16))
    e = Engine.load(service_bundle, guarded)
    try:
        genus = {v: 1 for v in range(3)}  # what the patched guard measures of each view's surface
        monkeypatch.setattr(engine_module.SDFField, "_topology", lambda self, p, r: (genus[self.view], 1))
        frames = e.prepare_window(band_clouds[:3])
        residuals = [e.residual(_view(e, frames, v), frames[-1]).median_mm for v in range(3)]
        best = int(np.argmin(residuals))

        def served() -> int:
            rec = e.reconstruct(band_clouds[:3], resolution=16)
            assert rec.residual.refinement == "applied"  # the same topology before and after: kept
            return rec.residual.view

        assert served() == best  # every view has a hole: the closest to the newest frame
        genus[best] = 0
        others = [v for v in range(3) if v != best]
        assert served() == min(others, key=lambda v: residuals[v])  # the closest with a hole wins
        genus.update({v: 0 for v in others})
        assert served() == best  # none has a hole: the closest again
        genus.update({v: 2 for v in others})  # a contact's extra handle is a hole too
        assert served() == min(others, key=lambda v: residuals[v])
    finally:
        e.close()


def test_views_is_a_setting_reported_and_served_over_http(
    service_bundle, live_server, band_clouds, monkeypatch
):
    for bad in (0, MAX_VIEWS + 1):
        with pytest.raises(ValueError, match="views"):
            Settings(model_dir=service_bundle, views=bad)
    p = argparse.ArgumentParser(prog="parco")
    add_parser(p.add_subparsers(dest="command"))
    assert settings_from_args(p.parse_args(["serve", "--views", "1"])).views == 1
    monkeypatch.setenv("PARCO_VIEWS", "5")
    assert Settings().views == 5
    model, info, expected = _served_over_http(
        service_bundle, live_server, band_clouds[:3], dataclasses.replace(CFG, views=3), views=3
    )
    assert model["views"] == 3
    assert info.view == expected.view
    assert info.residual_median_mm == pytest.approx(expected.median_mm, abs=1e-3)


def _served_over_http(service_bundle, live_server, clouds, cfg: EngineConfig, **settings):
    """A live server on an engine of ``cfg``: its /v1/model, the facts of a session's mesh of ``clouds``
    (24^3) and the residual the engine itself gives the same window."""
    engine = Engine.load(service_bundle, cfg)
    try:
        with live_server(engine=engine, **settings) as srv, ParcoClient(srv.url) as c:
            with httpx.Client(base_url=srv.url) as http:
                model = http.get("/v1/model").json()
            s = c.create_session()
            for cloud in clouds:
                s.push(cloud)
            _, info = s.mesh_with_info("ply", 24)
            return model, info, engine.reconstruct(clouds, resolution=24).residual
    finally:
        engine.close()


def test_prepare_holds_out_points_the_model_never_sees(engines, band_clouds):
    _, e = engines
    cloud = band_clouds[0]
    frame = e.prepare(cloud)
    n = e.points_per_frame
    assert frame.n_inside > n and frame.held_out is not None  # the camera's cloud has more than N
    assert len(frame.held_out) == min(n, frame.n_inside - n)
    seen = {tuple(p) for p in frame.points.round(6)}
    assert not any(tuple(p) in seen for p in frame.held_out.round(6))  # disjoint from the model's N
    again = e.prepare(cloud)
    np.testing.assert_array_equal(again.held_out, frame.held_out)  # the same cloud, the same points
    few = e.prepare(cloud[: n // 2])
    assert few.held_out is None  # nothing left over: every point is the model's


def test_a_fit_needs_the_held_out_points_too(engines, band_clouds):
    """A surface that passes through the N points it was given but not through the rest of the cloud
    (how a refinement can wrap a blob of points) is not a fit."""
    _, e = engines
    frames = e.prepare_window(band_clouds[:2])
    f = e.field(e.aggregate(e.encode_frames(frames)), frames[-1].center)
    mesh = e.mesh(f, resolution=32)
    on = e.frame.to_model(mesh.mesh.vertices, f.center)
    on = on[np.abs(on).max(axis=1) < 0.8 * e.frame.half_extent][:200]  # the surface, not the cube's faces
    assert len(on) > 50
    off = on + 0.2 * f.normals(on).astype(np.float32)  # 3 cm off the surface
    on_surface = dataclasses.replace(frames[-1], points=on.astype(np.float32), held_out=None)
    r = e.residual(f, on_surface)
    assert r.fits and r.held_out_median_mm is None and "held_out_median_mm" not in r.to_dict()
    missed = dataclasses.replace(on_surface, held_out=off.astype(np.float32))
    r = e.residual(f, missed)
    assert r.median_mm < 1.0 and r.held_out_median_mm > e.cfg.residual_alarm_mm and not r.fits
    assert r.to_dict()["held_out_median_mm"] == round(r.held_out_median_mm, 3)
    # the guard weighs a refinement at the points it fitted to, as before
    assert e.residual(f, missed, f.params).fits


def test_a_stream_encodes_each_new_frame_once_per_view(engines, band_clouds, monkeypatch):
    _, e = engines
    stream = e.stream(window=3)
    for c in band_clouds[:3]:
        stream.add_frame(c)
    stream.field()
    calls = []
    original = Engine.encode_prepared
    monkeypatch.setattr(Engine, "encode_prepared", lambda self, f: calls.append(1) or original(self, f))
    stream.add_frame(band_clouds[3])
    f = stream.field()
    assert len(calls) == 3  # the new frame, once per view; the held frames' turned codes are cached
    fresh = e.stream(window=3)
    for c in band_clouds[1:4]:
        fresh.add_frame(c)
    assert fresh.field().view == f.view
    np.testing.assert_allclose(fresh.mesh(24).mesh.vertices, stream.mesh(24).mesh.vertices, atol=1e-6)


def test_the_views_are_refined_side_by_side_with_the_same_result(service_bundle, band_clouds, monkeypatch):
    """With two workers the views' refinements and guards run on the view pool's threads, and the served
    field is bit for bit the one an engine refining one view after another (``view_workers=1``) serves."""
    import threading

    from parco.service.engine.engine import SDFField

    cfg = dataclasses.replace(
        CFG, workers=2, views=3, refine=dataclasses.replace(CFG.refine, guard_resolution=16)
    )
    side_by_side, one_by_one = (
        Engine.load(service_bundle, dataclasses.replace(cfg, view_workers=n)) for n in (0, 1)
    )
    try:
        assert (side_by_side.view_pool.workers, one_by_one.view_pool.workers) == (2, 1)
        frames = side_by_side.prepare_window(band_clouds[:3])
        threads = []
        refine_to = SDFField.refine_to
        monkeypatch.setattr(
            SDFField,
            "refine_to",
            lambda self, *a: threads.append(threading.current_thread().name) or refine_to(self, *a),
        )
        parallel = side_by_side.served_field(frames)
        assert len(threads) == 3 and all(name.startswith("parco-sdf") for name in threads)
        sequential = one_by_one.served_field(frames)
        assert threads[3:] == [threading.current_thread().name] * 3
        assert parallel.view == sequential.view and parallel.refinement == sequential.refinement
        for a, b in zip(parallel.params.biases, sequential.params.biases, strict=True):
            np.testing.assert_array_equal(a, b)
        assert parallel.params.b_out == sequential.params.b_out
        assert parallel.guard_topology == sequential.guard_topology
    finally:
        side_by_side.close()
        one_by_one.close()


def test_block_pool_each_keeps_the_order_and_runs_inline_when_it_cannot_share():
    import threading

    from parco.service.engine import siren

    two, one = siren.BlockPool(2), siren.BlockPool(1)
    try:
        assert two.each(lambda x: x * x, list(range(7))) == [x * x for x in range(7)]
        here = threading.current_thread().name
        assert one.each(lambda _: threading.current_thread().name, [0, 1]) == [here, here]
        assert two.each(lambda _: threading.current_thread().name, [0]) == [here]  # one item: no hand-off
        with pytest.raises(ZeroDivisionError):
            two.each(lambda x: 1 // x, [1, 0, 2])  # a task's exception reaches the caller
    finally:
        two.close()
        one.close()


def test_a_blend_averages_the_views_that_agree_on_the_topology(service_bundle, band_clouds, monkeypatch):
    """``blend`` = 3: the chosen view and the next closest ones whose guarded surface has its topology
    are averaged (SDF and gradient), served only where the mean's surface keeps that topology; a view
    with another topology is left out, and the chosen view is served alone when the blend would change
    the topology. The blend reports the chosen view and how many it averages."""
    import parco.service.engine.engine as engine_module
    from parco.service.engine.engine import BlendedField

    guarded = dataclasses.replace(
        CFG, views=4, blend=3, refine=dataclasses.replace(CFG.refine, guard_resolution=16)
    )
    e = Engine.load(service_bundle, guarded)
    try:
        genus = {v: 1 for v in range(4)}
        monkeypatch.setattr(engine_module.SDFField, "_topology", lambda self, p, r: (genus[self.view], 1))
        blend_genus = [1]  # what the patched guard measures of the blend's surface
        monkeypatch.setattr(BlendedField, "topology", lambda self, r: (blend_genus[0], 1))
        frames = e.prepare_window(band_clouds[:3])
        by_hand = [_view(e, frames, v) for v in range(4)]
        residuals = [e.residual(f, frames[-1]).median_mm for f in by_hand]
        order = [int(v) for v in np.argsort(residuals, kind="stable")]

        served = e.served_field(frames)
        assert isinstance(served, BlendedField) and served.views == tuple(order[:3])
        assert served.view == order[0] and served.rotation is None
        x = np.random.default_rng(1).uniform(-0.5, 0.5, (64, 3)).astype(np.float32)
        mean = np.mean([by_hand[v].sdf(x) for v in order[:3]], axis=0)
        np.testing.assert_allclose(served.sdf(x), mean, atol=1e-5)
        f, g = served.sdf_and_grad(x)
        np.testing.assert_allclose(f, mean, atol=1e-5)
        grad = np.mean([by_hand[v].sdf_and_grad(x)[1] for v in order[:3]], axis=0)
        np.testing.assert_allclose(g, grad, atol=1e-4)
        rec = e.reconstruct(band_clouds[:3], resolution=16)
        assert (rec.residual.view, rec.residual.blend) == (order[0], 3)
        assert rec.residual.to_dict()["blend"] == 3
        assert rec.residual.median_mm == pytest.approx(e.residual(served, frames[-1]).median_mm, abs=1e-6)

        genus[order[1]] = 2  # another topology: not blended; the next alike view takes its place
        assert e.served_field(frames).views == (order[0], order[2], order[3])
        genus.update({v: 0 for v in order[1:]})
        alone = e.served_field(frames)  # no other view has the chosen one's topology
        assert not isinstance(alone, BlendedField) and alone.view == order[0]

        genus.update({v: 1 for v in range(4)})
        blend_genus[0] = 0  # the mean closes the hole the views agree on
        alone = e.served_field(frames)
        assert not isinstance(alone, BlendedField) and alone.view == order[0]
        assert e.reconstruct(band_clouds[:3], resolution=16).residual.blend == 1

        blend_genus[0] = 1
        residual = Engine.residual

        def off_the_points(self, f, frame, params=None):  # the blend misses the points, the view does not
            r = residual(self, f, frame, params)
            return dataclasses.replace(r, fits=not isinstance(f, BlendedField))

        monkeypatch.setattr(Engine, "residual", off_the_points)
        alone = e.served_field(frames)
        assert not isinstance(alone, BlendedField) and alone.view == order[0]
        monkeypatch.setattr(
            Engine,
            "residual",
            lambda self, f, frame, params=None: dataclasses.replace(
                residual(self, f, frame, params), fits=False
            ),
        )  # neither fits: the blend is no worse
        assert isinstance(e.served_field(frames), BlendedField)
    finally:
        e.close()


def test_a_blend_is_checked_at_the_blend_resolution_when_one_is_set(service_bundle, band_clouds, monkeypatch):
    """``blend_resolution``: the blend's surface must keep the chosen view's guarded topology at that grid
    (a mean that keeps it at the guard's grid and changes it at a finer one is not served)."""
    import parco.service.engine.engine as engine_module
    from parco.service.engine.engine import BlendedField

    guard = dataclasses.replace(CFG.refine, guard_resolution=16)
    monkeypatch.setattr(engine_module.SDFField, "_topology", lambda self, p, r: (1, 1))
    asked = []
    monkeypatch.setattr(
        BlendedField, "topology", lambda self, r: asked.append(r) or ((1, 1) if r == 16 else (0, 1))
    )
    frames = None
    for resolution, blended in ((0, True), (24, False)):
        e = Engine.load(
            service_bundle,
            dataclasses.replace(CFG, views=3, blend=3, refine=guard, blend_resolution=resolution),
        )
        try:
            frames = frames or e.prepare_window(band_clouds[:3])
            asked.clear()
            served = e.served_field(frames)
            assert isinstance(served, BlendedField) is blended and asked == [resolution or 16]
        finally:
            e.close()
    with pytest.raises(ValueError, match="blend_resolution must be >= 0"):
        Engine.load(service_bundle, dataclasses.replace(CFG, blend_resolution=-1))


def test_blend_is_a_setting_within_the_views_and_reported_over_http(service_bundle, live_server, band_clouds):
    for bad in (0, MAX_VIEWS + 1):
        with pytest.raises(ValueError, match="blend"):
            Settings(model_dir=service_bundle, blend=bad)
    assert Settings(model_dir=service_bundle, views=1, blend=3).blend == 3  # one view: nothing to blend
    p = argparse.ArgumentParser(prog="parco")
    add_parser(p.add_subparsers(dest="command"))
    assert settings_from_args(p.parse_args(["serve", "--blend", "2"])).blend == 2
    guard = dataclasses.replace(CFG.refine, guard_resolution=16)
    cfg = dataclasses.replace(CFG, views=3, blend=2, refine=guard)
    model, info, expected = _served_over_http(
        service_bundle, live_server, band_clouds[:3], cfg, views=3, blend=2
    )
    assert model["blend"] == 2
    assert (info.view, info.blend) == (expected.view, expected.blend)
    assert info.residual_median_mm == pytest.approx(expected.median_mm, abs=1e-3)
