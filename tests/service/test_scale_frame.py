"""A bundle's scale frame (``Manifest.scale_reference``): every window is shown to the network divided by
its newest cloud's size over the reference, as the model was trained (``WindowConfig.scale_reference``),
and its surface is served back in the window's own metres, f(x) = s g(x / s)."""

from __future__ import annotations

import dataclasses

import httpx
import numpy as np
import pytest

from parco.clients import ParcoClient
from parco.core.frames import observation_scale
from parco.core.metrics import principal_size
from parco.service.engine import Engine, EngineConfig
from parco.service.engine.engine import ScaledField
from parco.service.engine.refine import RefineConfig
from parco.service.engine.rescale import RescaleConfig
from tests.support import SCALE_BOUNDS

CFG = EngineConfig(workers=1, encoder_threads=1, refine=RefineConfig(steps=10, reference_points=128), views=1)
BOUNDS = SCALE_BOUNDS


@pytest.fixture(scope="module")
def engines(service_bundle, scaled_bundle):
    plain, scaled = Engine.load(service_bundle, CFG), Engine.load(scaled_bundle, CFG)
    yield plain, scaled
    plain.close()
    scaled.close()


def test_the_scale_is_the_newest_cloud_s_size_over_the_reference_within_bounds():
    rng = np.random.default_rng(0)
    ring = np.stack([np.cos(t := rng.uniform(0, 2 * np.pi, 300)), np.sin(t), 0.05 * rng.normal(size=300)], 1)
    size = principal_size(ring)
    assert observation_scale(ring, size) == pytest.approx(1.0)
    assert observation_scale(ring, size / 1.3) == pytest.approx(1.3)
    assert observation_scale(ring * 1.2, size) == pytest.approx(1.2)  # a ratio of sizes
    # Independent of where the cloud is and how it is turned, and of points sent twice.
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = ring @ q.T + [0.3, -2.0, 1.0]
    assert observation_scale(moved, size / 1.3) == pytest.approx(1.3)
    assert observation_scale(np.concatenate([ring, ring[:100]]), size / 1.3) == pytest.approx(1.3)
    # Kept within its bounds; 1 without a reference or with too few points to measure.
    assert observation_scale(ring, size / 3) == 1.5 and observation_scale(ring, size * 3) == 0.7
    assert observation_scale(ring, size / 3, (0.5, 2.0)) == 2.0
    assert observation_scale(ring, 0.0) == 1.0
    assert observation_scale(ring[:3], size) == 1.0
    assert observation_scale(np.repeat(ring[:1], 50, axis=0), size) == 1.0


def test_a_dead_zone_shows_windows_inside_it_as_sent_and_brings_the_rest_to_its_edge():
    rng = np.random.default_rng(3)
    ring = np.stack([np.cos(t := rng.uniform(0, 2 * np.pi, 300)), np.sin(t), 0.05 * rng.normal(size=300)], 1)
    size = principal_size(ring)
    zone = (0.8, 1.25)
    for r in (0.8, 0.9, 1.0, 1.2, 1.25):  # inside (edges included): as sent
        assert observation_scale(ring, size / r, dead_zone=zone) == pytest.approx(1.0)
    # Outside: divided so that it measures at the nearer edge, within the bounds.
    assert observation_scale(ring, size / 1.5, dead_zone=zone) == pytest.approx(1.5 / 1.25)
    assert observation_scale(ring, size / 0.6, dead_zone=zone) == pytest.approx(0.6 / 0.8)
    assert observation_scale(ring, size / 3.0, dead_zone=zone) == 1.5
    # No dead zone (the default, (1, 1)) is the plain ratio.
    for r in (0.75, 1.0, 1.3):
        assert observation_scale(ring, size / r, dead_zone=(1.0, 1.0)) == observation_scale(ring, size / r)


def test_a_partial_frame_brings_a_window_its_power_of_the_way_to_the_reference():
    rng = np.random.default_rng(4)
    ring = np.stack([np.cos(t := rng.uniform(0, 2 * np.pi, 300)), np.sin(t), 0.05 * rng.normal(size=300)], 1)
    size = principal_size(ring)
    for r in (0.6, 0.9, 1.0, 1.3, 1.7):
        assert observation_scale(ring, size / r, power=0.5) == pytest.approx(np.sqrt(r))
        assert observation_scale(ring, size / r, power=0.75) == pytest.approx(np.clip(r**0.75, 0.7, 1.5))
        assert observation_scale(ring, size / r, power=1.0) == observation_scale(ring, size / r)
    # The bounds and the dead zone apply to the shrunk ratio: 4 ** 0.5 = 2 is kept at 1.5, and 1.21 ** 0.5
    # = 1.1 lies inside a (0.9, 1.15) zone.
    assert observation_scale(ring, size / 4.0, power=0.5) == 1.5
    assert observation_scale(ring, size / 1.21, dead_zone=(0.9, 1.15), power=0.5) == pytest.approx(1.0)


def test_a_scale_frame_serves_the_window_scaled_and_answers_in_its_own_metres(engines, band_clouds):
    plain, scaled = engines
    clouds = band_clouds[:3]
    frames = plain.prepare_window(clouds)
    assert plain.scale_reference == 0.0 and plain.window_scale(frames) == 1.0
    assert scaled.scale_bounds == BOUNDS
    s = scaled.window_scale(frames)
    assert s == pytest.approx(1.2)
    served = scaled.served_field(frames)
    assert isinstance(served, ScaledField) and served.scale == s
    # What the network saw: the window divided by s about its anchor, at the trained count.
    shown = plain.rescaled_window(frames, s)
    by_hand = ScaledField(plain.served_field(shown), s)
    h = plain.frame.half_extent
    x = np.random.default_rng(1).uniform(-0.5 * h, 0.5 * h, (300, 3)).astype(np.float32)
    np.testing.assert_allclose(served.sdf(x), by_hand.sdf(x), atol=1e-5)
    assert served.refinement == by_hand.refinement != "off"
    # A manifest's dead zone reaches the engine's scale: 1.2 is inside (0.8, 1.25), outside (0.8, 1.1).
    for zone, expected in (((0.8, 1.25), 1.0), ((0.8, 1.1), 1.2 / 1.1)):
        scaled.scale_dead_zone = zone
        try:
            assert scaled.window_scale(frames) == pytest.approx(expected)
        finally:
            scaled.scale_dead_zone = (1.0, 1.0)
    # And its power: 1.2 measured, served at 1.2 ** 0.5.
    scaled.scale_power = 0.5
    try:
        assert scaled.window_scale(frames) == pytest.approx(1.2**0.5)
    finally:
        scaled.scale_power = 1.0
    # Whatever the request: the reconstruction, its residual and its scale are that field's.
    rec = scaled.reconstruct(clouds, resolution=24)
    assert rec.residual.scale == pytest.approx(s)
    assert rec.residual.to_dict()["scale"] == pytest.approx(s, abs=1e-3)
    assert rec.residual.median_mm == pytest.approx(plain.residual(by_hand, frames[-1]).median_mm, abs=1e-4)
    np.testing.assert_allclose(rec.mesh.vertices, plain.mesh(by_hand, 24).mesh.vertices, atol=1e-6)
    # A session's stream serves the same window the same way.
    stream = scaled.stream()
    for cloud in clouds:
        stream.add_frame(cloud)
    np.testing.assert_allclose(stream.mesh(24).mesh.vertices, rec.mesh.vertices, atol=1e-6)


def test_the_feed_forward_field_of_a_scale_frame_refines_at_its_scale(engines, band_clouds):
    plain, scaled = engines
    clouds = band_clouds[:3]
    field = scaled.window_field(clouds)
    frames = plain.prepare_window(clouds)
    s = scaled.window_scale(frames)
    assert isinstance(field, ScaledField) and field.scale == s and field.refinement == "off"
    shown = plain.rescaled_window(frames, s)
    inner = plain.field(plain.aggregate(plain.encode_frames(shown)), shown[-1].center)
    h = plain.frame.half_extent
    x = np.random.default_rng(2).uniform(-0.5 * h, 0.5 * h, (200, 3)).astype(np.float32)
    np.testing.assert_allclose(field.sdf(x), s * inner.sdf(x / np.float32(s)), atol=1e-5)
    # Refined towards a frame of the window's own units: the inner field towards that frame divided by s.
    field.refine_to(frames[-1])
    newest = frames[-1]
    held = None if newest.held_out is None else newest.held_out / np.float32(s)
    inner.refine_to(dataclasses.replace(newest, points=newest.points / np.float32(s), held_out=held))
    assert field.refinement == inner.refinement != "off" and field.refine_steps == inner.refine_steps
    np.testing.assert_allclose(field.sdf(x), s * inner.sdf(x / np.float32(s)), atol=1e-5)


def test_a_scale_frame_is_reported_and_excludes_test_time_rescaling(scaled_bundle, live_server, band_clouds):
    with pytest.raises(ValueError, match="scale frame"):
        Engine.load(scaled_bundle, dataclasses.replace(CFG, rescale=RescaleConfig(outside=(0.0, 1.125))))
    engine = Engine.load(scaled_bundle, CFG)
    try:
        with live_server(engine=engine) as srv, ParcoClient(srv.url) as c:
            with httpx.Client(base_url=srv.url) as http:
                model = http.get("/v1/model").json()
            assert model["scale_reference"] == pytest.approx(engine.scale_reference)
            assert model["scale_bounds"] == list(BOUNDS)
            assert model["scale_dead_zone"] == [1.0, 1.0]
            assert model["scale_power"] == 1.0
            session = c.create_session()
            for cloud in band_clouds[:3]:
                session.push(cloud)
            _, info = session.mesh_with_info("ply", 24)
            assert info.scale == pytest.approx(1.2, abs=1e-3)
    finally:
        engine.close()
