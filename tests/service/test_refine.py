"""Test-time refinement of a window's FiLM shifts: exact gradients, what moves, what stays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from parco.service.engine import Engine, EngineConfig
from parco.service.engine.refine import (
    RefineConfig,
    _bias_grads,
    _forward,
    _scaled_grads,
    refine,
    refine_path,
    scaled,
)


@pytest.fixture(scope="module")
def window(service_engine, band_clouds):
    e = service_engine
    frames = e.prepare_window(band_clouds[:3])
    field = e.field(e.aggregate(np.stack([e.encode_prepared(f) for f in frames])))
    return field.params, frames[-1]


def test_bias_gradients_match_finite_differences(window):
    p, frame = window
    x = frame.points[:40].astype(np.float64).astype(np.float32)
    coef = np.random.default_rng(0).normal(size=len(x)).astype(np.float32)
    _, cos = _forward(p, x)
    grads = _bias_grads(p, cos, coef)
    rng = np.random.default_rng(1)
    for layer in (0, len(p.biases) - 1):
        for j in rng.choice(p.biases[layer].size, 3, replace=False):
            eps = 1e-2
            up = [b.astype(np.float64).copy() for b in p.biases]
            dn = [b.astype(np.float64).copy() for b in p.biases]
            up[layer][j] += eps
            dn[layer][j] -= eps
            fu = _forward(dataclasses.replace(p, biases=tuple(b.astype(np.float32) for b in up)), x)[0]
            fd = _forward(dataclasses.replace(p, biases=tuple(b.astype(np.float32) for b in dn)), x)[0]
            numeric = float(coef @ (fu - fd)) / (2 * eps)
            assert grads[layer][j] == pytest.approx(numeric, rel=0.05, abs=2e-3)


def test_a_scale_folds_into_the_parameters_exactly(window):
    p, _ = window
    x = np.random.default_rng(2).uniform(-1.2, 1.2, (300, 3)).astype(np.float32)
    for s in (0.8, 1.25):
        np.testing.assert_allclose(
            _forward(scaled(p, s), x)[0], s * _forward(p, x / np.float32(s))[0], rtol=1e-4, atol=1e-5
        )
    assert scaled(p, 1.0) is p


def test_scaled_refinement_gradients_match_finite_differences(window):
    p, frame = window
    rng = np.random.default_rng(3)
    x = frame.points[:60].astype(np.float32)
    y = rng.uniform(-1.6, 1.6, (80, 3)).astype(np.float32)
    fy0 = _forward(p, y)[0]
    cfg = RefineConfig(steps=1, scale_lr=0.01, delta=0.05)
    inner = dataclasses.replace(p, biases=tuple((b + 0.02).astype(np.float32) for b in p.biases))

    def loss(q, s):
        f = _forward(scaled(q, s), x)[0].astype(np.float64)
        d = cfg.delta
        huber = np.where(np.abs(f) <= d, 0.5 * f**2, d * (np.abs(f) - 0.5 * d)) / d
        return huber.mean() + cfg.keep * np.mean((_forward(q, y)[0] - fy0).astype(np.float64) ** 2)

    s = 1.1
    grads, log_s = _scaled_grads(inner, s, scaled(inner, s), x, y, fy0, cfg)
    eps = 1e-3
    numeric = (loss(inner, s * np.exp(eps)) - loss(inner, s * np.exp(-eps))) / (2 * eps)
    assert log_s == pytest.approx(numeric, rel=0.02, abs=1e-5)
    for layer, j in ((0, 7), (len(p.biases) - 1, 3)):
        up = [b.astype(np.float64).copy() for b in inner.biases]
        dn = [b.copy() for b in up]
        up[layer][j] += 1e-2
        dn[layer][j] -= 1e-2
        fu = loss(dataclasses.replace(inner, biases=tuple(b.astype(np.float32) for b in up)), s)
        fd = loss(dataclasses.replace(inner, biases=tuple(b.astype(np.float32) for b in dn)), s)
        assert grads[layer][j] == pytest.approx((fu - fd) / 2e-2, rel=0.05, abs=2e-5)
    bu = loss(dataclasses.replace(inner, b_out=np.float32(inner.b_out + 1e-3)), s)
    bd = loss(dataclasses.replace(inner, b_out=np.float32(inner.b_out - 1e-3)), s)
    assert grads[-1][0] == pytest.approx((bu - bd) / 2e-3, rel=0.02)


def test_a_scaled_refinement_grows_the_surface_to_a_larger_band(window):
    p, _ = window
    # Points on the field's own surface (projected along the gradient), shown 1.2 times larger.
    rng = np.random.default_rng(4)
    q = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    for _ in range(4):
        f, _ = _forward(p, q)
        eps = 1e-3
        grad = np.stack(
            [
                (_forward(p, q + eps * e)[0] - _forward(p, q - eps * e)[0]) / (2 * eps)
                for e in np.eye(3, dtype=np.float32)
            ],
            axis=1,
        )
        q = (q - f[:, None] * grad / np.maximum((grad**2).sum(1, keepdims=True), 1e-6)).astype(np.float32)
    on = q[np.abs(_forward(p, q)[0]) < 0.01][:400]
    assert len(on) >= 100
    target = (1.2 * on).astype(np.float32)
    cfg = RefineConfig(steps=40, reference_points=256, scale_lr=0.01, scale_bounds=(0.8, 1.3))
    grown = refine(p, target, 1.6, cfg)
    s = float(grown.w_out[0] / p.w_out[0])
    assert 1.1 < s <= 1.3
    np.testing.assert_allclose(grown.weights[0], p.weights[0] / np.float32(s), rtol=1e-5)
    for a, b in zip(p.weights[1:], grown.weights[1:], strict=True):
        np.testing.assert_array_equal(a, b)  # the hidden layers' weights never move
    biases_only = refine(p, target, 1.6, dataclasses.replace(cfg, scale_lr=0.0))
    assert np.median(np.abs(_forward(grown, target)[0])) < np.median(np.abs(_forward(biases_only, target)[0]))
    # Bounded: a band larger than the bounds allow stops at the bound.
    capped = refine(p, target, 1.6, dataclasses.replace(cfg, scale_bounds=(0.8, 1.05)))
    assert float(capped.w_out[0] / p.w_out[0]) == pytest.approx(1.05, rel=1e-5)


@pytest.mark.parametrize(
    "kwargs", [{"scale_lr": -0.1}, {"scale_bounds": (1.1, 1.3)}, {"scale_bounds": (0.0, 1.2)}]
)
def test_refine_config_refuses_a_bad_scale(kwargs):
    with pytest.raises(ValueError, match="scale"):
        RefineConfig(**kwargs)


def test_refinement_pulls_the_surface_onto_the_points_and_keeps_the_rest(window):
    p, frame = window
    cfg = RefineConfig(steps=40, reference_points=256)
    q = refine(p, frame.points, 1.6, cfg)
    for a, b in zip(p.weights, q.weights, strict=True):
        np.testing.assert_array_equal(a, b)  # only biases move
    assert any(not np.array_equal(a, b) for a, b in zip(p.biases, q.biases, strict=True))
    before = np.abs(_forward(p, frame.points)[0])
    after = np.abs(_forward(q, frame.points)[0])
    assert np.median(after) < 0.5 * np.median(before)
    # Away from the observations the field stays the network's (far less change than at the points).
    far = np.random.default_rng(5).uniform(-1.6, 1.6, (2000, 3)).astype(np.float32)
    d_far = np.abs(_forward(q, far)[0] - _forward(p, far)[0]).mean()
    d_obs = np.abs(_forward(q, frame.points)[0] - _forward(p, frame.points)[0]).mean()
    assert d_far < d_obs
    # Deterministic, and nothing happens without steps or without points near the surface.
    np.testing.assert_array_equal(refine(p, frame.points, 1.6, cfg).biases[0], q.biases[0])
    assert refine(p, frame.points, 1.6, RefineConfig(steps=0)) is p
    assert refine(p, frame.points, 1.6, dataclasses.replace(cfg, trim=0.0)) is p
    # A path's points are the shorter refinements themselves, and its last is the full one.
    path = refine_path(p, frame.points, 1.6, cfg, (0, 10, 40))
    assert path[0] is p
    np.testing.assert_array_equal(path[2].biases[0], q.biases[0])
    ten = refine(p, frame.points, 1.6, dataclasses.replace(cfg, steps=10))
    np.testing.assert_array_equal(path[1].biases[-1], ten.biases[-1])
    assert path[1].b_out == ten.b_out
    for bad in ((10, 10), (20, 10), (10, 41), (-1, 10)):
        with pytest.raises(ValueError, match="must ascend"):
            refine_path(p, frame.points, 1.6, cfg, bad)


def test_the_topology_guard_undoes_a_refinement_that_changes_the_surface(
    service_bundle, band_clouds, monkeypatch
):
    import parco.service.engine.engine as engine_module

    clouds = band_clouds[:3]
    guarded = RefineConfig(steps=5, reference_points=64, guard_resolution=24)
    cfg = EngineConfig(workers=1, encoder_threads=1, refine=guarded, views=1)  # one field's guard
    engines = {
        name: Engine.load(service_bundle, dataclasses.replace(cfg, refine=r))
        for name, r in {
            "plain": RefineConfig(steps=0),
            "guarded": guarded,
            "unguarded": dataclasses.replace(guarded, guard_resolution=0),
            "fallback": dataclasses.replace(guarded, fallback_steps=(3, 1)),
        }.items()
    }
    try:
        ff = engines["plain"].reconstruct(clouds, resolution=24)
        assert ff.residual.refinement == "off" and ff.mesh.topology.components >= 1
        assert ff.residual.refine_frames == 0  # nothing refined
        shift = {"by": 1e-4}  # model units added to the field by the patched refinement below
        tried: list[tuple[int, ...]] = []

        def shifted_path(p, observed, half_extent, cfg, at):
            # Step s of the patched refinement adds shift["by"] * s / cfg.steps to the field.
            tried.append(at)
            return [dataclasses.replace(p, b_out=p.b_out + shift["by"] * s / cfg.steps) for s in at]

        monkeypatch.setattr(engine_module, "refine_path", shifted_path)
        # A refinement that moves the surface without changing its topology is kept.
        kept = engines["guarded"].reconstruct(clouds, resolution=24)
        assert kept.residual.refinement == "applied" and kept.residual.refine_frames == 1  # the newest
        assert kept.mesh.topology.genus == ff.mesh.topology.genus
        assert not np.array_equal(kept.mesh.vertices, ff.mesh.vertices)
        # One that lifts the whole field above zero leaves no surface: the guard undoes it.
        shift["by"] = 10.0
        undone = engines["guarded"].reconstruct(clouds, resolution=24)
        assert undone.residual.refinement == "reverted" and undone.residual.refine_frames == 0
        np.testing.assert_array_equal(undone.mesh.vertices, ff.mesh.vertices)  # the feed-forward surface
        assert undone.residual.median_mm == pytest.approx(ff.residual.median_mm, rel=1e-6)
        assert undone.residual.feedforward_median_mm == pytest.approx(ff.residual.median_mm, rel=1e-6)
        # Without the guard the same step is served as it is.
        lifted = engines["unguarded"].reconstruct(clouds, resolution=24)
        assert lifted.residual.refinement == "applied" and lifted.mesh.is_empty
        # A stream's window is refined (and guarded) once, whatever is asked of it after.
        stream = engines["guarded"].stream(window=3)
        for cl in clouds:
            stream.add_frame(cl)
        f = stream.field()
        assert f.refinement == "reverted" and not f.refined and stream.field() is f
        # the guard's measure of what is served: here the feed-forward surface, meshed at its resolution
        assert f.guard_topology == (ff.mesh.topology.genus, ff.mesh.topology.components)
        plain = engines["plain"].stream(window=3)
        for cl in clouds:
            plain.add_frame(cl)
        assert plain.field().guard_topology is None  # no refinement, no guard
        # With fallback steps the guard tries the shorter stretches, longest first, before reverting.
        fallback = engines["fallback"]
        shift["by"] = 10.0
        tried.clear()
        assert fallback.reconstruct(clouds, resolution=24).residual.refinement == "reverted"
        assert tried == [(1, 3, 5)]  # one path: the shorter stretches cost no extra steps
        # A full refinement that passes is kept whole.
        shift["by"] = 1e-4
        assert fallback.reconstruct(clouds, resolution=24).residual.refinement == "applied"
        # One whose full length empties the field but whose shorter stretches only move the surface.

        def empties_at_full(p, observed, half_extent, cfg, at):
            return [
                dataclasses.replace(p, b_out=p.b_out + (10.0 if s == cfg.steps else 2e-5 * s)) for s in at
            ]

        monkeypatch.setattr(engine_module, "refine_path", empties_at_full)
        short = fallback.reconstruct(clouds, resolution=24)
        assert short.residual.refinement == "shortened"
        assert short.mesh.topology.genus == ff.mesh.topology.genus and not short.mesh.is_empty
        assert not np.array_equal(short.mesh.vertices, ff.mesh.vertices)  # the 3-step field, moved
        stream = fallback.stream(window=3)
        for cl in clouds:
            stream.add_frame(cl)
        g = stream.field()
        assert g.refinement == "shortened" and g.refined and g.refine_steps == 3
        assert g.guard_topology == (short.mesh.topology.genus, short.mesh.topology.components)
        np.testing.assert_array_equal(stream.mesh(24).mesh.vertices, short.mesh.vertices)
    finally:
        for e in engines.values():
            e.close()


def test_engine_refines_once_per_window_and_both_backends_agree(service_bundle, band_clouds):
    clouds = band_clouds[:3]
    cfg = EngineConfig(
        workers=1, encoder_threads=1, refine=RefineConfig(steps=15, reference_points=128), views=1
    )
    plain = Engine.load(service_bundle, dataclasses.replace(cfg, refine=RefineConfig(steps=0)))
    refined, ort = (
        Engine.load(service_bundle, cfg),
        Engine.load(service_bundle, dataclasses.replace(cfg, backend="onnxruntime")),
    )
    try:
        a, b, c = (e.reconstruct(clouds, resolution=24) for e in (plain, refined, ort))
        assert a.residual.feedforward_median_mm is None
        assert b.residual.feedforward_median_mm == pytest.approx(a.residual.median_mm, rel=1e-4)
        assert b.residual.median_mm < a.residual.median_mm
        np.testing.assert_allclose(
            c.mesh.vertices, b.mesh.vertices, atol=1e-4
        )  # decoder.onnx, refined biases
        assert "refine" in b.timings
        stream = refined.stream(window=3)
        for cl in clouds:
            stream.add_frame(cl)
        f1 = stream.field()
        assert f1.refined and stream.field() is f1  # refined once, cached with the window
        np.testing.assert_allclose(stream.mesh(24).mesh.vertices, b.mesh.vertices, atol=1e-5)
    finally:
        for e in (plain, refined, ort):
            e.close()


def test_a_refined_scale_reaches_decoder_onnx_too(service_bundle, band_clouds):
    clouds = band_clouds[:3]
    refine_cfg = RefineConfig(steps=15, reference_points=128, scale_lr=0.02, scale_bounds=(0.7, 1.4))
    cfg = EngineConfig(workers=1, encoder_threads=1, refine=refine_cfg, views=1)
    numpy_engine = Engine.load(service_bundle, cfg)
    ort = Engine.load(service_bundle, dataclasses.replace(cfg, backend="onnxruntime"))
    try:
        field = numpy_engine.field(
            numpy_engine.aggregate(numpy_engine.encode_frames(numpy_engine.prepare_window(clouds)))
        )
        w0 = field.onnx_params["w0"].copy()
        field.refine_to(numpy_engine.prepare_window(clouds)[-1])
        assert field.refined
        assert not np.allclose(field.onnx_params["w0"], w0)  # the scale moved the first layer
        np.testing.assert_allclose(field.onnx_params["w0"], field.params.weights[0].T)
        a, b = (e.reconstruct(clouds, resolution=24) for e in (numpy_engine, ort))
        np.testing.assert_allclose(b.mesh.vertices, a.mesh.vertices, atol=1e-4)
    finally:
        numpy_engine.close()
        ort.close()


def test_the_guard_lets_refinement_open_a_hole_the_points_ask_for(service_bundle, band_clouds):
    """A feed-forward surface without a hole (genus 0: no band has one) may be given the ring's hole
    by the refinement (genus 1, one connected surface), when the refined field explains the points: within the
    alarms, and at most ``open_ratio`` of the feed-forward residual. Closing a hole never passes."""
    cfg = EngineConfig(
        workers=1,
        encoder_threads=1,
        residual_alarm_mm=1e6,  # every field "fits": what is under test is the topology rule
        residual_p90_alarm_mm=1e6,
        refine=RefineConfig(steps=5, reference_points=64, guard_resolution=24, open_ratio=0.5),
        views=1,
    )
    e = Engine.load(service_bundle, cfg)
    try:
        frames = e.prepare_window(band_clouds[:3])
        field = e.field(e.aggregate(np.stack([e.encode_prepared(f) for f in frames])))
        frame = frames[-1]
        ff_mm = e.residual(field, frame).median_mm
        q = field.params  # its residual is the feed-forward one: the ratio decides

        def passes(reference, ff_residual_mm, refined=(1, 1)):
            field.feedforward_residual_mm = ff_residual_mm
            return field._passes_guard(q, refined, reference, frame)

        assert passes((0, 1), ff_residual_mm=3 * ff_mm)  # opens a hole, explains the points 3x better
        assert not passes((0, 1), ff_residual_mm=1.5 * ff_mm)  # only 1.5x better: not asked for
        assert not passes((0, 1), 3 * ff_mm, refined=(1, 2))  # a hole, but in two pieces
        assert not passes((0, 1), 3 * ff_mm, refined=(2, 1))  # two holes at once: not a ring
        assert not passes((0, 1), 3 * ff_mm, refined=(0, 2))  # no hole either way
        assert not passes((1, 1), 3 * ff_mm, refined=(0, 1))  # closes the hole
        assert not passes((1, 1), 3 * ff_mm, refined=(2, 1))  # adds a handle
        assert passes((2, 1), ff_residual_mm=0.0, refined=(2, 1))  # unchanged always passes
        # Within the alarms only: a blob's points stay far from any surface after refinement.
        e.cfg = dataclasses.replace(cfg, residual_p90_alarm_mm=0.0)
        assert not passes((0, 1), ff_residual_mm=3 * ff_mm)
        # open_ratio 0: any change of topology is undone.
        e.cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, open_ratio=0.0))
        assert not passes((0, 1), ff_residual_mm=3 * ff_mm)
    finally:
        e.close()


def test_window_below_defaults_to_the_bundle_s_points_per_frame(service_bundle, band_clouds):
    """Unset (None), the sparse-frame threshold is the bundle's own trained count, whatever it is: a
    frame below it has repeated points. A number, 0 included, is taken as given."""
    assert EngineConfig.refine.window_below is None
    cfg = EngineConfig(
        workers=1, encoder_threads=1, refine=RefineConfig(steps=5, reference_points=64), views=1
    )
    for below, want in ((None, "n"), (0, 0), (100, 100)):
        e = Engine.load(
            service_bundle,
            dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, window_below=below)),
        )
        try:
            n = e.points_per_frame
            assert e.window_below == (n if want == "n" else want)
            frames = e.prepare_window(band_clouds[:3])
            fewer = [c[:: max(1, len(c) // max(1, n - 1))][: n - 1] for c in band_clouds[:3]]
            sparse = e.prepare_window(fewer)
            assert sparse[-1].n_inside < n <= frames[-1].n_inside
            assert (e.fit_points(sparse) is not None) == (want == "n" or sparse[-1].n_inside < want)
            assert e.fit_points(frames) is None or frames[-1].n_inside < e.window_below
        finally:
            e.close()


def test_a_sparse_newest_frame_is_refined_with_the_window_s_points(service_bundle, band_clouds, monkeypatch):
    """Below ``window_below`` points in the newest frame, the refinement fits the distinct points of
    the whole window (at most the trained count of them); above it, or at 0, or for a one-frame window,
    the newest frame's alone. The residual it reports stays the newest frame's."""
    import parco.service.engine.engine as engine_module

    rng = np.random.default_rng(3)
    sparse = [c[rng.choice(len(c), 40, replace=False)] for c in band_clouds[:3]]
    cfg = EngineConfig(
        workers=1, encoder_threads=1, refine=RefineConfig(steps=15, reference_points=128), views=1
    )
    window_cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, window_below=100))
    newest_only, windowed = Engine.load(service_bundle, cfg), Engine.load(service_bundle, window_cfg)
    try:
        frames = windowed.prepare_window(sparse)
        window_fit = windowed.fit_points(frames)
        assert window_fit is not None and window_fit.frames == 3
        fit = window_fit.points
        distinct = [np.unique(f.points, axis=0) for f in frames]
        assert fit.shape == (sum(map(len, distinct)), 3)  # 3 x 40 < N: all of them
        np.testing.assert_array_equal(np.unique(fit, axis=0), np.unique(np.concatenate(distinct), axis=0))
        assert newest_only.fit_points(frames) is None  # window_below 0: off
        assert windowed.fit_points(frames[-1:]) is None  # nothing older to add
        dense = windowed.prepare_window(band_clouds[:3])
        assert dense[-1].n_inside >= 100 and windowed.fit_points(dense) is None
        # More distinct points than the trained count: a seeded subset of them, the same each time.
        many = dataclasses.replace(
            window_cfg, refine=dataclasses.replace(window_cfg.refine, window_below=10**6)
        )
        big = Engine.load(service_bundle, many)
        try:
            sub_fit = big.fit_points(dense)
            assert sub_fit is not None and sub_fit.frames == 3
            sub = sub_fit.points
            assert sub.shape == (big.points_per_frame, 3)
            np.testing.assert_array_equal(sub, big.fit_points(dense).points)
            every = {tuple(r) for f in dense for r in f.kept_points}
            assert all(tuple(r) in every for r in sub)
        finally:
            big.close()

        # The served refinement is handed those points, and reports the newest frame's residual.
        seen: list[int] = []
        real = engine_module.refine_path

        def recording(p, observed, half_extent, rcfg, at):
            seen.append(len(observed))
            return real(p, observed, half_extent, rcfg, at)

        monkeypatch.setattr(engine_module, "refine_path", recording)
        a = newest_only.reconstruct(sparse, resolution=24)
        b = windowed.reconstruct(sparse, resolution=24)
        assert seen == [newest_only.points_per_frame, len(fit)]
        assert not np.array_equal(a.mesh.vertices, b.mesh.vertices)
        field_b = windowed.served_field(frames)
        older = np.concatenate([f.points for f in frames[:-1]])
        field_a = newest_only.served_field(newest_only.prepare_window(sparse))
        assert field_a.refined and field_b.refined  # no guard here: both refinements are served
        assert (a.residual.refine_frames, b.residual.refine_frames) == (1, 3)
        assert b.residual.to_dict()["refine_frames"] == 3
        # Fitted to the older frames' points too, the surface is closer to them.
        assert np.median(np.abs(field_b.sdf(older))) < np.median(np.abs(field_a.sdf(older)))
        assert b.residual.median_mm == pytest.approx(
            windowed.residual(field_b, frames[-1]).median_mm, rel=1e-5
        )
    finally:
        newest_only.close()
        windowed.close()


def test_choose_on_fit_ranks_the_views_by_the_window_s_points(service_bundle, band_clouds):
    """With ``choose_on_fit``, a window whose refinement fitted the window's points serves the view
    (among those with a hole, as always) whose surface is closest to those points; without a window
    fit, or without the setting, the newest frame's residual ranks them."""
    rng = np.random.default_rng(4)
    sparse = [c[rng.choice(len(c), 40, replace=False)] for c in band_clouds[:3]]
    refine_cfg = RefineConfig(steps=5, reference_points=64, guard_resolution=16, window_below=100)
    cfg = EngineConfig(workers=1, encoder_threads=1, refine=refine_cfg, views=3, blend=1)
    plain, on_fit = (
        Engine.load(service_bundle, cfg),
        Engine.load(service_bundle, dataclasses.replace(cfg, choose_on_fit=True)),
    )
    try:
        frames = on_fit.prepare_window(sparse)
        fit = on_fit.fit_points(frames)
        assert fit is not None
        served = on_fit.served_field(frames)
        views = {}
        on_fit.served_field(frames, refined=views)
        mm = {
            v: float(np.median(np.abs(f.sdf(fit.points)))) * on_fit.frame.scale * 1e3
            for v, (f, _) in views.items()
        }
        best = min(views, key=lambda v: (views[v][0].holeless, mm[v]))
        assert served.view == best
        for v, (f, r) in views.items():
            assert on_fit._choice_mm(f, r, fit) == pytest.approx(mm[v])
            assert on_fit._choice_mm(f, r, None) == r.median_mm == plain._choice_mm(f, r, fit)
        newest_best = min(views, key=lambda v: (views[v][0].holeless, views[v][1].median_mm))
        assert plain.served_field(plain.prepare_window(sparse)).view == newest_best
    finally:
        plain.close()
        on_fit.close()
