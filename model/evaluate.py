"""Evaluation on the held-out sequence: ``parco evaluate --checkpoint A.pt [B.pt ...] --out DIR``.

For held-out windows under each observation kind (the paper's masking, the fixed depth camera), the
method's SDF is meshed by the same code the service uses (``parco.core.meshing.mesh_sdf``,
sparse, at ``--resolution``, default 128, over the model domain), then per frame:

- genus of the predicted mesh (Euler characteristic, marching-cubes vertices are shared) and whether
  it equals the ground-truth genus, that of the exact SDF's mesh at the same resolution;
  TSR = the share of frames that match;
- Chamfer distance CD = 0.5 * (mean over mesh vertices of the distance to the nearest point of the
  ground-truth complete cloud P* + mean over P* of the distance to the nearest mesh vertex),
  Euclidean, in millimetres (world units); an empty mesh scores CD = inf, excluded from the CD mean
  and counted separately;
- F-score at 5 mm between the same two point sets.

Writes ``frames.csv`` (one row per method, observation kind and frame), ``summary.json``, and with
``--charts`` the comparison bar chart and a few error-coloured meshes (GLB).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from parco.core.frames import ModelFrame
from parco.core.mesh import Mesh
from parco.core.meshing import MeshingStats, mesh_sdf
from parco.core.metrics import nearest_distances
from parco.model.checkpoint import load_model
from parco.model.config import ParcoConfig
from parco.model.data.actions import ActionKind
from parco.model.data.dataset import BandDataset
from parco.model.data.windows import WindowDataset
from parco.model.scoring import item_truth, scene_tilt_deg, score_mesh, summarise
from parco.model.train import window_config

OBSERVATIONS = ("masking", "camera")
METHOD_LABELS = {"parco": "ParCo-SDF", "parco_no_temporal": "ParCo-SDF$^{-T}$", "inr_dom": "INR-DOM (ours)"}


def torch_sdf_fn(model: torch.nn.Module, z: torch.Tensor, device: torch.device, chunk: int = 65536):
    """A numpy SDF callable (Q, 3) -> (Q,) of a torch model conditioned on z (1, d)."""

    def fn(points: np.ndarray) -> np.ndarray:
        out = np.empty(len(points), dtype=np.float32)
        with torch.no_grad():
            for i in range(0, len(points), chunk):
                x = torch.from_numpy(np.ascontiguousarray(points[i : i + chunk], dtype=np.float32))
                out[i : i + chunk] = model.sdf(x[None].to(device), z)[0].cpu().numpy()
        return out

    return fn


def reconstruct_window(
    model: torch.nn.Module, observations: np.ndarray, frame: ModelFrame, resolution: int, device: torch.device
) -> tuple[Mesh, MeshingStats]:
    """Mesh (model units) of the SDF a model predicts from one window (T, N, 3) of model-unit clouds."""
    with torch.no_grad():
        z = model.encode(torch.from_numpy(observations)[None].to(device))
    return mesh_sdf(torch_sdf_fn(model, z, device), frame, resolution)


@dataclass(frozen=True)
class EvalConfig:
    """What ``parco evaluate`` measures."""

    resolution: int = 128
    """Marching-cubes lattice points per axis over the model domain."""
    stride: int = 20
    """Evaluate every stride-th held-out window."""
    observations: tuple[str, ...] = OBSERVATIONS
    """Observation kinds to evaluate under."""
    seed: int = 1234
    """Seed of the masked augmentation of the evaluation windows (identical for every method)."""


def evaluate(
    checkpoints: list[str | Path],
    data_dir: str | Path,
    out_dir: str | Path,
    cfg: EvalConfig = EvalConfig(),
    device: str = "cpu",
    charts: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = BandDataset(data_dir)
    dev = torch.device(device)
    rows: list[dict[str, Any]] = []
    summary: dict[str, Any] = {"resolution": cfg.resolution, "stride": cfg.stride, "methods": {}}
    for ckpt in checkpoints:
        model, mcfg, blob = load_model(ckpt, device)
        method = mcfg.method
        summary["methods"][method] = {"checkpoint": str(ckpt), "step": blob["step"]}
        for kind in cfg.observations:
            wcfg = window_config(mcfg, kind, surface_points=16, stride=cfg.stride)
            ds = WindowDataset(data, "val", wcfg, seed=cfg.seed)
            per = []
            t0 = time.perf_counter()
            for i in tqdm(range(len(ds)), desc=f"{method}/{kind}", disable=not progress):
                item = ds[i]
                seq = data.sequences[int(item["sequence"])]
                f = int(item["frame"])
                mesh, stats = reconstruct_window(model, item["observations"], data.frame, cfg.resolution, dev)
                row = {
                    "method": method,
                    "observation": kind,
                    "sequence": seq.index,
                    "frame": f,
                    "action": ActionKind(int(seq.state.action[f])).name.lower(),
                    "tilt_deg": round(scene_tilt_deg(seq), 1),
                    **score_mesh(mesh, item_truth(seq, item), data.frame, cfg.resolution),
                    "mesh_seconds": round(stats.seconds_total, 3),
                }
                per.append(row)
            rows += per
            summary["methods"][method][kind] = summarise(per, time.perf_counter() - t0)
        if charts:
            write_error_meshes(model, mcfg, data, out / "meshes", cfg, dev)
    with (out / "frames.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if charts:
        comparison_chart(summary, out / "comparison.png")
    return summary


def write_error_meshes(
    model: torch.nn.Module,
    mcfg: ParcoConfig,
    data: BandDataset,
    out: Path,
    cfg: EvalConfig,
    device: torch.device,
    n: int = 3,
) -> None:
    """A few held-out reconstructions (world meters) coloured by per-vertex error, like the paper's
    qualitative figure: blue = on the true surface, red = 10 mm or more away."""
    out.mkdir(parents=True, exist_ok=True)
    ds = WindowDataset(data, "val", window_config(mcfg, "masking", surface_points=16), seed=cfg.seed)
    for i in np.linspace(0, len(ds) - 1, n).astype(int):
        item = ds[int(i)]
        seq = data.sequences[int(item["sequence"])]
        f = int(item["frame"])
        mesh, _ = reconstruct_window(model, item["observations"], data.frame, cfg.resolution, device)
        if mesh.is_empty:
            continue
        truth = item_truth(seq, item)
        err_mm = nearest_distances(mesh.vertices, truth.cloud) * truth.mm_per_unit
        # Back to the dataset's model units (x = R^T (s x' + centre)), then to world meters.
        r = item.get("rotation", np.eye(3)).astype(np.float64)
        c = item.get("centre", np.zeros(3)).astype(np.float64)
        verts = (mesh.vertices.astype(np.float64) * float(item.get("scale", 1.0)) + c) @ r
        normals = mesh.vertex_normals.astype(np.float64) @ r if mesh.vertex_normals is not None else None
        back = Mesh(verts, mesh.faces, normals)
        world = back.transformed(data.frame.scale, np.asarray(data.frame.center)).colored_by(
            err_mm, 0.0, 10.0
        )
        (out / f"{mcfg.method}_seq{seq.index}_f{f:04d}.glb").write_bytes(world.to_glb())


def comparison_chart(summary: dict[str, Any], path: Path) -> None:
    """The paper's bar figure: CD (blue) and TSR (red) per method, one panel per observation kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(summary["methods"])
    kinds = [k for k in OBSERVATIONS if all(k in summary["methods"][m] for m in methods)]
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.2 * len(kinds), 3.6), dpi=110, squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        x = np.arange(len(methods))
        cd = [summary["methods"][m][kind]["cd_mm_mean"] for m in methods]
        sd = [summary["methods"][m][kind]["cd_mm_std"] for m in methods]
        tsr = [100 * summary["methods"][m][kind]["tsr"] for m in methods]
        ax.bar(x - 0.2, cd, 0.4, yerr=sd, color="tab:blue", capsize=3, label="CD (mm)")
        ax.set_ylabel("Chamfer distance (mm)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.bar(x + 0.2, tsr, 0.4, color="tab:red", label="TSR (%)")
        ax2.set_ylim(0, 105)
        ax2.set_ylabel("Topology success rate (%)", color="tab:red")
        ax.set_xticks(x, [METHOD_LABELS.get(m, m) for m in methods], fontsize=8)
        ax.set_title(f"held-out sequence, {kind} observations (res {summary['resolution']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
