"""A companion model: a second bundle's surface averaged with the model's where the blend rules let it,
in the engine, the settings, the HTTP and gRPC answers and the evaluation backend."""

from __future__ import annotations

import dataclasses
import json
import shutil

import httpx
import numpy as np
import pytest

from parco.clients import ParcoClient
from parco.service.app import engine_config
from parco.service.engine import Engine, EngineConfig
from parco.service.engine.engine import BlendedField
from parco.service.engine.timing import Timings


def config(companion=None) -> EngineConfig:
    # No fallback: the small model's refinements are undone by the guard (conftest.service_engine).
    refine = dataclasses.replace(EngineConfig.refine, fallback_steps=())
    return EngineConfig(workers=1, encoder_threads=1, refine=refine, views=2, blend=2, companion=companion)


@pytest.fixture
def stable_blend_topology(monkeypatch):
    """The small test model's surface is dozens of specks (genus 2, ~20 components at 48^3) whose count
    moves with the float rounding of another evaluation order; a blend of two equal fields is measured as
    its first member was (the rule that a blend must keep the topology is tested in test_views.py)."""
    monkeypatch.setattr(BlendedField, "topology", lambda self, resolution: self.members[0].guard_topology)


@pytest.fixture(scope="module")
def engines(service_bundle):
    plain = Engine.load(service_bundle, config())
    paired = Engine.load(service_bundle, config(companion=str(service_bundle)))
    yield plain, paired
    plain.close()
    paired.close()


def test_the_companion_s_surface_is_averaged_in(engines, band_clouds, stable_blend_topology):
    plain, paired = engines
    clouds = band_clouds[:3]
    alone = plain.reconstruct(clouds, resolution=24)
    both = paired.reconstruct(clouds, resolution=24)
    assert alone.residual.companion == "off" and "companion" not in alone.timings
    assert both.residual.companion == "blended" and "companion" in both.timings
    assert both.residual.to_dict()["companion"] == "blended"
    frames = paired.prepare_window(clouds)
    served = paired.served_field(frames)
    assert isinstance(served, BlendedField) and served.blended == 2 and served.companion == "blended"
    # The companion here is the same bundle: the mean of two equal fields is the field itself (in the
    # window's frame; a turned view is meshed on its own lattice, so the meshes' vertices differ).
    own = plain.served_field(plain.prepare_window(clouds))
    x = np.random.default_rng(0).uniform(-1.0, 1.0, (2000, 3)).astype(np.float32)
    np.testing.assert_allclose(served.sdf(x), own.sdf(x), atol=1e-6)
    assert both.residual.median_mm == pytest.approx(alone.residual.median_mm, abs=1e-3)
    # A request without blending serves the model's own field, the companion not consulted.
    fast = paired.reconstruct(clouds, resolution=24, quality=paired.quality(1, 1))
    assert fast.residual.companion == "off" and "companion" not in fast.timings


def test_a_companion_whose_topology_differs_is_declined(engines, band_clouds, monkeypatch):
    _, paired = engines
    clouds = band_clouds[:3]
    companion = paired.companion
    original = companion.own_field

    def other_topology(*args, **kwargs):
        f = original(*args, **kwargs)
        genus, components = f.guard_topology
        f.guard_topology = (genus + 1, components)
        return f

    monkeypatch.setattr(companion, "own_field", other_topology)
    own_fields = []
    own_field = paired.own_field
    monkeypatch.setattr(
        paired, "own_field", lambda *a, **k: own_fields.append(own_field(*a, **k)) or own_fields[-1]
    )
    frames = paired.prepare_window(clouds)
    served = paired.served_field(frames)
    own = own_fields[0]
    assert served.companion == "declined" and not isinstance(served, BlendedField)
    assert own.companion == "off"  # the model's own field is not marked (a stream may cache it)
    x = frames[-1].points
    np.testing.assert_allclose(served.sdf(x), own.sdf(x), atol=1e-6)


def test_a_companion_that_reads_windows_otherwise_is_refused(service_bundle, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(service_bundle, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["points_per_frame"] = int(manifest["points_per_frame"]) * 2
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="points_per_frame differs"):
        Engine.load(service_bundle, config(companion=str(other)))
    with pytest.raises(Exception, match="no model bundle"):
        Engine.load(service_bundle, config(companion=str(tmp_path / "missing")))


def test_the_service_serves_with_a_companion_when_set(
    live_server, service_bundle, band_clouds, monkeypatch, stable_blend_topology
):
    monkeypatch.setenv("PARCO_COMPANION_MODEL", str(service_bundle))
    from parco.service.settings import Settings

    assert engine_config(Settings()).companion == str(service_bundle)
    monkeypatch.delenv("PARCO_COMPANION_MODEL")
    assert engine_config(Settings()).companion is None
    with (
        live_server(engine=None, companion_model=service_bundle, views=2, blend=2) as srv,
        ParcoClient(srv.url) as c,
    ):
        c.wait_ready(timeout=60)
        m = c.model()
        assert m["companion"]["method"] == m["method"] and "checkpoint" in m["companion"]
        with c.create_session() as s:
            for cloud in band_clouds[:3]:
                s.push(cloud)
            _, info = s.mesh_with_info("ply", 16)
            assert info.companion == "blended"
            one = s.mesh_with_info("ply", 16, blend=1)[1]
            assert one.companion == "off"
            r = httpx.post(f"{srv.url}/v1/sessions/{s.id}/sdf", json={"points": band_clouds[2][:5].tolist()})
            assert r.status_code == 200 and r.json()["residual"]["companion"] == "blended"
            assert r.headers["parco-companion"] == "blended"


def test_the_evaluation_backend_takes_a_companion(service_bundle):
    from parco.bench.served_eval import EngineBackend

    b = EngineBackend(service_bundle, companion=str(service_bundle))
    try:
        assert b.engine.companion is not None and f"companion {service_bundle}" in b.label
    finally:
        b.engine.close()
    b = EngineBackend(service_bundle, companion=str(service_bundle), companion_views=2)
    try:
        assert b.engine.cfg.companion_views == 2 and "serving 2 of the views" in b.label
    finally:
        b.engine.close()


def test_the_shipped_companion_reads_the_bundled_model_s_windows():
    from parco.service.engine import COMPANION_MODEL_DIR, DEFAULT_MODEL_DIR

    e = Engine.load(
        DEFAULT_MODEL_DIR, EngineConfig(workers=1, encoder_threads=1, companion=str(COMPANION_MODEL_DIR))
    )
    try:
        # The bundled model is stage 14 (a scale frame), its companion stage 7 (the default before it).
        assert e.scale_reference > 0 and e.manifest.checkpoint["file"] == "stage14_half.pt"
        assert e.companion is not None and e.companion.scale_reference == 0
        assert e.companion.manifest.checkpoint["file"] == "parco_broad.pt"
        assert e.manifest.checkpoint["sha256"] != e.companion.manifest.checkpoint["sha256"]
    finally:
        e.close()


# ---- shared views (EngineConfig.companion_views) ----------------------------------------------------


def shared_config(companion, k=1, views=2, blend=2) -> EngineConfig:
    return dataclasses.replace(config(companion), views=views, blend=blend, companion_views=k)


def test_shared_views_serve_what_one_bundle_serves_when_the_companion_is_the_same(
    engines, service_bundle, band_clouds, stable_blend_topology
):
    plain, _ = engines
    clouds = band_clouds[:3]
    shared = Engine.load(service_bundle, shared_config(str(service_bundle)))
    try:
        frames = shared.prepare_window(clouds)
        served = shared.served_field(frames)
        alone = plain.served_field(plain.prepare_window(clouds))
        # The companion is the same bundle and serves view 1 with the same rotation: the same choice, the
        # same blend, the same field; only who served which view differs.
        assert served.blended == alone.blended and served.view == alone.view
        x = np.random.default_rng(0).uniform(-1.0, 1.0, (2000, 3)).astype(np.float32)
        np.testing.assert_allclose(served.sdf(x), alone.sdf(x), atol=1e-6)
        members = served.members if isinstance(served, BlendedField) else (served,)
        theirs = [m.engine is shared.companion for m in members]
        assert [m.view == 1 for m in members] == theirs  # view 1 is the companion's, view 0 this bundle's
        assert served.companion == ("chosen" if theirs[0] else "blended" if any(theirs) else "declined")
        rec = shared.reconstruct(clouds, resolution=24)
        assert rec.residual.companion == served.companion and "companion" in rec.timings
        # One view: this bundle's alone, the companion not consulted.
        fast = shared.reconstruct(clouds, resolution=24, quality=shared.quality(1, 1))
        assert fast.residual.companion == "off" and "companion" not in fast.timings
    finally:
        shared.close()


def test_shared_views_choose_across_both_bundles(service_bundle, band_clouds, monkeypatch):
    """The choice runs over all the views: a companion view with a hole that fits the newest frame best is
    served; one without a hole is not while a view of this bundle has one."""
    shared = Engine.load(service_bundle, shared_config(str(service_bundle), k=1, blend=1))
    try:
        frames = shared.prepare_window(band_clouds[:3])

        def with_topology(engine, genus, median_mm):
            original = engine._scored_views

            def scored(*args, **kwargs):
                out = []
                for f, r in original(*args, **kwargs):
                    f.guard_topology = (genus, 1)
                    out.append((f, dataclasses.replace(r, median_mm=median_mm)))
                return out

            monkeypatch.setattr(engine, "_scored_views", scored)

        with_topology(shared, 1, 3.0)
        with_topology(shared.companion, 1, 1.0)
        served = shared.served_field(frames)
        assert served.engine is shared.companion and served.view == 1 and served.companion == "chosen"
        monkeypatch.undo()
        with_topology(shared, 1, 3.0)
        with_topology(shared.companion, 0, 1.0)  # closer, but without a hole
        served = shared.served_field(frames)
        assert served.engine is shared and served.view == 0 and served.companion == "declined"
    finally:
        shared.close()


def test_shared_views_are_served_in_the_companion_s_scale_frame(service_bundle, scaled_bundle, band_clouds):
    from parco.service.engine.engine import ScaledField

    shared = Engine.load(service_bundle, shared_config(str(scaled_bundle), k=1, blend=1))
    scaled = Engine.load(scaled_bundle, dataclasses.replace(config(), views=2, blend=1))
    try:
        frames = shared.prepare_window(band_clouds[:3])
        ((f, r),) = shared.companion.frame_views(frames, [1], None, Timings(), None, None)
        assert isinstance(f, ScaledField) and f.scale == pytest.approx(1.2) and f.view == 1
        # As the scale frame's own engine serves its view 1: the window shown 1.2 times smaller, refined,
        # its surface s g(x / s), its residual at the newest frame as sent.
        shown, s = scaled.scaled_window(frames)
        inner = scaled._scored_views(shown, [1], None, Timings(), None, scaled.fit_points(shown))[0][0]
        x = np.random.default_rng(1).uniform(-0.8, 0.8, (1000, 3)).astype(np.float32)
        np.testing.assert_allclose(f.sdf(x), ScaledField(inner, s).sdf(x), atol=1e-6)
        assert r.median_mm == pytest.approx(scaled.residual(ScaledField(inner, s), frames[-1]).median_mm)
    finally:
        shared.close()
        scaled.close()


def test_a_stream_caches_only_this_bundle_s_views(service_bundle, band_clouds, stable_blend_topology):
    from parco.service.engine.stream import FrameStream

    shared = Engine.load(service_bundle, shared_config(str(service_bundle), k=2, views=3))
    try:
        stream = FrameStream(shared)
        encoded = []
        view_code = stream._view_code
        stream._view_code = lambda f, v: encoded.append(v) or view_code(f, v)
        for cloud in band_clouds[:3]:
            stream.add_world(cloud)
        served = stream.field()
        assert set(encoded) == set()  # views 1 and 2 are the companion's: this bundle encodes no turned view
        assert set(stream._window.views) == {0}
        cached = stream._window.views[0][0]
        assert cached.companion == "off"  # a served copy is marked, never the cached view
        assert served.companion in ("chosen", "blended", "declined")
    finally:
        shared.close()


def test_shared_views_settings_and_refusals(service_bundle, monkeypatch):
    from parco.service.settings import Settings

    monkeypatch.setenv("PARCO_COMPANION_MODEL", str(service_bundle))
    monkeypatch.setenv("PARCO_COMPANION_VIEWS", "2")
    cfg = engine_config(Settings())
    assert cfg.companion == str(service_bundle) and cfg.companion_views == 2
    with pytest.raises(ValueError, match="companion_views must be >= 0"):
        Engine.load(service_bundle, shared_config(str(service_bundle), k=-1))
    rescaled = dataclasses.replace(
        shared_config(str(service_bundle)),
        rescale=dataclasses.replace(EngineConfig.rescale, outside=(0.0, 1.1)),
    )
    with pytest.raises(ValueError, match="companion_views and test-time rescaling"):
        Engine.load(service_bundle, rescaled)
    e = Engine.load(service_bundle, shared_config(str(service_bundle), k=4, views=3))
    try:
        assert e.shared_views(e.quality(3, 2)) == 2 and e.shared_views(e.quality(1, 1)) == 0
    finally:
        e.close()
