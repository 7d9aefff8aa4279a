"""The benchmark runs end to end on a small bundle and reports every figure the issue asks for."""

import json
import os

import numpy as np
import pytest
import torch

from parco.bench.run import format_table, run_bench
from parco.core.frames import ModelFrame
from parco.export.onnx_export import export_model
from parco.model.config import apply_overrides, cpu
from parco.model.network import build_model
from tests.support import SMALL_MODEL

SMALL = [*SMALL_MODEL, "decoder.init=sphere", "decoder.sphere_fit_steps=100"]


def test_bench_reports_every_part(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = apply_overrides(cpu(), SMALL)
        export_model(build_model(cfg).eval(), cfg, ModelFrame(), tmp_path / "bundle")
        r = run_bench(
            tmp_path / "bundle",
            resolutions=(24, 33),
            n_queries=8192,
            repeats=1,
            out=tmp_path / "r.json",
            transport_frames=6,
        )
    finally:
        torch.set_num_threads(threads)
    assert json.loads((tmp_path / "r.json").read_text()) == json.loads(json.dumps(r))
    assert [m["resolution"] for m in r["meshing"]] == [24, 33]
    for m in r["meshing"]:
        assert m["dense_evals"] == m["resolution"] ** 3 > m["sparse_evals"] > 0
        assert not m["empty"] and m["chamfer_voxels"] < 0.5
    d = r["decoder"]
    for k in ("engine_numpy", "onnxruntime", "torch_eager"):
        assert d[k]["queries_per_s"] > 0 and 0 < d[k]["share_of_peak"] < 5
    assert d["sgemm_peak_gflops"] > 0 and d["flops_per_query"] == 2 * (3 * 64 + 4 * 64 * 64 + 64)
    assert [s["frames"] for s in r["streaming"]] == [1, 2, 3, 4]
    e = r["end_to_end"]
    assert e["glb_bytes"] > 1000 and e["frames"] == 4
    # The default engine guards its refinement: the stage is timed and its cost measured beside it.
    assert e["stages"]["guard"] > 0 and e["guard_resolution"] == 48
    assert e["without_guard_seconds"] > 0 and e["guard_ratio"] == e["seconds"] / e["without_guard_seconds"]
    assert e["refinement"] in ("applied", "shortened", "reverted")
    # The test-time views' cost is measured beside the engine's own setting.
    compared = e["views_compared"]
    assert compared and e["views"] >= 1
    for v in compared:
        assert v["views"] in (1, 3) and v["views"] != e["views"] and v["seconds"] > 0
        many, few = (e["seconds"], v["seconds"]) if e["views"] > v["views"] else (v["seconds"], e["seconds"])
        assert v["ratio"] == many / few
    # A blend of views is timed beside the chosen view alone (whichever the engine serves).
    b = e["blend_compared"]
    assert e["blend"] >= 1 and b["blend"] != e["blend"] and b["seconds"] > 0
    many, few = (e["seconds"], b["seconds"]) if e["blend"] > b["blend"] else (b["seconds"], e["seconds"])
    assert b["ratio"] == many / few
    # Where the views run side by side, the same views one after another are timed beside them.
    if e["views"] > 1 and min(2, os.cpu_count() or 1) > 1:  # the engine's default workers
        assert e["view_workers"] > 1 and e["views_one_by_one_seconds"] > 0
        assert e["views_side_by_side_speedup"] == e["views_one_by_one_seconds"] / e["seconds"]
    # The meshing targets are stated at R = 128 and 256 only, which this small run does not mesh.
    assert set(r["targets"]) == {"ingest_independent_of_T", "decoder_share_of_sgemm_peak"}
    assert all(isinstance(t["met"], bool) for t in r["targets"].values())
    table = format_table(r)
    for heading in (
        "(a) mesh",
        "(b) decoder",
        "(c) streaming",
        "(d) end to end",
        "topology guard",
        "test-time views",
        "targets:",
    ):
        assert heading in table
    # (e): the same frames pushed over each transport into a real server, every push acknowledged
    t = r["transport"]
    for kind in ("http", "grpc_unary", "grpc_stream"):
        assert t[kind]["pushes"] == 6 and 0 < t[kind]["p50_ms"] <= t[kind]["p95_ms"]
        assert t[kind]["frames_per_s"] > 0
    assert t["http_over_grpc_stream_p50"] > 0 and "(e) transport" in table


def test_tube_radius_of_a_closed_tube_is_its_radius():
    import trimesh

    from parco.bench.band_size import tube_radius
    from parco.core.mesh import Mesh

    for r in (0.015, 0.025, 0.04):
        t = trimesh.creation.torus(0.075, r, major_sections=128, minor_sections=64)
        assert tube_radius(Mesh(np.asarray(t.vertices), np.asarray(t.faces))) == pytest.approx(r, rel=0.01)
    assert np.isnan(tube_radius(Mesh.empty()))
