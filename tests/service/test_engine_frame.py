"""The engine's frame contract: the canonical anchor, sensor poses, streaming re-anchoring and the
observation residual (with the small test bundle switched to the canonical anchor)."""

from __future__ import annotations

import numpy as np
import pytest

from parco.core.frames import observation_anchor
from parco.service.engine import Engine, EngineConfig, InvalidSensorPoseError


@pytest.fixture(scope="module")
def canonical(service_bundle):
    e = Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1))
    e.anchor_mode = "observed_median"  # as a bundle exported from a canonical model declares
    yield e
    e.close()


def rotation(axis, deg):
    from parco.model.data.actions import rotvec_matrix

    a = np.asarray(axis, np.float64)
    return rotvec_matrix(a / np.linalg.norm(a) * np.deg2rad(deg))


def test_canonical_reconstruction_follows_the_band_anywhere(canonical, band_clouds):
    clouds = band_clouds[:4]
    rec = canonical.reconstruct(clouds, resolution=32)
    np.testing.assert_allclose(rec.center, observation_anchor(clouds[-1]), atol=1e-9)
    # The same band 0.5 m away (outside the fixed model domain) gives the same surface, moved.
    d = np.array([0.5, -0.3, 0.2])
    moved = canonical.reconstruct([c + d for c in clouds], resolution=32)
    assert not rec.is_empty
    np.testing.assert_allclose(moved.mesh.vertices, rec.mesh.vertices + d, atol=2e-5)
    assert moved.residual.median_mm == pytest.approx(rec.residual.median_mm, abs=1e-3)
    # A fixed-anchor model keeps its fixed domain: the far band is refused by name.
    with pytest.raises(Exception, match="inside the model domain"):
        fixed = Engine.load(canonical.bundle.directory, EngineConfig(workers=1, encoder_threads=1))
        try:
            fixed.reconstruct([c + d for c in clouds], resolution=32)
        finally:
            fixed.close()


def test_sensor_pose_maps_sensor_clouds_into_the_world(canonical, band_clouds):
    clouds = band_clouds[:3]
    pose = np.eye(4)
    pose[:3, :3] = rotation([1, 2, 3], 70)
    pose[:3, 3] = [0.4, -0.2, 0.9]
    sensor = [(c - pose[:3, 3]) @ pose[:3, :3] for c in clouds]  # inverse of world = R p + t
    world = canonical.reconstruct(clouds, resolution=32)
    via_pose = canonical.reconstruct(sensor, resolution=32, sensor_pose=pose)
    np.testing.assert_allclose(via_pose.center, world.center, atol=1e-9)
    np.testing.assert_allclose(via_pose.mesh.vertices, world.mesh.vertices, atol=2e-5)
    assert canonical.sensor_pose(pose.ravel().tolist()).shape == (4, 4)  # 16 numbers, row-major


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "rotation"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "rotation"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
        ("not a pose", "4x4"),
    ],
)
def test_bad_sensor_poses_are_named_and_change_nothing(canonical, band_clouds, pose, message):
    stream = canonical.stream(window=3)
    stream.add_frame(band_clouds[0])
    before = (len(stream), stream.frames_seen, stream.center.copy())
    with pytest.raises(InvalidSensorPoseError, match=message):
        stream.add_frame(band_clouds[1], sensor_pose=pose)
    assert (len(stream), stream.frames_seen) == before[:2]
    np.testing.assert_array_equal(stream.center, before[2])
    with pytest.raises(InvalidSensorPoseError, match=message):
        canonical.stream(sensor_pose=pose)


def test_stream_keeps_its_anchor_for_small_moves_and_recentres_for_large(canonical, band_clouds, monkeypatch):
    codes = []  # every code the engine encodes, in order
    encode = canonical.encode_prepared
    monkeypatch.setattr(canonical, "encode_prepared", lambda f: codes.append(encode(f)) or codes[-1])
    base = band_clouds[2]
    stream = canonical.stream(window=3)
    stream.add_frame(base)
    anchor = stream.center.copy()
    np.testing.assert_allclose(anchor, observation_anchor(base))
    stream.add_frame(base + np.array([0.004, 0.0, 0.0]))  # within reanchor_m (1 cm): anchor and codes kept
    np.testing.assert_array_equal(stream.center, anchor)
    assert len(codes) == 2 and len(stream) == 2  # only the new frame was encoded: the first code is kept
    assert stream.reanchors == 0
    far = base + np.array([0.08, 0.0, 0.0])
    stream.add_frame(far)  # the band moved 8 cm: re-centred on it, held frames re-encoded
    np.testing.assert_allclose(stream.center, observation_anchor(far))
    assert stream.reanchors == 1 and len(stream) >= 1
    assert len(codes) == 5  # the new frame, then the two held frames around the new anchor
    assert not np.allclose(codes[3], codes[0])  # the first frame's code changed with the anchor
    # The mesh is made around the new anchor and carries its residual.
    rec = stream.mesh(32)
    assert rec.center == pytest.approx(tuple(observation_anchor(far)))
    assert rec.residual is not None and rec.residual.median_mm >= 0


def test_residual_is_the_sdf_at_the_newest_points_and_flags_poor_fits(canonical, service_bundle, band_clouds):
    clouds = band_clouds[:2]
    frames = canonical.prepare_window(clouds)
    f = canonical.field(canonical.aggregate(np.stack([canonical.encode_prepared(p) for p in frames])))
    d = np.abs(f.sdf(frames[-1].points)) * canonical.frame.scale * 1000.0
    r = canonical.residual(f, frames[-1])
    assert r.median_mm == pytest.approx(float(np.median(d)), rel=1e-5)
    assert r.p90_mm == pytest.approx(float(np.percentile(d, 90)), rel=1e-5)
    cfg = canonical.cfg
    assert r.surface_variation == frames[-1].surface_variation < 0.1  # a band's camera cloud: a surface
    assert r.fits == (
        r.median_mm <= cfg.residual_alarm_mm
        and r.p90_mm <= cfg.residual_p90_alarm_mm
        and r.held_out_median_mm <= cfg.residual_alarm_mm
        and r.held_out_p90_mm <= cfg.residual_p90_alarm_mm
        and r.surface_variation <= cfg.volume_alarm
    )
    strict = Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1, residual_alarm_mm=0.0))
    try:
        strict.anchor_mode = "observed_median"
        assert strict.reconstruct(clouds, resolution=16).residual.fits is False
    finally:
        strict.close()
