"""Checkpoint -> ONNX bundle: the one place where the torch model becomes what the service runs.

A window's surface is queried millions of times per mesh while its frames change once per frame, so the
network is cut where the data rate changes:

    encoder.onnx       points (N, 3)            -> code (d)          once per incoming frame, dynamic N
    aggregator.onnx    codes (T', d)            -> z (d)             once per window, 1 <= T' <= T
    modulator.onnx     z (d)                    -> SIREN parameters  once per window
    decoder.onnx       points (Q, 3), params    -> sdf (Q)           per query batch, dynamic Q
    decoder_grad.onnx  points (Q, 3), params    -> sdf (Q), grad (Q, 3)   normals at mesh vertices

The modulator emits every weight and bias of the window's sine MLP (FiLM shifts already added, omega
already folded in), so the decoder graphs hold no weights and are the same function for every method:
ParCo-SDF's shifted SIREN and INR-DOM's hypernetwork SIREN both export through them. The decoder graphs
call ``parco.model.decoder.siren_sdf`` / ``siren_sdf_and_grad``, the same code training runs. What each
cut holds is the network's to say (``parco.model.network.Exportable``); this module reads nothing else.

``manifest.json`` (``parco.core.manifest``) records the config, window, point count, world->model frame,
the domain (the frame's), versions, the checkpoint's metrics and a sha256 per file. Every export is
checked: onnx.checker on each graph, then onnxruntime against torch on a random window (max abs SDF
difference <= 1e-4).
"""

from __future__ import annotations

import json
import platform
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from parco.core.frames import ModelFrame
from parco.core.manifest import (
    AGGREGATOR,
    DECODER,
    DECODER_GRAD,
    DEFAULT_OPSET,
    ENCODER,
    MODULATOR,
    FileEntry,
    Manifest,
    sha256_file,
)
from parco.model.config import ParcoConfig
from parco.model.data.band import rest_tube
from parco.model.decoder import siren_sdf, siren_sdf_and_grad
from parco.model.network import Exportable

PARITY_TOL = 1e-4
"""Max abs SDF difference (model units) allowed between onnxruntime and torch at export."""


class ExportError(RuntimeError):
    """The exported graphs fail a check (onnx.checker or onnxruntime vs torch parity)."""


# ----------------------------------------------------------------------------- graphs


class EncoderGraph(nn.Module):
    """One frame: points (N, 3) model units -> code (d)."""

    def __init__(self, model: Exportable):
        super().__init__()
        self.frame_encoder = model.frame_encoder

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.frame_encoder(points[None])[0]


class AggregatorGraph(nn.Module):
    """A window's codes (T', d), oldest first -> z (d) at the newest frame."""

    def __init__(self, model: Exportable):
        super().__init__()
        self.model = model

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        return self.model.aggregate(codes[None])[0]


class ModulatorGraph(nn.Module):
    """z (d) -> the window's SIREN parameters (``SirenLayout.param_names``)."""

    def __init__(self, model: Exportable):
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(p[0] for p in self.model.siren_parameters(z[None]))


def _split_params(params: tuple[torch.Tensor, ...]):
    """Decoder inputs -> the (weights, biases, out_w, out_b, omegas) that ``siren_sdf`` takes, batch 1."""
    n = (len(params) - 2) // 2
    weights = list(params[0 : 2 * n : 2])
    biases = [b[None] for b in params[1 : 2 * n : 2]]  # (1, H): broadcasts over (1, Q, H)
    return weights, biases, params[-2], params[-1], [1.0] * n


class DecoderGraph(nn.Module):
    """points (Q, 3), SIREN parameters -> signed distance (Q)."""

    def forward(self, points: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        return siren_sdf(points[None], *_split_params(params))[0]


class DecoderGradGraph(nn.Module):
    """points (Q, 3), SIREN parameters -> signed distance (Q), spatial gradient (Q, 3)."""

    def forward(self, points: torch.Tensor, *params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f, g = siren_sdf_and_grad(points[None], *_split_params(params))
        return f[0], g[0]


# ----------------------------------------------------------------------------- export


def _jsonable(x: Any) -> Any:
    """Metrics as saved by training (numpy / torch scalars, tuples) -> plain JSON values."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return _jsonable(x.tolist())
    if isinstance(x, np.ndarray | np.generic):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def _export_graph(
    module: nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_names: list[str],
    dynamic_axes: dict[str, dict[int, str]],
    opset: int,
) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter is deprecated in favour of dynamo, which is ~7x slower here and gives
        # the same graphs for these modules; tracing warnings are about shapes we pass as dynamic axes.
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=input_names,
            output_names=output_names,
            dynamic_axes=dynamic_axes,
            do_constant_folding=True,
        )


def _random_window(cfg: ParcoConfig, frame: ModelFrame, rng: np.random.Generator) -> torch.Tensor:
    """(T, N, 3) noisy points of the band at rest (``rest_tube``, model units) for the export self-check."""
    T, N = cfg.data.window, cfg.data.points_per_frame
    pts, _ = rest_tube(frame).sample_surface(T * N, rng)
    pts = pts + 0.01 * rng.standard_normal(pts.shape)
    return torch.from_numpy(pts.reshape(T, N, 3).astype(np.float32))


def check_bundle(
    model: Exportable, cfg: ParcoConfig, out: Path, manifest: Manifest, n_queries: int = 4096, seed: int = 0
) -> dict[str, float]:
    """onnx.checker on every graph, then onnxruntime vs torch on a random window; returns the max abs
    differences and raises ExportError if the SDF differs by more than ``PARITY_TOL``."""
    import onnx
    import onnxruntime as ort

    sessions = {}
    for role, entry in manifest.files.items():
        onnx.checker.check_model(onnx.load(str(out / entry.path)), full_check=True)
        sessions[role] = ort.InferenceSession(str(out / entry.path), providers=["CPUExecutionProvider"])
    frame = ModelFrame.from_dict(manifest.frame)
    window = _random_window(cfg, frame, np.random.default_rng(seed))  # (T, N, 3)
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(n_queries, 3, generator=gen) * 2 - 1) * frame.half_extent  # (Q, 3)
    with torch.no_grad():
        codes_t = model.frame_encoder(window)  # (T, d)
        z_t = model.aggregate(codes_t[None])[0]
        f_t, g_t = model.sdf_and_grad(x[None], z_t[None])
    codes = np.stack([sessions[ENCODER].run(None, {"points": w.numpy()})[0] for w in window])
    z = sessions[AGGREGATOR].run(None, {"codes": codes})[0]
    params = sessions[MODULATOR].run(None, {"z": z})
    feed = {"points": x.numpy(), **dict(zip(manifest.siren.param_names, params, strict=True))}
    f = sessions[DECODER].run(None, feed)[0]
    f2, g = sessions[DECODER_GRAD].run(None, feed)
    diffs = {
        "code": float(np.abs(codes - codes_t.numpy()).max()),
        "z": float(np.abs(z - z_t.numpy()).max()),
        "sdf": float(np.abs(f - f_t[0].numpy()).max()),
        "sdf_grad_graph": float(np.abs(f2 - f_t[0].numpy()).max()),
        "grad": float(np.abs(g - g_t[0].numpy()).max()),
        "n_queries": n_queries,
    }
    if not max(diffs["sdf"], diffs["sdf_grad_graph"]) <= PARITY_TOL:
        raise ExportError(
            f"onnxruntime and torch SDFs differ by {max(diffs['sdf'], diffs['sdf_grad_graph'])}"
            f" > {PARITY_TOL} model units on a random window"
        )
    return diffs


def export_model(
    model: Exportable,
    cfg: ParcoConfig,
    frame: ModelFrame,
    out: str | Path,
    metrics: dict[str, Any] | None = None,
    checkpoint: dict[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    check: bool = True,
    band_size_m: float = 0.0,
) -> Manifest:
    """Write the five graphs and ``manifest.json`` for ``model`` into ``out``; returns the manifest.
    The manifest's domain is ``frame``'s (the one the model was trained in); ``band_size_m``: the mean
    size of its training distribution's bands (``Manifest.band_size_m``; 0: not known)."""
    import onnx

    if opset < 17:
        raise ValueError(f"opset must be >= 17, got {opset}")
    if not isinstance(model, Exportable):
        raise TypeError(f"{type(model).__name__} is not an Exportable network")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    d, T, N = cfg.encoder.code_dim, cfg.data.window, cfg.data.points_per_frame
    layout = model.siren_layout()
    cloud = torch.rand(N, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1  # tracing input
    with torch.no_grad():
        z0 = torch.zeros(d)
        params0 = ModulatorGraph(model)(z0)
    q_axis = {"points": {0: "n_queries"}, "sdf": {0: "n_queries"}, "grad": {0: "n_queries"}}
    graphs = {
        ENCODER: (EncoderGraph(model), (cloud,), ["points"], ["code"], {"points": {0: "n_points"}}),
        AGGREGATOR: (
            AggregatorGraph(model),
            (torch.randn(T, d),),
            ["codes"],
            ["z"],
            {"codes": {0: "n_frames"}},
        ),
        MODULATOR: (ModulatorGraph(model), (z0,), ["z"], layout.param_names, {}),
        DECODER: (
            DecoderGraph(),
            (torch.zeros(64, 3), *params0),
            ["points", *layout.param_names],
            ["sdf"],
            q_axis,
        ),
        DECODER_GRAD: (
            DecoderGradGraph(),
            (torch.zeros(64, 3), *params0),
            ["points", *layout.param_names],
            ["sdf", "grad"],
            q_axis,
        ),
    }
    files = {}
    for role, (module, args, ins, outs, axes) in graphs.items():
        path = out / f"{role}.onnx"
        _export_graph(
            module, args, path, ins, outs, {k: v for k, v in axes.items() if k in ins + outs}, opset
        )
        files[role] = FileEntry(
            path=path.name, sha256=sha256_file(path), bytes=path.stat().st_size, inputs=ins, outputs=outs
        )
    h = frame.half_extent
    versions = {
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "exporter": "torch.onnx.export (TorchScript, dynamo=False)",
    }
    try:
        import onnxruntime

        versions["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover - onnxruntime is a base dependency
        pass
    manifest = Manifest(
        method=cfg.method,
        config=cfg.to_dict(),
        window=T,
        points_per_frame=N,
        code_dim=d,
        neighbours=cfg.encoder.k,
        frame=frame.to_dict(),
        domain={"half_extent": h, "min": [-h] * 3, "max": [h] * 3, "units": "model"},
        siren=layout,
        files=files,
        opset=opset,
        versions=versions,
        metrics=_jsonable(metrics or {}),
        checkpoint=_jsonable(checkpoint or {}),
        anchor="observed_median" if cfg.data.canonical else "fixed",
        scale_reference=float(cfg.data.scale_reference),
        scale_bounds=[float(v) for v in cfg.data.scale_bounds],
        scale_dead_zone=[float(v) for v in cfg.data.scale_dead_zone],
        scale_power=float(cfg.data.scale_power),
        band_size_m=float(band_size_m),
        created_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    if check:
        manifest.export_check = check_bundle(model, cfg, out, manifest)
    tmp = out / "manifest.json.tmp"
    tmp.write_text(manifest.to_json())
    tmp.replace(out / "manifest.json")  # written last: a bundle with a manifest is complete
    return manifest


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    opset: int = DEFAULT_OPSET,
    check: bool = True,
    evaluation: str | Path | None = None,
    served: list[str | Path] | tuple[str | Path, ...] = (),
    band_size_from: str | Path | None = None,
) -> Manifest:
    """``parco export``: rebuild the model from a self-describing checkpoint and export it.

    ``evaluation``: a ``parco evaluate`` summary.json that scored this very checkpoint; its entry
    for the method is recorded in the manifest's metrics under ``"evaluation"``. ``served``:
    summaries of ``parco evaluate --bundle/--url`` runs on a bundle of this very checkpoint, recorded
    under ``"served_evaluation"`` by dataset (the figures users get, shown by ``GET /v1/model``).
    ``band_size_from``: a dataset of the training distribution whose mean band size
    (``mean_band_size``) the manifest records as ``band_size_m`` (what test-time rescaling compares
    served surfaces with)."""
    from parco.model.checkpoint import load_model

    checkpoint = Path(checkpoint)
    model, cfg, blob = load_model(checkpoint)
    step = int(blob.get("step", 0))
    metrics = dict(blob.get("metrics") or {})
    if evaluation is not None:
        metrics["evaluation"] = evaluation_entry(evaluation, cfg.method, step)
    digest = sha256_file(checkpoint)
    if served:
        metrics["served_evaluation"] = {
            Path(json.loads(Path(p).read_text())["data"]).name: served_entry(p, digest) for p in served
        }
    frame = ModelFrame.from_dict(blob["frame"])
    source = {
        "file": checkpoint.name,
        "sha256": digest,
        "step": step,
        "saved_at": blob.get("saved_at", ""),
    }
    if blob.get("init") is not None:
        source["init"] = blob["init"]  # a fine-tune: the checkpoint (chain) its run started from
    if blob.get("averaged"):
        source["averaged"] = blob["averaged"]  # ``parco average``: the checkpoints whose mean it is
    band_size_m = 0.0
    if band_size_from is not None:
        from parco.model.data.stats import mean_band_size

        band_size_m = round(mean_band_size(band_size_from), 5)
    return export_model(
        model,
        cfg,
        frame,
        out,
        metrics=metrics,
        checkpoint=source,
        opset=opset,
        check=check,
        band_size_m=band_size_m,
    )


def evaluation_entry(summary_path: str | Path, method: str, step: int) -> dict[str, Any]:
    """The summary of ``method`` from a ``parco evaluate`` summary.json, checked to be this checkpoint's."""
    summary = json.loads(Path(summary_path).read_text())
    entry = summary.get("methods", {}).get(method)
    if entry is None:
        raise ExportError(f"{summary_path} has no evaluation of method {method!r}")
    if int(entry.get("step", -1)) != step:
        raise ExportError(
            f"{summary_path} scored {method} at step {entry.get('step')}, but the checkpoint is step {step}"
        )
    return {"resolution": summary.get("resolution"), "stride": summary.get("stride"), **entry}


SERVED_KEYS = ("frames", "tsr", "cd_mm_mean", "cd_mm_median", "fscore_5mm", "rejected", "residual_median_mm")


def served_entry(summary_path: str | Path, checkpoint_sha256: str) -> dict[str, Any]:
    """The headline figures of a served-path summary, checked to be of this checkpoint's bundle."""
    summary = json.loads(Path(summary_path).read_text())
    got = (summary.get("checkpoint") or {}).get("sha256")
    if got != checkpoint_sha256:
        raise ExportError(f"{summary_path} scored a bundle of another checkpoint (sha256 {got})")
    return {
        "backend": summary.get("backend"),  # how it was served, e.g. "engine:DIR (refine steps 40, guard 48)"
        "scene": summary.get("scene"),
        "resolution": summary.get("resolution"),
        "stride": summary.get("stride"),
        "observations": {
            kind: {k: v[k] for k in SERVED_KEYS if k in v} for kind, v in summary["observations"].items()
        },
    }


__all__ = [
    "DEFAULT_OPSET",
    "PARITY_TOL",
    "AggregatorGraph",
    "DecoderGradGraph",
    "DecoderGraph",
    "EncoderGraph",
    "ExportError",
    "ModulatorGraph",
    "check_bundle",
    "export_checkpoint",
    "export_model",
]
