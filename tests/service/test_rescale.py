"""Test-time rescaling (``service/engine/rescale.py``): a window whose served surface is far larger or
smaller than the trained bands is served again scaled into their sizes, and answers in its own metres."""

from __future__ import annotations

import dataclasses

import httpx
import numpy as np
import pytest

from parco.clients import ParcoClient
from parco.core.metrics import principal_size
from parco.service.engine import Engine, EngineConfig
from parco.service.engine.engine import ScaledField
from parco.service.engine.refine import RefineConfig
from parco.service.engine.rescale import RescaleConfig, scaled_points
from parco.service.settings import Settings

ON = RescaleConfig(outside=(0.7, 1.3))
CFG = EngineConfig(workers=1, encoder_threads=1, refine=RefineConfig(steps=10, reference_points=128), views=1)


@pytest.fixture(scope="module")
def engines(service_bundle):
    off = Engine.load(service_bundle, CFG)
    on = Engine.load(service_bundle, dataclasses.replace(CFG, rescale=ON))
    yield off, on
    off.close()
    on.close()


def test_the_gate_keeps_the_trained_sizes_and_rescales_beyond_them():
    assert [ON.scale_for(r) for r in (1.0, 0.71, 1.29, 1.31, 0.69, float("nan"))] == [1, 1, 1, 1.25, 0.8, 1]
    above = RescaleConfig(outside=(0.0, 1.2))  # larger bands only
    assert [above.scale_for(r) for r in (0.01, 1.0, 1.19, 1.21)] == [1, 1, 1, 1.25]
    assert not RescaleConfig().enabled and RescaleConfig().scale_for(5.0) == 1.0  # off by default
    larger = RescaleConfig(outside=(0.0, 1.125))  # larger bands only
    assert larger.enabled and [larger.scale_for(r) for r in (0.01, 1.12, 1.13)] == [1, 1, 1.25]
    for bad in ({"outside": (1.1, 1.3)}, {"outside": (0.7, 0.9)}, {"by": (1.1, 1.25)}, {"by": (0.8, 0.9)}):
        with pytest.raises(ValueError):
            RescaleConfig(**{"outside": (0.7, 1.3), **bad})
    pts = np.array([[0.1, 0.2, 0.3], [1.5, 0.0, 0.0]], np.float32)
    np.testing.assert_allclose(scaled_points(pts, 2.0, 1.6), pts / 2)
    np.testing.assert_allclose(scaled_points(pts, 0.8, 1.6), pts[:1] / 0.8)  # 1.875 leaves the cube
    assert scaled_points(None, 2.0, 1.6) is None
    square = np.array([[-1.0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0]])  # sd sqrt(2/3) along x and y
    assert principal_size(square) == pytest.approx(np.sqrt(2 / 3))
    assert principal_size(square * [2.0, 0.5, 1.0]) == pytest.approx(np.sqrt(2 / 3))  # stretched: the same
    assert principal_size(square * 1.25) == pytest.approx(1.25 * np.sqrt(2 / 3))
    assert np.isnan(principal_size(np.zeros((3, 3))))


def test_a_scaled_field_is_the_window_s_field_scaled(engines, band_clouds):
    off, _ = engines
    frames = off.prepare_window(band_clouds[:3])
    inner = off.field(off.aggregate(off.encode_frames(frames)), frames[-1].center)
    h = off.frame.half_extent
    x = np.random.default_rng(0).uniform(-0.5 * h, 0.5 * h, (200, 3)).astype(np.float32)
    for s in (1.25, 0.8):
        f = ScaledField(inner, s)
        np.testing.assert_allclose(f.sdf(x), s * inner.sdf(x / np.float32(s)), atol=1e-5)
        val, grad = f.sdf_and_grad(x[:20])
        np.testing.assert_allclose(val, f.sdf(x[:20]), atol=1e-6)
        eps = 1e-3
        for k in range(3):
            d = np.zeros(3, np.float32)
            d[k] = eps
            numeric = (f.sdf(x[:20] + d).astype(np.float64) - f.sdf(x[:20] - d)) / (2 * eps)
            np.testing.assert_allclose(grad[:, k], numeric, atol=2e-2, rtol=2e-2)
        assert (f.scale, f.blended, f.view) == (s, 1, 0)
    # Shown larger (s < 1), the corners of the window's cube lie beyond the network's: there the field
    # is at least s times the distance to it, so no surface is invented.
    f = ScaledField(inner, 0.8)
    corners = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1]], np.float32) * 0.98 * h
    beyond = np.linalg.norm(np.maximum(np.abs(corners / 0.8) - h, 0), axis=1)
    assert (beyond > 0).all() and (f.sdf(corners) >= 0.8 * beyond - 1e-6).all()
    with pytest.raises(ValueError, match="scale"):
        ScaledField(inner, 0.0)


def test_a_band_far_from_the_trained_sizes_is_served_rescaled(engines, band_clouds):
    off, on = engines
    clouds = band_clouds[:3]
    frames = off.prepare_window(clouds)
    h = on.frame.half_extent
    assert on.band_size_m == off.band_size_m == 0.0  # the test bundle does not know its bands' size
    first = on.reconstruct(clouds, resolution=24).residual
    assert first.scale == 1.0 and first.size_ratio is None  # so nothing is measured or rescaled
    surface = off.mesh(off.served_field(frames), resolution=ON.resolution)
    size = principal_size(surface.mesh.vertices)
    assert size > 0
    try:
        for band_size, s in (
            (size / 2, 1.25),
            (size * 2, 0.8),
        ):  # the served surface twice / half the trained
            on.band_size_m = band_size
            rec = on.reconstruct(clouds, resolution=24)
            assert rec.residual.scale == s and rec.residual.to_dict()["scale"] == s
            assert rec.residual.size_ratio == pytest.approx(size / band_size, rel=0.02)  # what it gated on
            assert "rescale" in rec.timings
            # What was served: the window scaled by 1/s about its anchor, served, and answered back in
            # the window's own frame.
            scaled = on.rescaled_window(frames, s)
            assert scaled is not None and len(scaled) == len(frames)
            for a, b in zip(frames, scaled, strict=True):
                assert b.points.shape == a.points.shape and b.center == a.center
                assert np.abs(b.points).max() <= h
                distinct = {tuple(r) for r in np.unique(a.kept_points, axis=0) / np.float32(s)}
                assert {tuple(r) for r in b.kept_points} <= distinct
                assert b.n_inside == sum(np.all(np.abs(np.array(r)) <= h) for r in distinct)
            by_hand = ScaledField(off.served_field(scaled), s)
            assert rec.residual.median_mm == pytest.approx(
                off.residual(by_hand, frames[-1]).median_mm, abs=1e-4
            )
            # The mesh is that field's, in the window's metres (not the unscaled field's).
            np.testing.assert_allclose(rec.mesh.vertices, off.mesh(by_hand, 24).mesh.vertices, atol=1e-6)
            assert len(rec.mesh.vertices) != len(off.mesh(off.served_field(frames), 24).mesh.vertices)
        # A window left with too few points once rescaled is served as sent.
        on.band_size_m = size * 2
        assert on.rescaled_window(frames, 1e-3) is None
    finally:
        on.band_size_m = 0.0


def test_rescaling_is_a_setting_reported_and_served_over_http(
    service_bundle, live_server, band_clouds, monkeypatch
):
    for bad in ([1.1, 1.3], [0.7, 0.9], [0.7]):
        with pytest.raises(ValueError, match="rescale_outside"):
            Settings(model_dir=service_bundle, rescale_outside=bad)
    monkeypatch.setenv("PARCO_RESCALE_OUTSIDE", "[0.7, 1.3]")
    assert Settings().rescale_outside == [0.7, 1.3]
    engine = Engine.load(service_bundle, dataclasses.replace(CFG, rescale=ON))
    try:
        frames = engine.prepare_window(band_clouds[:3])
        size = principal_size(
            engine.mesh(engine.served_field(frames), resolution=ON.resolution).mesh.vertices
        )
        engine.band_size_m = size / 2
        with live_server(engine=engine) as srv, ParcoClient(srv.url) as c:
            with httpx.Client(base_url=srv.url) as http:
                model = http.get("/v1/model").json()
            assert model["rescale_outside"] == [0.7, 1.3] and model["band_size_m"] == pytest.approx(size / 2)
            s = c.create_session()
            for cloud in band_clouds[:3]:
                s.push(cloud)
            _, info = s.mesh_with_info("ply", 24)
            assert info.scale == 1.25
            assert info.residual_median_mm == pytest.approx(
                engine.reconstruct(band_clouds[:3], resolution=24).residual.median_mm, abs=1e-3
            )
    finally:
        engine.close()
