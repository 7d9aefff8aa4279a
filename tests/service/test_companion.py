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


def test_the_shipped_companion_reads_the_bundled_model_s_windows():
    from parco.service.engine import COMPANION_MODEL_DIR, DEFAULT_MODEL_DIR

    e = Engine.load(
        DEFAULT_MODEL_DIR, EngineConfig(workers=1, encoder_threads=1, companion=str(COMPANION_MODEL_DIR))
    )
    try:
        assert e.companion is not None and e.companion.scale_reference > 0  # stage 14: a scale frame
        assert e.companion.manifest.checkpoint["file"] == "stage14_half.pt"
        assert e.manifest.checkpoint["sha256"] != e.companion.manifest.checkpoint["sha256"]
    finally:
        e.close()
