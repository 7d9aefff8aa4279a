"""``parco bench`` / ``make bench``: the engine's speed figures, all from one run, as JSON and a table.

(a) sparse vs dense mesh extraction at 128 and 256 with the engine's decoder: time, SDF evaluations,
    and the difference between the two meshes (vertex Chamfer, in voxels);
(b) decoder throughput (queries/s, GFLOP/s) of the engine's numpy path, of decoder.onnx in onnxruntime
    and of the torch model in eager mode, as a share of an sgemm peak measured in the same run (numpy
    float32 matmul of the decoder's (block, H) x (H, H) shape, the best of the engine's two threading
    set-ups);
(c) streaming: adding one frame to a window of cached codes vs re-encoding the whole window, per T';
(d) end to end: a window of world-frame clouds -> GLB bytes at 128;
(e) transport: per-frame push latency and frames/s of one stream over HTTP, gRPC unary calls and one
    gRPC StreamFrames call, against a fresh ``parco serve`` (``parco.bench.transport``).

Targets (ratios within the run): sparse >= 10x faster than dense at 128 and >= 30x at 256 with a mesh
difference < 0.5 voxel; frame ingest independent of T'; decoder >= 50% of the sgemm peak.

The machine is shared, so every timed quantity is the best of ``--repeats`` interleaved rounds. The
bench may import torch (for the eager baseline and the fallback model); the engine it measures does not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from parco.core.frames import ModelFrame
from parco.core.metrics import chamfer_distance

DEFAULT_OUT = Path("bench/results.json")
FALLBACK_DIR = Path("runs/bench-fallback")
"""Where the stand-in model is cached between runs when no bundled model exists (git-ignored)."""


# ----------------------------------------------------------------------------- inputs


def band_clouds(frame: ModelFrame, T: int, seed: int = 0, n_surface: int = 4096) -> list[np.ndarray]:
    """T partial observations (world meters) of the band at rest: area-uniform samples of the tube,
    seen from a random side with the training's spherical masks (``mask_augment``)."""
    from parco.model.data.band import rest_tube
    from parco.model.data.observe import mask_augment

    rng = np.random.default_rng(seed)
    tube = rest_tube(frame)  # model units: the masks are sized there
    clouds = []
    for _ in range(T):
        pts, nrm = tube.sample_surface(n_surface, rng)
        clouds.append(frame.to_world(mask_augment(pts, nrm, rng).points))
    return clouds


def fallback_bundle(out: Path, steps: int = 300) -> str:
    """Export a stand-in when no bundled model exists: the cpu() preset at random init, with the bare
    decoder (FiLM shifts 0) fitted to the rest band's exact SDF by L1 regression, so the field has the
    band's size and genus-1 shape and the meshing figures are representative."""
    import torch

    from parco.export.onnx_export import export_model
    from parco.model.config import cpu
    from parco.model.data.band import rest_tube
    from parco.model.decoder import fit_base_
    from parco.model.network import build_model

    frame = ModelFrame()
    cfg = cpu()
    model = build_model(cfg, fit_init=False)
    rng = np.random.default_rng(0)
    tube = rest_tube(frame)
    h = frame.half_extent
    surf, _ = tube.sample_surface(20000, rng)
    x = np.concatenate([rng.uniform(-h, h, (20000, 3)), surf + rng.normal(0, 0.05, surf.shape)])
    x_t = torch.from_numpy(x.astype(np.float32))
    y_t = torch.from_numpy(tube.sdf(x).astype(np.float32))
    gen = torch.Generator().manual_seed(0)

    def batches():  # 1024 of the points at a time, drawn with replacement
        for _ in range(steps):
            i = torch.randint(0, len(x_t), (1024,), generator=gen)
            yield x_t[i][None], y_t[i][None]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # on the shared 2-core machine one thread fits ~5x faster than two (measured)
    try:
        err = fit_base_(model.decoder, batches(), lr=5e-4)
    finally:
        torch.set_num_threads(threads)
    export_model(model.eval(), cfg, frame, out, metrics={"fallback_fit_l1": err})
    return (
        f"fallback: cpu() preset, random init, decoder fitted to the rest band's SDF "
        f"({steps} steps, L1 {err:.4f} model units)"
    )


def best_time(fn: Callable[[], Any], repeats: int, warmup: bool = True) -> tuple[float, Any]:
    """Minimum wall time of ``repeats`` calls (after one untimed warm-up call) and the last result."""
    out = fn() if warmup else None
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


# ----------------------------------------------------------------------------- parts


def bench_meshing(engine, field, resolutions: list[int], repeats: int) -> list[dict]:
    """(a) sparse vs dense at each resolution; dense is timed once (it takes seconds to a minute)."""
    rows = []
    for r in resolutions:
        voxel = engine.frame.voxel_size(r)
        t_sparse, sparse = best_time(lambda r=r: engine.mesh(field, r, "sparse"), repeats)
        # dense meshing is seconds long: one call, no warm-up
        t_dense, dense = best_time(lambda r=r: engine.mesh(field, r, "dense"), 1, warmup=False)
        row = {
            "resolution": r,
            "sparse_s": t_sparse,
            "dense_s": t_dense,
            "speedup": t_dense / t_sparse,
            "sparse_evals": sparse.stats.n_evaluations,
            "dense_evals": dense.stats.n_evaluations,
            "eval_ratio": dense.stats.n_evaluations / max(sparse.stats.n_evaluations, 1),
            "sparse_eval_s": sparse.stats.seconds_eval,
            "dense_eval_s": dense.stats.seconds_eval,
            "sparse_extract_s": sparse.stats.seconds_extract,
            "vertices": len(sparse.mesh.vertices),
            "genus": sparse.topology.genus,
            "watertight": sparse.topology.watertight,
            "empty": sparse.is_empty,
        }
        if sparse.is_empty or dense.is_empty:
            row["chamfer_voxels"] = 0.0 if sparse.is_empty and dense.is_empty else float("inf")
        else:  # world meters -> model units -> voxels
            cd = chamfer_distance(sparse.mesh.vertices, dense.mesh.vertices) / engine.frame.scale
            row["chamfer_voxels"] = cd / voxel
        rows.append(row)
    return rows


def bench_decoder(engine, field, n_queries: int, repeats: int) -> dict:
    """(b) queries/s and GFLOP/s of each evaluator against the same-run sgemm peak."""
    import threading

    import torch

    from parco.model.config import ParcoConfig
    from parco.model.network import build_model
    from parco.service.engine import Engine, EngineConfig

    cfg = ParcoConfig.from_dict(engine.manifest.config)
    rng = np.random.default_rng(0)
    h = engine.frame.half_extent
    x = rng.uniform(-h, h, (n_queries, 3)).astype(np.float32)
    p = field.params
    H, block = p.hidden, engine.cfg.block
    flops = p.flops_per_query

    a = rng.standard_normal((block, H)).astype(np.float32)
    w = np.ascontiguousarray(p.weights[1])
    n_mm = max(1, n_queries // block) * (len(p.weights) - 1)  # as many hidden-layer products as the decoder

    def sgemm_main() -> None:  # one Python thread, numpy's default BLAS threads
        o = np.empty_like(a)
        for _ in range(n_mm):
            np.matmul(a, w, out=o)

    local = threading.local()

    def sgemm_pool() -> None:  # the engine's set-up: pool threads with one BLAS thread each
        def run(s: int, e: int) -> None:
            if not hasattr(local, "o"):
                local.o = np.empty_like(a)
            np.matmul(a, w, out=local.o)

        engine.pool.map(run, n_mm * block, block)

    # torch eager: the same architecture rebuilt from the manifest's config; speed does not depend on
    # the weights' values, only on their shapes.
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    model = build_model(cfg, fit_init=False).eval()
    xt = torch.from_numpy(x)[None]
    zt = torch.from_numpy(field.z)[None]

    def torch_eager() -> None:
        with torch.no_grad():
            for s in range(0, n_queries, 65536):
                model.sdf(xt[:, s : s + 65536], zt)

    ort_engine = Engine(engine.bundle, EngineConfig(backend="onnxruntime"))
    ort_field = ort_engine.field(field.z)
    cases = {
        "sgemm_main": sgemm_main,
        "sgemm_pool": sgemm_pool,
        "engine_numpy": lambda: field.sdf(x),
        "onnxruntime": lambda: ort_field.sdf(x),
        "torch_eager": torch_eager,
    }
    best = {k: float("inf") for k in cases}
    for fn in cases.values():
        fn()  # warm up
    for _ in range(repeats):  # interleaved so a busy neighbour slows all of them alike
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    ort_engine.close()
    peak = max(2 * block * H * H * n_mm / best[k] / 1e9 for k in ("sgemm_main", "sgemm_pool"))
    out: dict[str, Any] = {
        "n_queries": n_queries,
        "block": block,
        "hidden": H,
        "layers": len(p.weights),
        "flops_per_query": flops,
        "sgemm_peak_gflops": peak,
        "sgemm_main_gflops": 2 * block * H * H * n_mm / best["sgemm_main"] / 1e9,
        "sgemm_pool_gflops": 2 * block * H * H * n_mm / best["sgemm_pool"] / 1e9,
        "blas_per_thread": engine.pool.blas_per_thread,
        "workers": engine.pool.workers,
    }
    for k in ("engine_numpy", "onnxruntime", "torch_eager"):
        qps = n_queries / best[k]
        gflops = qps * flops / 1e9
        out[k] = {"queries_per_s": qps, "gflops": gflops, "share_of_peak": gflops / peak}
    return out


def bench_streaming(engine, clouds: list[np.ndarray], repeats: int) -> list[dict]:
    """(c) per window length T': one new frame into a full stream of T' cached codes (encode it,
    aggregate, modulate) vs re-encoding the whole window. Both sides are the feed-forward field of
    one view (an engine of the same bundle without test-time refinement or further views, which cost
    the same either way and are timed in (d); a stream caches each view's codes alike). Millisecond
    timings, so many interleaved rounds, best kept."""
    from parco.service.engine import Engine, EngineConfig
    from parco.service.engine.refine import RefineConfig

    engine = Engine(engine.bundle, EngineConfig(refine=RefineConfig(steps=0), views=1))
    try:
        return _streaming_cases(engine, clouds, repeats)
    finally:
        engine.close()


def _streaming_cases(engine, clouds: list[np.ndarray], repeats: int) -> list[dict]:
    cases = []
    for t in range(1, engine.window + 1):
        window = clouds[:t]
        stream = engine.stream(window=t)
        for c in window:
            stream.add_frame(c)

        def add_one(stream=stream, new=window[-1]) -> None:
            stream.add_frame(new)  # the oldest code drops out: the stream stays at t frames
            stream.field()

        def full(window=window) -> None:
            engine.field(engine.aggregate(engine.encode_window(window)))

        cases.append((t, add_one, full))
    best = {(t, k): float("inf") for t, _, _ in cases for k in ("add", "full")}
    for _, add_one, full in cases:  # warm up
        add_one()
        full()
    for _ in range(10 * repeats):
        for t, add_one, full in cases:
            for k, fn in (("add", add_one), ("full", full)):
                t0 = time.perf_counter()
                fn()
                best[t, k] = min(best[t, k], time.perf_counter() - t0)
    return [
        {
            "frames": t,
            "add_frame_s": best[t, "add"],
            "reencode_s": best[t, "full"],
            "ratio": best[t, "full"] / best[t, "add"],
        }
        for t, _, _ in cases
    ]


def bench_end_to_end(engine, clouds: list[np.ndarray], repeats: int, model_dir: str | Path) -> dict:
    """(d) clouds (world m) -> GLB bytes at 128, sparse; where the engine guards its refinement, the
    same without the guard (a second engine of the same bundle, in this process) for its cost; and the
    same with one test-time view where the engine takes several (3 where it takes one), for theirs; and
    where the views run side by side, the same views one after another (``view_workers=1``); where the
    engine blends views, the chosen view alone (``blend=1``), else a blend of three."""
    import dataclasses

    from parco.service.engine import Engine

    def timed(e):
        def run():
            rec = e.reconstruct(clouds, resolution=128)
            t0 = time.perf_counter()
            glb = rec.to_bytes("glb")
            return rec, glb, time.perf_counter() - t0

        return best_time(run, repeats)

    def timed_with(**changes: Any) -> float:
        """Best end-to-end seconds of another engine of the same bundle, ``engine.cfg`` with ``changes``."""
        alt = Engine.load(model_dir, dataclasses.replace(engine.cfg, **changes))
        try:
            return timed(alt)[0]
        finally:
            alt.close()

    t, (rec, glb, t_glb) = timed(engine)
    out = {
        "frames": len(clouds),
        "resolution": 128,
        "seconds": t,
        "glb_bytes": len(glb),
        "stages": {**{k: v for k, v in rec.timings.items() if k != "total"}, "glb": t_glb},
        "vertices": len(rec.mesh.vertices),
        "genus": rec.topology.genus,
        "refinement": rec.residual.refinement,
    }
    refine = engine.cfg.refine
    if refine.steps and refine.guard_resolution:
        out["without_guard_seconds"] = timed_with(refine=dataclasses.replace(refine, guard_resolution=0))
        out["guard_resolution"] = refine.guard_resolution
        out["guard_ratio"] = t / out["without_guard_seconds"]
    views = engine.cfg.views
    out["views"] = views
    out["views_compared"] = []  # the engine's setting against one view and three (or three, from one)
    for other in [v for v in (1, 3) if v != views and (views > 1 or v > 1)]:
        t_other = timed_with(views=other)
        ratio = t / t_other if views > other else t_other / t  # more views over fewer
        out["views_compared"].append({"views": other, "seconds": t_other, "ratio": ratio})
    out["blend"] = engine.cfg.blend
    if views > 1:  # the engine's blend against the chosen view alone (or a blend of 3, from none)
        other = 1 if engine.cfg.blend > 1 else min(3, views)
        t_other = timed_with(blend=other)
        ratio = t / t_other if engine.cfg.blend > other else t_other / t  # the blend over the view alone
        out["blend_compared"] = {"blend": other, "seconds": t_other, "ratio": ratio}
    if engine.view_pool.workers > 1:  # the same views refined one after another, for the side-by-side gain
        out["views_one_by_one_seconds"] = timed_with(view_workers=1)
        out["view_workers"] = engine.view_pool.workers
        out["views_side_by_side_speedup"] = out["views_one_by_one_seconds"] / t
    return out


# ----------------------------------------------------------------------------- driver


def run_bench(
    model_dir: str | Path | None = None,
    resolutions: tuple[int, ...] = (128, 256),
    n_queries: int = 131072,
    repeats: int = 3,
    out: str | Path | None = DEFAULT_OUT,
    transport_frames: int = 48,
) -> dict:
    """Run every part on one engine and return (and write) the results (``transport_frames`` 0 skips
    part (e), which starts a server of its own)."""
    from parco.service.engine import DEFAULT_MODEL_DIR, Engine

    t_start = time.perf_counter()
    model_dir = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
    if (model_dir / "manifest.json").exists():
        source = str(model_dir)
    else:
        model_dir = FALLBACK_DIR
        note = model_dir / "source.txt"
        if not (model_dir / "manifest.json").exists() or not note.exists():
            note.parent.mkdir(parents=True, exist_ok=True)
            note.write_text(fallback_bundle(model_dir))
        source = f"{note.read_text()} [cached in {model_dir}]"
    engine = Engine.load(model_dir)
    clouds = band_clouds(engine.frame, engine.window)
    field = engine.field(engine.aggregate(engine.encode_window(clouds)))
    results: dict[str, Any] = {
        "model": source,
        "method": engine.manifest.method,
        "window": engine.window,
        "points_per_frame": engine.points_per_frame,
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "numpy": np.__version__,
        },
    }
    parts = {
        "decoder": lambda: bench_decoder(engine, field, n_queries, repeats),
        "streaming": lambda: bench_streaming(engine, clouds, repeats),
        "end_to_end": lambda: bench_end_to_end(engine, clouds, repeats, model_dir),
        "meshing": lambda: bench_meshing(engine, field, list(resolutions), max(1, repeats - 1)),
    }
    if transport_frames:
        from parco.bench.transport import bench_transport

        parts["transport"] = lambda: bench_transport(str(model_dir), transport_frames, repeats)
    results["part_seconds"] = {}
    for name, part in parts.items():
        t0 = time.perf_counter()
        results[name] = part()
        results["part_seconds"][name] = time.perf_counter() - t0
    engine.close()
    results["targets"] = targets(results)
    results["seconds"] = time.perf_counter() - t_start
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(results, indent=2) + "\n")
    return results


def targets(r: dict) -> dict:
    """The issue's targets, each with the measured value and whether it is met."""
    t: dict[str, Any] = {}
    need = {128: 10.0, 256: 30.0}
    for row in r["meshing"]:
        res = row["resolution"]
        if res in need:
            t[f"sparse_speedup_{res}"] = {
                "value": row["speedup"],
                "target": f">= {need[res]:g}",
                "met": row["speedup"] >= need[res] and row["chamfer_voxels"] < 0.5,
            }
    adds = [row["add_frame_s"] for row in r["streaming"]]
    spread = max(adds) / min(adds)
    t["ingest_independent_of_T"] = {
        "value": spread,
        "target": "max/min add-frame time over T' <= 1.5",
        "met": spread <= 1.5,
    }
    share = r["decoder"]["engine_numpy"]["share_of_peak"]
    t["decoder_share_of_sgemm_peak"] = {"value": share, "target": ">= 0.5", "met": share >= 0.5}
    return t


def format_table(r: dict) -> str:
    """The results as the plain-text table ``parco bench`` prints (and the README shows)."""
    lines = [f"model: {r['model']}  (method {r['method']}, T={r['window']}, N={r['points_per_frame']})", ""]
    lines.append(
        "(a) mesh extraction      R   sparse s   dense s  speedup   sparse evals    dense evals"
        "  diff (voxels)  genus  watertight"
    )
    for m in r["meshing"]:
        lines.append(
            f"                      {m['resolution']:4d}  {m['sparse_s']:9.3f} {m['dense_s']:9.2f}"
            f"  {m['speedup']:6.1f}x  {m['sparse_evals']:13,d}  {m['dense_evals']:13,d}"
            f"  {m['chamfer_voxels']:13.4f}  {m['genus']:5d}  {m['watertight']!s:>10}"
        )
    d = r["decoder"]
    lines += [
        "",
        f"(b) decoder ({d['n_queries']:,} queries, {d['flops_per_query'] / 1e3:.0f} kFLOP each; "
        f"sgemm peak {d['sgemm_peak_gflops']:.1f} GFLOP/s of ({d['block']}, {d['hidden']}) x "
        f"({d['hidden']}, {d['hidden']}))",
        "                         queries/s   GFLOP/s   share of peak",
    ]
    for k, name in (
        ("engine_numpy", "engine (numpy)"),
        ("onnxruntime", "onnxruntime"),
        ("torch_eager", "torch eager"),
    ):
        lines.append(
            f"    {name:18s}  {d[k]['queries_per_s']:12,.0f}  {d[k]['gflops']:8.1f}"
            f"   {100 * d[k]['share_of_peak']:9.1f} %"
        )
    lines += ["", "(c) streaming  T'   add one frame ms   re-encode window ms   ratio"]
    for s in r["streaming"]:
        lines.append(
            f"              {s['frames']:3d}   {1e3 * s['add_frame_s']:16.2f}   "
            f"{1e3 * s['reencode_s']:19.2f}   {s['ratio']:5.1f}x"
        )
    e = r["end_to_end"]
    stages = ", ".join(f"{k} {1e3 * v:.0f}" for k, v in e["stages"].items())
    lines += [
        "",
        f"(d) end to end: {e['frames']} clouds -> GLB at {e['resolution']}: "
        f"{1e3 * e['seconds']:.0f} ms "
        f"({stages} ms; {e['glb_bytes'] / 1e3:.0f} kB, {e['vertices']:,} vertices)",
    ]
    if "guard_ratio" in e:
        lines.append(
            f"    without the refinement's topology guard ({e['guard_resolution']}^3): "
            f"{1e3 * e['without_guard_seconds']:.0f} ms; with / without {e['guard_ratio']:.2f}x"
        )
    for v in e.get("views_compared", []):
        many, few = sorted((e["views"], v["views"]), reverse=True)
        lines.append(
            f"    test-time views: the engine's {e['views']}; with {v['views']}: "
            f"{1e3 * v['seconds']:.0f} ms; {many} views / {few}: {v['ratio']:.2f}x"
        )
    if "blend_compared" in e:
        b = e["blend_compared"]
        lines.append(
            f"    blended views: the engine's {e['blend']}; with {b['blend']}: {1e3 * b['seconds']:.0f} ms; "
            f"blend / chosen view alone: {b['ratio']:.2f}x"
        )
    if "views_side_by_side_speedup" in e:
        lines.append(
            f"    the views one after another instead of side by side on {e['view_workers']} threads: "
            f"{1e3 * e['views_one_by_one_seconds']:.0f} ms; "
            f"side by side {e['views_side_by_side_speedup']:.2f}x faster"
        )
    if "transport" in r:
        from parco.bench.transport import format_transport

        lines += ["", *format_transport(r["transport"])]
    lines += ["", "targets:"]
    for k, v in r["targets"].items():
        lines.append(f"    {k:32s} {v['value']:8.2f}  ({v['target']})  {'met' if v['met'] else 'MISSED'}")
    lines.append(f"\nbench took {r['seconds']:.0f} s")
    return "\n".join(lines)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco bench`` on a ``parco`` subparsers object."""
    p = subparsers.add_parser(
        "bench",
        help="time meshing, the decoder, streaming and end-to-end latency",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "--model",
        default=None,
        help="bundle folder (default: service/bundled/; a stand-in model if that is empty)",
    )
    p.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON results file (default {DEFAULT_OUT})")
    p.add_argument("--resolutions", type=int, nargs="+", default=[128, 256], help="meshing resolutions")
    p.add_argument("--queries", type=int, default=131072, help="queries per decoder timing")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds per figure (best is kept)")
    p.add_argument(
        "--transport-frames",
        type=int,
        default=48,
        help="frames per transport round in part (e), HTTP vs gRPC pushes (0: skip it)",
    )
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> None:
    r = run_bench(
        args.model, tuple(args.resolutions), args.queries, args.repeats, args.out, args.transport_frames
    )
    print(format_table(r))
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":  # python -m parco.bench.run [options], the same as parco bench [options]
    import sys

    ap = argparse.ArgumentParser(prog="python -m parco.bench.run")
    add_parser(ap.add_subparsers(dest="command", required=True))
    main(ap.parse_args(["bench", *sys.argv[1:]]))
