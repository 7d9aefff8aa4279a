"""Engine contracts: numpy and onnxruntime evaluators == torch, sparse == dense meshes with the right
topology, world-frame output, streaming with cached codes, input validation, bundle integrity, and a
run with torch blocked."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from parco.core.frames import ModelFrame
from parco.core.mesh import Mesh
from parco.core.metrics import chamfer_distance
from parco.export.onnx_export import export_model
from parco.model.config import apply_overrides, cpu
from parco.model.decoder import fit_base_
from parco.model.network import build_model
from parco.service.engine import (
    DEFAULT_MODEL_DIR,
    BundleError,
    BundleIntegrityError,
    Engine,
    EngineConfig,
    InvalidCenterError,
    InvalidMeshRequestError,
    InvalidPointsError,
    InvalidWindowError,
    TooFewPointsError,
    TooManyPointsError,
    load_bundle,
)
from tests.support import SMALL_MODEL, run_without_torch

FRAME = ModelFrame()
# The band at rest in model units: centreline radius 7.5 cm, tube 2.5 cm, lying on the table (z = 2.5 cm).
BIG, SMALL_R, CZ = 0.075 / 0.15, 0.025 / 0.15, (0.025 - 0.12) / 0.15


def torus_sdf(p: np.ndarray) -> np.ndarray:
    q = np.sqrt((np.hypot(p[..., 0], p[..., 1]) - BIG) ** 2 + (p[..., 2] - CZ) ** 2)
    return q - SMALL_R


def torus_clouds(T: int, n: int = 1500, seed: int = 0) -> list[np.ndarray]:
    """T partial views (world meters) of the band at rest: the half of the torus facing a random side."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(T):
        u, v = rng.uniform(0, 2 * np.pi, (2, 4 * n))
        nrm = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], -1)
        p = np.stack([BIG * np.cos(u), BIG * np.sin(u), np.full_like(u, CZ)], -1) + SMALL_R * nrm
        d = rng.normal(size=3)
        out.append(FRAME.to_world(p[nrm @ d < 0][:n]).astype(np.float64))
    return out


def fit_to_torus_(model, steps: int = 200) -> float:
    """L1-fit the bare decoder (FiLM shifts 0) to the band's torus, so the field has a genus-1 surface."""
    rng = np.random.default_rng(0)
    near = FRAME.to_model(torus_clouds(1, 8000)[0])
    x = np.concatenate([rng.uniform(-1.6, 1.6, (8000, 3)), near + rng.normal(0, 0.03, near.shape)])
    x = x.astype(np.float32)
    xt, yt = torch.from_numpy(x), torch.from_numpy(torus_sdf(x).astype(np.float32))
    gen = torch.Generator().manual_seed(0)
    picks = (torch.randint(0, len(xt), (1024,), generator=gen) for _ in range(steps))
    return fit_base_(model.decoder, ((xt[i][None], yt[i][None]) for i in picks), lr=1e-3)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: a second thread only adds contention (8x slower measured)
    try:
        cfg = apply_overrides(cpu(), SMALL_MODEL)
        model = build_model(cfg, fit_init=False)
        assert fit_to_torus_(model) < 0.04
        out = tmp_path_factory.mktemp("bundle")
        export_model(model.eval(), cfg, FRAME, out)
    finally:
        torch.set_num_threads(threads)
    return model.eval(), out


@pytest.fixture(scope="module")
def engine(bundle):
    e = Engine.load(bundle[1])
    yield e
    e.close()


@pytest.fixture(scope="module")
def field(engine):
    return engine.window_field(torus_clouds(4))


def test_default_model_dir_is_service_bundled():
    assert DEFAULT_MODEL_DIR == Path(__file__).resolve().parents[2] / "service" / "bundled"


@pytest.mark.parametrize("backend", ["numpy", "onnxruntime"])
def test_evaluators_match_torch(bundle, backend):
    model, out = bundle
    eng = Engine.load(out, EngineConfig(backend=backend, block=700, ort_block=900))  # uneven blocks
    clouds = torus_clouds(3, seed=1)
    f = eng.window_field(clouds)
    obs = torch.from_numpy(np.stack([eng.prepare(c).points for c in clouds]))[None]
    x = np.random.default_rng(0).uniform(-1.6, 1.6, (5000, 3)).astype(np.float32)
    with torch.no_grad():
        z = model.encode(obs)
        ft, gt = model.sdf_and_grad(torch.from_numpy(x)[None], z)
    assert np.abs(f.z - z[0].numpy()).max() <= 1e-4
    assert np.abs(f.sdf(x) - ft[0].numpy()).max() <= 1e-4
    fv, gv = f.sdf_and_grad(x)
    assert np.abs(fv - ft[0].numpy()).max() <= 1e-4
    assert np.abs(gv - gt[0].numpy()).max() <= 1e-3 * max(1.0, gt.abs().max().item())
    assert f.sdf(x[:1]).shape == (1,) and f.sdf(np.zeros((0, 3))).shape == (0,)
    eng.close()


def test_prepare_is_deterministic_and_reaches_trained_count(engine):
    rng = np.random.default_rng(0)
    big = FRAME.to_world(rng.uniform(-1, 1, (5000, 3)))
    a, b = engine.prepare(big), engine.prepare(big.copy())
    assert a.points.shape == (128, 3) and a.points.dtype == np.float32
    np.testing.assert_array_equal(a.points, b.points)
    few = engine.prepare(big[:20])  # fewer than trained: all points kept, some repeated
    assert few.points.shape == (128, 3) and len(np.unique(few.points, axis=0)) == 20
    outside = np.concatenate([big[:100], big[:50] + np.array([1.0, 0.0, 0.0])])  # 50 points a metre away
    p = engine.prepare(outside)
    assert (p.n_input, p.n_inside) == (150, 100) and np.abs(p.points).max() <= 1.6
    # A per-request centre moves the model frame with the cloud.
    c = np.array([0.3, -0.2, 0.5])
    shifted = engine.prepare(big + (c - np.asarray(FRAME.center)), center=c)
    np.testing.assert_allclose(shifted.points, a.points, atol=1e-5)


@pytest.mark.parametrize(
    "points, error, words",
    [
        (np.zeros((100, 2)), InvalidPointsError, "shape (N, 3)"),
        (np.zeros((3, 100, 3)), InvalidPointsError, "shape (N, 3)"),
        ([["a", "b", "c"]] * 50, InvalidPointsError, "numeric"),
        (np.full((100, 3), np.nan), InvalidPointsError, "non-finite"),
        (np.zeros((5, 3)), TooFewPointsError, "at least 16"),
        (np.zeros((3000, 3)), TooManyPointsError, "at most 2000"),
        (np.full((100, 3), 120.0), TooFewPointsError, "meters"),  # millimetres: nothing inside the domain
    ],
)
def test_invalid_points_are_named(bundle, points, error, words):
    eng = Engine.load(bundle[1], EngineConfig(max_points=2000))
    with pytest.raises(error) as info:
        eng.prepare(points)
    assert words in str(info.value)
    assert isinstance(info.value, ValueError)  # every caller mistake is also a ValueError
    eng.close()


def test_invalid_requests_are_named(engine, field):
    clouds = torus_clouds(5)
    with pytest.raises(InvalidWindowError, match="at most T = 4"):
        engine.reconstruct(clouds)
    with pytest.raises(InvalidWindowError, match="at least one frame"):
        engine.reconstruct([])
    with pytest.raises(InvalidWindowError, match=r"shape \(T', 64\)"):
        engine.aggregate(np.zeros((2, 10)))
    with pytest.raises(InvalidCenterError, match="shape"):
        engine.prepare(clouds[0], center=[0.0, 0.1])
    with pytest.raises(InvalidCenterError, match="non-finite"):
        engine.stream(center=[0.0, np.inf, 0.0])
    with pytest.raises(InvalidMeshRequestError, match="resolution"):
        engine.mesh(field, resolution=4)
    with pytest.raises(InvalidMeshRequestError, match="method"):
        engine.mesh(field, method="octree")
    with pytest.raises(InvalidWindowError, match="no frames"):
        engine.stream().field()


def test_sparse_equals_dense_with_band_topology(engine, field):
    """The narrow band gives the dense grid's mesh; the surface is one closed genus-1 tube."""
    for r in (48, 81):  # 81: R - 1 is not a multiple of the coarse step
        sparse = engine.mesh(field, r, "sparse")
        dense = engine.mesh(field, r, "dense")
        assert sparse.stats.n_evaluations < dense.stats.n_evaluations == r**3
        voxel_m = FRAME.voxel_size(r) * FRAME.scale
        assert len(sparse.mesh.vertices) == len(dense.mesh.vertices)
        assert chamfer_distance(sparse.mesh.vertices, dense.mesh.vertices) < 0.05 * voxel_m
        t = sparse.topology
        assert (t.genus, t.components, t.watertight) == (1, 1, True), t
        assert not sparse.is_empty
    # World meters: the ring around the table frame's origin, 2.5 cm up; outward unit normals.
    v, n = sparse.mesh.vertices.astype(np.float64), sparse.mesh.vertex_normals.astype(np.float64)
    assert np.abs(np.linalg.norm(n, axis=1) - 1).max() < 1e-4
    radial = np.hypot(v[:, 0], v[:, 1])
    assert 0.1 - 0.01 < radial.max() < 0.1 + 0.01 and abs(v[:, 2].mean() - 0.025) < 0.005
    model_v = FRAME.to_model(v)
    q = np.stack([model_v[:, 0], model_v[:, 1], np.zeros(len(v))], -1)
    q[:, :2] *= BIG / np.maximum(np.hypot(model_v[:, 0], model_v[:, 1]), 1e-9)[:, None]
    q[:, 2] = CZ
    true_n = (model_v - q) / np.linalg.norm(model_v - q, axis=1, keepdims=True)
    assert np.median(np.sum(n * true_n, axis=1)) > 0.95


def test_center_translates_the_mesh(engine):
    clouds = torus_clouds(2, seed=3)
    c = np.array([0.5, 0.25, 0.3])
    moved = [p + (c - np.asarray(FRAME.center)) for p in clouds]
    a = engine.reconstruct(clouds, resolution=40)
    b = engine.reconstruct(moved, center=c, resolution=40)
    shift = np.broadcast_to(c - np.asarray(FRAME.center), a.mesh.vertices.shape)
    np.testing.assert_allclose(b.mesh.vertices - a.mesh.vertices, shift, atol=1e-5)
    stages = {"encode", "aggregate", "modulate", "refine", "guard", "views", "blend", "mesh", "total"}
    assert set(a.timings) == stages  # the default engine: 5 test-time views, one chosen, a blend tried


def test_field_without_surface_gives_an_empty_mesh(engine, field):
    far = engine.field(field.z)
    far.onnx_params["b_out"] = np.array([100.0], np.float32)  # f > 0 everywhere in the domain
    far.params = type(far.params)(far.params.weights, far.params.biases, far.params.w_out, np.float32(100.0))
    for method in ("sparse", "dense"):
        rec = engine.mesh(far, 32, method)
        assert rec.is_empty and rec.mesh.is_empty and rec.stats.n_evaluations > 0
        assert rec.topology.n_faces == 0
    assert Mesh.from_bytes(rec.to_bytes("glb"), "glb").is_empty


def test_mesh_formats_load_back(engine, field):
    rec = engine.mesh(field, 40)
    glb = rec.to_bytes("glb")
    assert glb[:4] == b"glTF"
    scene = trimesh.load(trimesh.util.wrap_as_stream(glb), file_type="glb")
    loaded = next(iter(scene.geometry.values()))
    assert len(loaded.vertices) == len(rec.mesh.vertices) and len(loaded.faces) == len(rec.mesh.faces)
    np.testing.assert_allclose(loaded.bounds, [rec.mesh.vertices.min(0), rec.mesh.vertices.max(0)], atol=1e-6)
    back = Mesh.from_bytes(rec.to_bytes("ply"), "ply")
    assert back.topology.genus == 1 and back.topology.watertight
    assert rec.to_bytes("OBJ").startswith(b"#") or b"v " in rec.to_bytes("obj")
    with pytest.raises(InvalidMeshRequestError, match="format"):
        rec.to_bytes("stl")
    # The facts a caller reports are JSON-ready.
    json.dumps(
        {
            "topology": rec.topology.to_dict(),
            "stats": rec.stats.to_dict(),
            "timings": dict(rec.timings),
            "center": list(rec.center),
        }
    )


def test_stream_caches_codes_and_encodes_one_frame_per_add(engine, monkeypatch):
    clouds = torus_clouds(6, seed=2)
    stream = engine.stream()
    calls = []
    encode = engine.encode_prepared
    monkeypatch.setattr(engine, "encode_prepared", lambda f: calls.append(1) or encode(f))
    for i, c in enumerate(clouds):
        stream.add_frame(c)
        assert len(calls) == i + 1  # one encoding per new frame, whatever the window holds
        assert len(stream) == min(i + 1, 4)
    monkeypatch.undo()
    ref = engine.window_field(clouds[-4:])  # the newest T frames, oldest first
    np.testing.assert_allclose(stream.field().z, ref.z, atol=1e-6)
    assert stream.field() is stream.field()  # aggregated once per new frame
    assert stream.frames_seen == 6
    assert not stream.mesh(32).is_empty
    fresh = engine.stream()  # a stream starts empty: no codes, no field
    assert len(fresh) == 0 and fresh.frames_seen == 0
    with pytest.raises(InvalidWindowError, match="no frames"):
        fresh.field()


def test_tampered_or_broken_bundle_is_refused(bundle, tmp_path):
    src = bundle[1]
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    data = bytearray((bad / "decoder.onnx").read_bytes())
    data[-10] ^= 0xFF
    (bad / "decoder.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleIntegrityError, match=r"decoder\.onnx: sha256"):
        Engine.load(bad)
    (bad / "decoder.onnx").unlink()
    with pytest.raises(BundleError, match="cannot read"):
        load_bundle(bad)
    with pytest.raises(BundleError, match=r"missing manifest\.json"):
        load_bundle(tmp_path / "nowhere")
    shutil.copytree(src, tmp_path / "fmt")
    m = json.loads((tmp_path / "fmt" / "manifest.json").read_text())
    m["version"] = 99
    (tmp_path / "fmt" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="version 99"):
        load_bundle(tmp_path / "fmt")
    assert load_bundle(src).manifest.window == 4  # the original still loads


def test_engine_runs_with_torch_blocked(bundle):
    out = run_without_torch(f"""
        import numpy as np
        from parco.service.engine import Engine
        eng = Engine.load({str(bundle[1])!r})
        rng = np.random.default_rng(0)
        u, v = rng.uniform(0, 2 * np.pi, (2, 2000))
        p = np.stack([0.075 + 0.025 * np.cos(v), np.zeros_like(u), 0.025 + 0.025 * np.sin(v)], -1)
        p = np.stack([p[:, 0] * np.cos(u), p[:, 0] * np.sin(u), p[:, 2]], -1)
        rec = eng.reconstruct([p, p[::2]], resolution=40)
        glb = rec.to_bytes("glb")
        assert "torch" not in sys.modules and "parco.export.onnx_export" not in sys.modules
        print(rec.topology.genus, len(glb) > 1000)
    """)
    assert out.stdout.split() == ["1", "True"]


HISTORY = """
import hashlib, sys
import numpy as np
from parco.service.engine import Engine, EngineConfig

rng = np.random.default_rng(0)
t = np.linspace(0, 2 * np.pi, 600)
ring = np.stack([0.05 * np.cos(t), 0.04 * np.sin(t), 0.01 + 0 * t], 1) + rng.normal(0, 0.001, (600, 3))
engine = Engine.load(sys.argv[1], EngineConfig(workers=2))

def digest():
    stream = engine.stream()
    stream.add_frame(ring)
    return hashlib.sha256(stream.mesh(32).to_bytes("ply")).hexdigest()

first = digest()
engine.reconstruct([ring], resolution=96)  # large evaluations on the SIREN pool's threads
print(first == digest())
"""


def test_an_answer_does_not_depend_on_the_requests_before_it():
    """The same window gives the same bytes as a fresh engine's first answer and after others: the SIREN
    pool starts its threads at load, since their BLAS set-up changes every thread's (``BlockPool``).
    Before that fix the first mesh of a fresh process differed from every later one. A fresh process,
    as a replica is (this one has run other engines)."""
    import subprocess
    import sys

    from parco.service.engine.bundle import DEFAULT_MODEL_DIR

    r = subprocess.run(
        [sys.executable, "-c", HISTORY, str(DEFAULT_MODEL_DIR)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "True"
