"""The bundled default model (service/bundled/, what `make serve` loads): it loads with its hashes
checked, is stage 14 with its test suites' figures recorded as committed, reconstructs the band from
partial views, and sparse meshing equals dense on it."""

import json
from pathlib import Path

import numpy as np
import pytest

from parco.core.frames import DEFAULT_FRAME as FRAME
from parco.core.frames import ModelFrame
from parco.core.metrics import chamfer_distance
from parco.core.tube import Tube
from parco.model.data.band import DEFAULT_BAND
from parco.model.data.observe import mask_augment
from parco.service.engine import DEFAULT_MODEL_DIR, Engine, EngineConfig


@pytest.fixture(scope="module")
def engine():
    e = Engine.load(DEFAULT_MODEL_DIR, EngineConfig(workers=1, encoder_threads=1))
    yield e
    e.close()


@pytest.fixture(scope="module")
def rest_window(engine):
    """Four masked partial views (world meters) of the band resting on the table, and its true surface."""
    tube = Tube.from_nodes(DEFAULT_BAND.rest_nodes(), np.full(DEFAULT_BAND.n_nodes, DEFAULT_BAND.tube_radius))
    rng = np.random.default_rng(0)
    pts, nrm = tube.sample_surface(8192, rng)
    model_pts = FRAME.to_model(pts)
    views = [FRAME.to_world(mask_augment(model_pts, nrm, rng).points) for _ in range(engine.manifest.window)]
    return views, pts


def test_bundled_model_is_the_trained_parco_default(engine):
    m = engine.manifest
    assert m.method == "parco" and m.window == 4
    assert ModelFrame.from_dict(m.frame) == FRAME


def test_bundled_model_is_stage_14_with_its_suites_recorded(engine):
    """The bundled model is stage 14 (a partial frame of scale), and its manifest carries the served-path
    figures of its two test suites, the ones committed in results/v2/stage14_alone/ (the README's)."""
    m = engine.manifest
    assert m.checkpoint["file"] == "stage14_half.pt"
    assert (m.scale_reference, m.scale_power) == (0.34, 0.5) and engine.scale_reference == 0.34
    served = m.metrics["served_evaluation"]
    assert set(served) == {"suite_in", "suite_shifted"}
    results = Path(__file__).resolve().parents[2] / "results" / "v2" / "stage14_alone"
    for suite, entry in served.items():
        summary = json.loads((results / suite / "summary.json").read_text())
        assert summary["checkpoint"]["sha256"] == m.checkpoint["sha256"]
        for kind in ("camera", "masking"):
            got, want = entry["observations"][kind], summary["observations"][kind]
            assert got["frames"] == want["frames"] == 69
            assert (got["tsr"], got["cd_mm_mean"]) == (want["tsr"], want["cd_mm_mean"])


def test_bundled_model_reconstructs_the_resting_band(engine, rest_window):
    views, surface = rest_window
    rec = engine.reconstruct(views, resolution=96)
    t = rec.topology
    assert (t.genus, t.components, t.watertight) == (1, 1, True)
    assert chamfer_distance(rec.mesh.vertices, surface) < 0.010  # meters


def test_sparse_equals_dense_on_the_bundled_model(engine, rest_window):
    views, _ = rest_window
    field = engine.window_field(views)
    sparse, dense = engine.mesh(field, 64, "sparse"), engine.mesh(field, 64, "dense")
    assert sparse.stats.n_evaluations * 5 < dense.stats.n_evaluations
    # The same surface: topology exactly (genus, components, watertightness, Euler characteristic) and
    # the vertices within half a voxel. The triangle counts may differ by a few slivers: the network is
    # evaluated in different batches by the two methods, and on some CPUs OpenBLAS's sgemm gives a row a
    # result that depends on its place in the batch (~1e-7 apart; seen on an AMD EPYC, where 4,044 vs
    # 4,040 faces came out), which marching cubes turns into a sliver where a value is that close to 0.
    s, d = sparse.topology, dense.topology
    assert (s.genus, s.components, s.watertight, s.euler) == (d.genus, d.components, d.watertight, d.euler)
    assert abs(s.n_faces - d.n_faces) <= 0.005 * d.n_faces
    voxel_m = FRAME.voxel_size(64) * FRAME.scale
    assert chamfer_distance(sparse.mesh.vertices, dense.mesh.vertices) < 0.5 * voxel_m
