"""Test-time refinement of a window's FiLM shifts: exact gradients, what moves, what stays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from parco.service.engine import Engine, EngineConfig
from parco.service.engine.refine import RefineConfig, _bias_grads, _forward, refine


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


def test_the_topology_guard_undoes_a_refinement_that_changes_the_surface(
    service_bundle, band_clouds, monkeypatch
):
    import parco.service.engine.engine as engine_module

    clouds = band_clouds[:3]
    guarded = RefineConfig(steps=5, reference_points=64, guard_resolution=24)
    cfg = EngineConfig(workers=1, encoder_threads=1, refine=guarded)
    engines = {
        name: Engine.load(service_bundle, dataclasses.replace(cfg, refine=r))
        for name, r in {
            "plain": RefineConfig(steps=0),
            "guarded": guarded,
            "unguarded": dataclasses.replace(guarded, guard_resolution=0),
        }.items()
    }
    try:
        ff = engines["plain"].reconstruct(clouds, resolution=24)
        assert ff.residual.refinement == "off" and ff.mesh.topology.components >= 1
        shift = {"by": 1e-4}  # model units added to the field by the patched refinement below
        monkeypatch.setattr(
            engine_module, "refine", lambda p, *a: dataclasses.replace(p, b_out=p.b_out + shift["by"])
        )
        # A refinement that moves the surface without changing its topology is kept.
        kept = engines["guarded"].reconstruct(clouds, resolution=24)
        assert kept.residual.refinement == "applied"
        assert kept.mesh.topology.genus == ff.mesh.topology.genus
        assert not np.array_equal(kept.mesh.vertices, ff.mesh.vertices)
        # One that lifts the whole field above zero leaves no surface: the guard undoes it.
        shift["by"] = 10.0
        undone = engines["guarded"].reconstruct(clouds, resolution=24)
        assert undone.residual.refinement == "reverted"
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
    finally:
        for e in engines.values():
            e.close()


def test_engine_refines_once_per_window_and_both_backends_agree(service_bundle, band_clouds):
    clouds = band_clouds[:3]
    cfg = EngineConfig(workers=1, encoder_threads=1, refine=RefineConfig(steps=15, reference_points=128))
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
