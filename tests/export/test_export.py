"""Export contracts: the bundle's files and manifest, onnx.checker, and onnxruntime == torch on real
data windows for several point counts N, window lengths T' and query counts Q."""

import argparse
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from parco.core.frames import ModelFrame
from parco.core.manifest import GRAPHS, Manifest, sha256_file
from parco.export.cli import add_parser
from parco.export.onnx_export import ExportError, export_checkpoint, export_model
from parco.model.checkpoint import save_checkpoint
from parco.model.config import apply_overrides, cpu
from parco.model.data.dataset import BandDataset, GenerateConfig, generate
from parco.model.data.windows import WindowConfig, WindowDataset
from parco.model.network import build_model
from tests.support import SMALL_MODEL

TOL = 1e-4  # model units


def small_cfg(*extra: str):
    return apply_overrides(cpu(), [*SMALL_MODEL, *extra])


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Small matrices: on the shared 2-core machine a second torch thread only adds contention."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    generate(
        root,
        GenerateConfig(sequences=2, frames=12, surface_points=1024, workers=1, camera="none"),
        progress=False,
    )
    return BandDataset(root)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    cfg = small_cfg()
    model = build_model(cfg, fit_init=False).eval()
    out = tmp_path_factory.mktemp("bundle")
    manifest = export_model(
        model,
        cfg,
        ModelFrame(),
        out,
        metrics={"val": {"chamfer_mm": np.float32(1.5)}},
        checkpoint={"step": 7},
    )
    return model, cfg, out, manifest


def sessions(out, manifest):
    return {
        r: ort.InferenceSession(str(out / manifest.files[r].path), providers=["CPUExecutionProvider"])
        for r in GRAPHS
    }


def test_bundle_files_manifest_and_checker(exported):
    _, cfg, out, manifest = exported
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{g}.onnx" for g in GRAPHS] + ["manifest.json"])
    for role in GRAPHS:
        entry = manifest.files[role]
        onnx.checker.check_model(onnx.load(str(out / entry.path)), full_check=True)
        assert entry.sha256 == sha256_file(out / entry.path)
        assert entry.bytes == (out / entry.path).stat().st_size
        assert onnx.load(str(out / entry.path)).opset_import[0].version == manifest.opset >= 17
    m = Manifest.read(out)  # the JSON round trip
    assert m == manifest
    raw = json.loads((out / "manifest.json").read_text())
    assert raw["window"] == cfg.data.window == 4 and raw["points_per_frame"] == 128 and raw["code_dim"] == 64
    assert raw["frame"] == ModelFrame().to_dict()
    assert raw["domain"]["half_extent"] == 1.6 and raw["domain"]["min"] == [-1.6] * 3
    assert raw["config"] == cfg.to_dict() and raw["method"] == "parco"
    assert raw["versions"]["torch"] == torch.__version__ and raw["versions"]["onnx"] == onnx.__version__
    assert raw["metrics"] == {"val": {"chamfer_mm": 1.5}} and raw["checkpoint"] == {"step": 7}
    assert raw["export_check"]["sdf"] <= TOL
    assert raw["siren"]["n_layers"] == cfg.decoder.n_hidden and raw["siren"]["hidden"] == 64


def test_dynamic_axes(exported):
    _, cfg, out, manifest = exported
    s = sessions(out, manifest)
    assert s["encoder"].get_inputs()[0].shape == ["n_points", 3]
    assert s["aggregator"].get_inputs()[0].shape == ["n_frames", cfg.encoder.code_dim]
    assert s["decoder"].get_inputs()[0].shape == ["n_queries", 3]
    assert s["decoder_grad"].get_outputs()[1].shape == ["n_queries", 3]


@pytest.mark.parametrize("n_points", [64, 128, 300])
def test_onnxruntime_matches_torch_on_data_windows(exported, data, n_points):
    model, _, out, manifest = exported
    s = sessions(out, manifest)
    windows = WindowDataset(
        data, "train", WindowConfig(window=4, points_per_frame=n_points, surface_points=512)
    )
    names = manifest.siren.param_names
    rng = np.random.default_rng(n_points)
    for i, n_frames, n_queries in [(0, 1, 1), (5, 2, 37), (len(windows) - 1, 3, 600), (3, 4, 3000)]:
        item = windows[i]
        obs = item["observations"][-n_frames:]  # (T', N, 3) model units, oldest first
        q = np.concatenate([item["surface_points"], rng.uniform(-1.6, 1.6, (n_queries, 3))])[:n_queries]
        q = q.astype(np.float32)
        with torch.no_grad():
            codes_t = model.encode_frames(torch.from_numpy(obs)[None])[0]
            z_t = model.aggregate(codes_t[None])
            f_t, g_t = model.sdf_and_grad(torch.from_numpy(q)[None], z_t)
        codes = np.stack([s["encoder"].run(None, {"points": o})[0] for o in obs])
        z = s["aggregator"].run(None, {"codes": codes})[0]
        params = dict(zip(names, s["modulator"].run(None, {"z": z}), strict=True))
        f = s["decoder"].run(None, {"points": q, **params})[0]
        f2, g = s["decoder_grad"].run(None, {"points": q, **params})
        assert codes.shape == (n_frames, 64) and z.shape == (64,) and f.shape == (n_queries,)
        assert np.abs(codes - codes_t.numpy()).max() <= TOL
        assert np.abs(z - z_t[0].numpy()).max() <= TOL
        assert np.abs(f - f_t[0].numpy()).max() <= TOL, (n_points, n_frames, n_queries)
        assert np.abs(f2 - f_t[0].numpy()).max() <= TOL
        assert np.abs(g - g_t[0].numpy()).max() <= 1e-3 * max(1.0, g_t.abs().max().item())


def test_aggregator_uses_the_window(exported):
    """The exported aggregator is not the newest code passed through: older frames change z."""
    _, _, out, manifest = exported
    s = sessions(out, manifest)
    codes = np.random.default_rng(0).standard_normal((3, 64)).astype(np.float32)
    z3 = s["aggregator"].run(None, {"codes": codes})[0]
    z1 = s["aggregator"].run(None, {"codes": codes[-1:]})[0]
    assert np.abs(z3 - z1).max() > 1e-3


def test_export_checkpoint_command_and_inr_dom(tmp_path):
    """``parco export`` from a saved checkpoint; the INR-DOM baseline goes through the same graphs."""
    cfg = small_cfg("method=inr_dom", "inr_dom.siren_hidden=32", "inr_dom.hyper_hidden=32")
    model = build_model(cfg, fit_init=False).eval()
    frame = ModelFrame(center=(0.0, 0.01, 0.1))
    ckpt = save_checkpoint(
        tmp_path / "m.pt", model, cfg, frame, step=12, metrics={"val_cd": 0.25}, strip=True
    )
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "b")])
    args.func(args)
    m = Manifest.read(tmp_path / "b")
    assert m.method == "inr_dom" and m.frame == frame.to_dict() and m.metrics == {"val_cd": 0.25}
    assert m.checkpoint["step"] == 12 and m.checkpoint["sha256"] == sha256_file(ckpt)
    h = frame.half_extent  # the manifest's domain is the checkpoint's frame's: one source
    assert m.domain == {"half_extent": h, "min": [-h] * 3, "max": [h] * 3, "units": "model"}
    assert m.export_check["sdf"] <= TOL and m.siren.hidden == 32
    # Re-exporting the same checkpoint gives the same graphs, byte for byte.
    m2 = export_checkpoint(ckpt, tmp_path / "c", check=False)
    assert {r: e.sha256 for r, e in m2.files.items()} == {r: e.sha256 for r, e in m.files.items()}


def test_export_records_the_evaluation_of_this_checkpoint(tmp_path):
    """``--evaluation summary.json`` puts the checkpoint's held-out scores in the manifest, and refuses a
    summary that scored another method or another step."""
    cfg = small_cfg()
    model = build_model(cfg, fit_init=False).eval()
    ckpt = save_checkpoint(
        tmp_path / "m.pt", model, cfg, ModelFrame(), step=7, metrics={"val_cd": 1.0}, strip=True
    )
    entry = {"checkpoint": "m.pt", "step": 7, "masking": {"frames": 3, "tsr": 2 / 3}}
    good = tmp_path / "summary.json"
    good.write_text(json.dumps({"resolution": 64, "stride": 9, "methods": {"parco": entry}}))
    m = export_checkpoint(ckpt, tmp_path / "b", check=False, evaluation=good)
    assert m.metrics["val_cd"] == 1.0
    assert m.metrics["evaluation"] == {"resolution": 64, "stride": 9, **entry}
    assert Manifest.read(tmp_path / "b").metrics["evaluation"]["masking"]["tsr"] == 2 / 3
    stale = tmp_path / "stale.json"
    stale.write_text(json.dumps({"methods": {"parco": {**entry, "step": 6}}}))
    with pytest.raises(ExportError, match="step 6, but the checkpoint is step 7"):
        export_checkpoint(ckpt, tmp_path / "c", check=False, evaluation=stale)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"methods": {"inr_dom": entry}}))
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(
        ["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "d"), "--evaluation", str(other)]
    )
    with pytest.raises(SystemExit, match="no evaluation of method 'parco'"):
        args.func(args)
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_export_records_served_evaluations_of_this_checkpoint_only(tmp_path):
    """``--served-evaluation`` keeps the headline figures of served-path summaries by dataset, and refuses
    one that scored a bundle of another checkpoint; a canonical model's manifest declares its anchor."""
    cfg = small_cfg("data.canonical=true")
    model = build_model(cfg, fit_init=False).eval()
    ckpt = save_checkpoint(tmp_path / "m.pt", model, cfg, ModelFrame(), step=3, strip=True)
    obs = {"frames": 5, "tsr": 0.6, "cd_mm_mean": 9.5, "residual_median_mm": 1.5, "by_tilt": {}}
    summary = {
        "data": "data/suite_in",
        "backend": "engine:b (refine steps 40, guard 48)",
        "scene": "broad",
        "resolution": 128,
        "stride": 4,
        "checkpoint": {"sha256": sha256_file(ckpt)},
        "observations": {"camera": obs},
    }
    good = tmp_path / "served.json"
    good.write_text(json.dumps(summary))
    m = export_checkpoint(ckpt, tmp_path / "b", check=False, served=[good])
    entry = Manifest.read(tmp_path / "b").metrics["served_evaluation"]["suite_in"]
    assert entry["scene"] == "broad" and entry["observations"]["camera"]["tsr"] == 0.6
    assert entry["backend"] == "engine:b (refine steps 40, guard 48)"  # how the figures were served
    assert "by_tilt" not in entry["observations"]["camera"]  # headline figures only
    assert m.anchor == "observed_median"
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**summary, "checkpoint": {"sha256": "0" * 64}}))
    with pytest.raises(ExportError, match="another checkpoint"):
        export_checkpoint(ckpt, tmp_path / "c", check=False, served=[other])
    assert export_checkpoint(ckpt, tmp_path / "d", check=False).anchor == "observed_median"
    assert "init" not in Manifest.read(tmp_path / "d").checkpoint  # trained from scratch
    lineage = {"file": "base.pt", "sha256": "1" * 64, "step": 12500, "saved_at": "x", "init": None}
    tuned = save_checkpoint(tmp_path / "t.pt", model, cfg, ModelFrame(), step=2, strip=True, init=lineage)
    export_checkpoint(tuned, tmp_path / "t", check=False)
    assert Manifest.read(tmp_path / "t").checkpoint["init"] == lineage  # a fine-tune names its start
    fixed = save_checkpoint(
        tmp_path / "f.pt",
        build_model(small_cfg(), fit_init=False),
        small_cfg(),
        ModelFrame(),
        step=1,
        strip=True,
    )
    assert export_checkpoint(fixed, tmp_path / "e", check=False).anchor == "fixed"


def test_a_scale_frame_travels_in_the_manifest(tmp_path):
    """A model trained in a scale frame declares it, so the engine serves its windows as it was trained;
    one without declares none (``scale_reference`` 0), and older manifests read the same way."""
    cfg = small_cfg(
        "data.canonical=true",
        "data.scale_reference=0.34",
        "data.scale_bounds=0.75,1.4",
        "data.scale_dead_zone=0.85,1.2",
        "data.scale_power=0.5",
    )
    ckpt = save_checkpoint(
        tmp_path / "m.pt", build_model(cfg, fit_init=False).eval(), cfg, ModelFrame(), step=1, strip=True
    )
    m = export_checkpoint(ckpt, tmp_path / "b", check=False)
    assert (m.scale_reference, m.scale_bounds, m.scale_dead_zone) == (0.34, [0.75, 1.4], [0.85, 1.2])
    assert m.scale_power == 0.5
    assert Manifest.read(tmp_path / "b").scale_reference == 0.34
    from parco.service.engine import Engine

    engine = Engine.load(tmp_path / "b")
    try:
        assert engine.scale_dead_zone == (0.85, 1.2) and engine.scale_power == 0.5
    finally:
        engine.close()
    edited = json.loads((tmp_path / "b" / "manifest.json").read_text())
    (tmp_path / "b" / "manifest.json").write_text(json.dumps({**edited, "scale_power": -0.5}))
    with pytest.raises(ValueError, match="scale_power"):
        Engine.load(tmp_path / "b")
    plain = save_checkpoint(
        tmp_path / "p.pt",
        build_model(small_cfg(), fit_init=False),
        small_cfg(),
        ModelFrame(),
        step=1,
        strip=True,
    )
    assert export_checkpoint(plain, tmp_path / "e", check=False).scale_reference == 0.0
    d = json.loads((tmp_path / "e" / "manifest.json").read_text())
    del d["scale_reference"], d["scale_bounds"], d["scale_dead_zone"], d["scale_power"]  # older manifests
    old = Manifest.from_dict(d)
    assert old.scale_reference == 0.0 and old.scale_bounds == [1.0, 1.0] and old.scale_dead_zone == [1.0, 1.0]
    assert old.scale_power == 1.0
