"""Evaluation through the served path: what a user of the service gets, scored against the truth.

``parco evaluate --bundle DIR --data SUITE`` runs the exported bundle in the same ``Engine`` the
service runs (its crop, anchor, subsampling, ONNX graphs and numpy SIREN); ``--url URL`` sends the
same windows to a running service over HTTP with the Python client. Either way a window is T raw
clouds in world meters, oldest first, exactly what a user would send (the suite's depth-camera clouds
with their strays, or the paper's masking made into world clouds), and the mesh that comes back (world
meters) is scored with ``parco.model.scoring`` in the frame it was meshed in (the domain around the
response's centre). Also recorded per frame: the observation residual the service reports.

Frames a client could not send (fewer points than the service accepts) are left out of a window; a
window whose newest frame has too few points is scored as a failure (no mesh), and counted. Torch-free.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from parco.core.frames import ModelFrame
from parco.core.mesh import Mesh
from parco.model.data.actions import ActionKind
from parco.model.data.dataset import BandDataset, Sequence
from parco.model.data.observe import mask_augment
from parco.model.scoring import SIDE_COLUMNS, scene_tilt_deg, score_mesh, side_errors, summarise, world_truth

TILT_BINS = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
# Bins of ``breakdown``: the newest frame's point count and the band's size against the rest size.
POINT_BINS = (0.0, 100.0, 300.0, 1000.0, 5000.0, float("inf"))
SCALE_BINS = (0.0, 0.8, 0.9, 1.1, 1.2, float("inf"))
SERVED_SCALE_BINS = (0.0, 0.85, 0.95, 1.05, 1.15, float("inf"))


@dataclass(frozen=True)
class ServedEvalConfig:
    """What a served-path evaluation measures."""

    resolution: int = 128
    """Mesh resolution asked for (the service's default)."""
    stride: int = 4
    """Every stride-th window end of each evaluated sequence."""
    observations: tuple[str, ...] = ("camera", "masking")
    """'camera': the suite's depth-camera clouds; 'masking': the paper's masked views, in meters."""
    split: str = "val"
    """Which sequences of the dataset are scored."""
    seed: int = 1234
    """Seed of the masking draws (the same for every model)."""
    max_windows: int = 0
    """Score at most this many windows per observation kind (0: all)."""
    windows: tuple[tuple[int, int], ...] = ()
    """Score only these windows, as (sequence index, newest frame) pairs (empty: every stride-th)."""
    negatives: bool = True
    """Also send clouds that are not a band (``negative_clouds``) and record the flag they get."""
    plots: int = 0
    """Write this many pictures per kind (evenly spread windows): what was sent, what came back and the
    truth, side by side (``views/*.png``)."""


@dataclass
class Served:
    """One reconstruction as the service returned it."""

    mesh: Mesh
    """World meters."""
    center: np.ndarray
    """World point (m) at the centre of the meshed domain."""
    residual_median_mm: float
    residual_p90_mm: float
    fits: bool
    frames_used: int
    feedforward_median_mm: float | None = None
    refinement: str | None = None
    """What test-time refinement did: "off", "applied", "shortened" or "reverted"."""
    view: int | None = None
    """Which test-time view was served (0: the window as sent)."""
    held_out_median_mm: float | None = None
    """The median at the newest frame's held-out points (None where there were none, or over HTTP)."""
    held_out_p90_mm: float | None = None
    surface_variation: float | None = None
    """The newest cloud's surface variation (``parco.core.layer``): ~0 for a surface, ~0.2 for a volume."""
    blend: int | None = None
    """How many test-time views the served surface averages (1: the served view alone)."""
    scale: float | None = None
    """The scale the window was served at (``EngineConfig.rescale``; 1: as sent; None: not reported)."""
    size_ratio: float | None = None
    """The gate's measured size over the trained one (in-process with rescaling on; else None)."""
    companion: str | None = None
    """What the server's companion model did ("off", "blended", "declined", "chosen"; None: not reported)."""


class Refused(Exception):
    """The service refused a window (a 4xx: e.g. too few points inside the domain)."""


class Backend(Protocol):
    label: str
    checkpoint: dict
    frame: ModelFrame
    min_points: int
    window: int

    def reconstruct(self, clouds: list[np.ndarray], resolution: int) -> Served: ...


class EngineBackend:
    """The bundle in the service's engine, in this process."""

    def __init__(
        self,
        bundle_dir: str | Path,
        refine_steps: int | None = None,
        guard_resolution: int | None = None,
        fallback_steps: tuple[int, ...] | None = None,
        open_ratio: float | None = None,
        views: int | None = None,
        blend: int | None = None,
        reference_points: int | None = None,
        window_below: int | None = None,
        choose_on_fit: bool = False,
        rescale_outside: tuple[float, float] | None = None,
        scale_lr: float | None = None,
        companion: str | None = None,
        companion_views: int = 0,
        blend_resolution: int = 0,
    ):
        import dataclasses

        from parco.service.engine import Engine, EngineConfig

        refine = EngineConfig.refine
        if refine_steps is not None:
            refine = dataclasses.replace(refine, steps=refine_steps)
        if guard_resolution is not None:
            refine = dataclasses.replace(refine, guard_resolution=guard_resolution)
        if fallback_steps is not None:
            refine = dataclasses.replace(refine, fallback_steps=tuple(fallback_steps))
        if open_ratio is not None:
            refine = dataclasses.replace(refine, open_ratio=open_ratio)
        if reference_points is not None:
            refine = dataclasses.replace(refine, reference_points=reference_points)
        if window_below is not None:
            refine = dataclasses.replace(refine, window_below=window_below)
        if scale_lr is not None:
            refine = dataclasses.replace(refine, scale_lr=scale_lr)
        cfg = dataclasses.replace(EngineConfig(), refine=refine)
        if views is not None:
            cfg = dataclasses.replace(cfg, views=views)
        if blend is not None:
            cfg = dataclasses.replace(cfg, blend=blend)
        if choose_on_fit:
            cfg = dataclasses.replace(cfg, choose_on_fit=True)
        if blend_resolution:
            cfg = dataclasses.replace(cfg, blend_resolution=int(blend_resolution))
        if companion is not None:
            cfg = dataclasses.replace(cfg, companion=str(companion), companion_views=int(companion_views))
        if rescale_outside is not None:
            cfg = dataclasses.replace(
                cfg,
                rescale=dataclasses.replace(cfg.rescale, outside=tuple(float(v) for v in rescale_outside)),
            )
        self.engine = Engine.load(bundle_dir, cfg)
        guard = f", guard {refine.guard_resolution}" if refine.steps and refine.guard_resolution else ""
        if guard and refine.shorter_steps:
            guard += f", fallback {'/'.join(map(str, refine.shorter_steps))}"
        if guard and refine.open_ratio:
            guard += f", open {refine.open_ratio:g}"
        if refine.steps and refine.reference_points != EngineConfig.refine.reference_points:
            guard += f", reference points {refine.reference_points}"
        if refine.steps and refine.scale_lr:
            guard += f", scale step {refine.scale_lr:g}"
        if refine.steps and self.engine.window_below:
            guard += f", window points below {self.engine.window_below}"
        shown = f", views {cfg.views}" if cfg.views > 1 else ""
        shown += f", blend {cfg.blend}" if cfg.blend > 1 else ""
        shown += f" checked at {cfg.blend_resolution}" if cfg.blend > 1 and cfg.blend_resolution else ""
        shown += ", views chosen on the window's points" if cfg.choose_on_fit else ""
        shown += f", companion {companion}" if companion is not None else ""
        shown += (
            f" serving {companion_views} of the views" if companion is not None and companion_views else ""
        )
        if self.engine.rescales:
            lo, hi = cfg.rescale.outside
            shown += f", rescaled outside {lo:g}-{hi:g} of the trained size"
        self.label = f"engine:{bundle_dir} (refine steps {refine.steps}{guard}{shown})"
        self.checkpoint = dict(self.engine.manifest.checkpoint)
        self.frame = self.engine.frame
        self.min_points = self.engine.min_points
        self.window = self.engine.window

    def reconstruct(self, clouds: list[np.ndarray], resolution: int) -> Served:
        from parco.service.engine import EngineError, TooFewPointsError

        while True:
            try:
                rec = self.engine.reconstruct(clouds, resolution=resolution)
                break
            except TooFewPointsError as e:
                if len(clouds) == 1:
                    raise Refused(str(e)) from e
                clouds = clouds[1:]  # an old frame left the domain: a streaming client drops it
            except EngineError as e:
                raise Refused(str(e)) from e
        r = rec.residual
        return Served(
            rec.mesh,
            np.asarray(rec.center),
            r.median_mm,
            r.p90_mm,
            r.fits,
            len(clouds),
            r.feedforward_median_mm,
            r.refinement,
            r.view,
            r.held_out_median_mm,
            r.held_out_p90_mm,
            r.surface_variation,
            r.blend,
            r.scale,
            r.size_ratio,
            r.companion,
        )


class HttpBackend:
    """A running service, through the Python client (PLY meshes, facts from the headers); ``views`` /
    ``blend``: each request's test-time quality (None: the service's)."""

    def __init__(
        self, url: str, api_key: str | None = None, views: int | None = None, blend: int | None = None
    ):
        from parco.clients import ParcoClient

        self.client = ParcoClient(url, api_key=api_key)
        self.views, self.blend = views, blend
        info = self.client.model()
        asked = "".join(f", {k} {v}" for k, v in (("views", views), ("blend", blend)) if v is not None)
        self.label = f"http:{url}{asked}"
        self.checkpoint = dict(info.get("checkpoint") or {})
        self.frame = ModelFrame.from_dict(info["frame"])
        self.min_points = int(info.get("limits", {}).get("min_points", 16))
        self.window = int(info["window"])

    def reconstruct(self, clouds: list[np.ndarray], resolution: int) -> Served:
        import trimesh

        from parco.clients import InvalidRequestError

        while True:
            try:
                data, info = self.client.reconstruct_with_info(
                    clouds, format="ply", resolution=resolution, views=self.views, blend=self.blend
                )
                break
            except InvalidRequestError as e:
                if len(clouds) == 1:
                    raise Refused(str(e)) from e
                clouds = clouds[1:]
        if info.empty:
            mesh = Mesh.empty()
        else:
            tm = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="ply", process=False)
            mesh = Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
        return Served(
            mesh,
            np.asarray(info.center, np.float64),
            float(info.residual_median_mm),
            float(info.residual_p90_mm),
            bool(info.fits),
            len(clouds),
            info.feedforward_residual_mm,
            info.refinement,
            info.view,
            surface_variation=info.surface_variation,
            blend=info.blend,
            scale=info.scale,
            companion=info.companion,
        )


def world_clouds(
    data: BandDataset, seq: Sequence, frames: range, kind: str, rng: np.random.Generator
) -> list[np.ndarray]:
    """The raw clouds of ``frames`` in world meters, as a user would send them."""
    out = []
    for f in frames:
        if kind == "camera":
            out.append(seq.camera_points(f))
        else:
            pts, nrm = seq.surface(f)
            out.append(data.frame.to_world(mask_augment(pts, nrm, rng).points))
    return out


def window_clouds(
    data: BandDataset, seq: Sequence, end: int, window: int, kind: str, seed: int
) -> list[np.ndarray]:
    """The raw clouds of the ``window`` frames ending at ``end``, oldest first, exactly as the
    evaluation sends them (the masking drawn from a seed of this window's own)."""
    rng = np.random.default_rng([seed, seq.index, end])
    return world_clouds(data, seq, range(end - window + 1, end + 1), kind, rng)


def bin_index(value: float, edges: tuple[float, ...]) -> int:
    """The half-open bin [edges[i], edges[i + 1]) holding ``value`` (values outside the edges go to
    the first or last bin)."""
    return int(np.clip(np.searchsorted(edges, value, side="right") - 1, 0, len(edges) - 2))


def bin_name(i: int, edges: tuple[float, ...], fmt: str = ".0f") -> str:
    """``"lo-hi"`` of bin ``i`` of ``edges``."""
    return f"{edges[i]:{fmt}}-{edges[i + 1]:{fmt}}"


def tilt_bin(tilt: float) -> str:
    return bin_name(bin_index(tilt, TILT_BINS), TILT_BINS)


def evaluate_served(
    backend: Backend,
    data_dir: str | Path,
    out_dir: str | Path,
    cfg: ServedEvalConfig = ServedEvalConfig(),
    progress: bool = True,
) -> dict[str, Any]:
    """Score every ``cfg.stride``-th window of a dataset split through ``backend``; writes
    ``frames.csv`` and ``summary.json`` in ``out_dir`` and returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = BandDataset(data_dir)
    seqs = data.split(cfg.split)
    T = backend.window
    summary: dict[str, Any] = {
        "negatives": evaluate_negatives(backend, cfg.resolution, cfg.seed) if cfg.negatives else {},
        "backend": backend.label,
        "checkpoint": backend.checkpoint,
        "data": str(data_dir),
        "scene": data.meta.get("scene", {}).get("name", "fixed"),
        "resolution": cfg.resolution,
        "stride": cfg.stride,
        "window": T,
        "observations": {},
    }
    rows: list[dict[str, Any]] = []
    for kind in cfg.observations:
        ends = [(s, t) for s in seqs for t in range(T - 1, len(s), cfg.stride)]
        if cfg.windows:
            wanted = {(int(i), int(t)) for i, t in cfg.windows}
            ends = [(s, t) for s in seqs for t in range(T - 1, len(s)) if (s.index, t) in wanted]
        if cfg.max_windows:
            ends = ends[: cfg.max_windows]
        per: list[dict[str, Any]] = []
        t0 = time.perf_counter()
        to_plot = (
            set(np.linspace(0, len(ends) - 1, cfg.plots).round().astype(int).tolist()) if cfg.plots else set()
        )
        for w, (s, t) in enumerate(tqdm(ends, desc=f"served/{kind}", disable=not progress)):
            clouds = window_clouds(data, s, t, T, kind, cfg.seed)
            row: dict[str, Any] = {
                "observation": kind,
                "sequence": s.index,
                "frame": t,
                "action": ActionKind(int(s.state.action[t])).name.lower(),
                "tilt_deg": round(scene_tilt_deg(s), 1),
                "band_scale": round(s.scene.band_scale, 3),
                "points_newest": len(clouds[-1]),
            }
            sendable = [c for c in clouds if len(c) >= backend.min_points]
            served = None
            if len(clouds[-1]) >= backend.min_points:
                try:
                    served = backend.reconstruct(sendable, cfg.resolution)
                except Refused as e:  # a refused window is a failure, counted
                    row["error"] = str(e)[:200]
            if served is None:
                gt = world_truth(s, t, backend.frame, data.frame.to_world(s.surface(t)[0]).mean(axis=0))
                row.update(score_mesh(Mesh.empty(), gt, backend.frame, cfg.resolution))
                row.update(rejected=True, frames_used=0, residual_median_mm=float("nan"))
                row.update(residual_p90_mm=float("nan"), fits=False, feedforward_residual_mm=None)
                row.update(refinement=None, view=None, surface_variation=None, blend=None, scale=None)
                row.update(size_ratio=None, companion=None)
                row.update(dict.fromkeys(SIDE_COLUMNS, float("nan")))
            else:
                gt = world_truth(s, t, backend.frame, served.center)
                model_mesh = served.mesh.transformed(
                    1.0 / backend.frame.scale, -served.center / backend.frame.scale
                )
                row.update(score_mesh(model_mesh, gt, backend.frame, cfg.resolution))
                row.update(
                    rejected=False,
                    frames_used=served.frames_used,
                    residual_median_mm=round(served.residual_median_mm, 3),
                    residual_p90_mm=round(served.residual_p90_mm, 3),
                    fits=served.fits,
                    feedforward_residual_mm=served.feedforward_median_mm,
                    refinement=served.refinement,
                    view=served.view,
                    surface_variation=served.surface_variation,
                    blend=served.blend,
                    scale=served.scale,
                    size_ratio=None if served.size_ratio is None else round(served.size_ratio, 4),
                    companion=served.companion,
                )
                seen = (np.concatenate(sendable) - served.center) / backend.frame.scale
                row.update({k: round(v, 3) for k, v in side_errors(model_mesh, gt, seen).items()})
            per.append(row)
            if w in to_plot:
                truth_world = data.frame.to_world(s.surface(t)[0])
                mesh = served.mesh if served is not None else Mesh.empty()
                plot_window(
                    out / "views" / f"{kind}_seq{s.index:03d}_f{t:03d}.png", clouds, mesh, truth_world, row
                )
        rows += per
        summary["observations"][kind] = summarise_served(per, time.perf_counter() - t0)
    with (out / "frames.csv").open("w", newline="") as fh:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def negative_clouds(rng: np.random.Generator, n: int = 2000) -> dict[str, np.ndarray]:
    """Clouds that are not a band (world meters, around an arbitrary point): what the service must
    flag instead of inventing a ring. ``gaussian_blob`` is the README's example cloud."""
    c = np.array([0.12, -0.05, 0.2])
    u = rng.uniform(-1.0, 1.0, (n, 2))
    sphere = rng.normal(size=(n, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    sphere = sphere[sphere[:, 2] > 0]  # the half a camera above it sees
    t = rng.uniform(-0.12, 0.12, n)
    a = rng.uniform(0.0, np.pi, n)  # the visible half of a straight rod
    return {
        "gaussian_blob": c + rng.normal(0.0, 0.03, (n, 3)),
        "uniform_box": c + rng.uniform(-0.1, 0.1, (n, 3)),
        "plane_patch": c + np.column_stack([0.1 * u, rng.normal(0.0, 0.001, n)]),
        "sphere_cap": c + 0.06 * sphere,
        "straight_rod": c + np.column_stack([t, 0.025 * np.cos(a), 0.025 * np.sin(a)]),
    }


def negative_windows(seed: int, window: int) -> dict[str, list[np.ndarray]]:
    """Each of ``negative_clouds`` as a window of ``window`` copies with 1 mm of noise, seeded."""
    rng = np.random.default_rng(seed)
    return {
        name: [cloud + rng.normal(0.0, 0.001, cloud.shape) for _ in range(window)]
        for name, cloud in negative_clouds(rng).items()
    }


def evaluate_negatives(backend: Backend, resolution: int = 128, seed: int = 0) -> dict[str, Any]:
    """Each negative cloud as a window of T noisy copies: the residual and flag the service returns."""
    out = {}
    for name, window in negative_windows(seed, backend.window).items():
        try:
            served = backend.reconstruct(window, resolution)
        except Refused as e:
            out[name] = {"refused": str(e)[:200]}
            continue
        topo = served.mesh.topology if not served.mesh.is_empty else None
        out[name] = {
            "residual_median_mm": round(served.residual_median_mm, 3),
            "residual_p90_mm": round(served.residual_p90_mm, 3),
            "fits": served.fits,
            "held_out_median_mm": served.held_out_median_mm,
            "held_out_p90_mm": served.held_out_p90_mm,
            "surface_variation": served.surface_variation,
            "feedforward_median_mm": served.feedforward_median_mm,
            "genus": topo.genus if topo else None,
            "empty": served.mesh.is_empty,
        }
    return out


def plot_window(path: Path, clouds: list[np.ndarray], mesh: Mesh, truth: np.ndarray, row: dict) -> None:
    """Three views of one window: the clouds sent (newest in red), the returned surface (blue) and the
    true surface (grey), on common axes around the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    c = truth.mean(axis=0)
    r = 0.6 * float(np.ptp(truth, axis=0).max()) + 0.02
    fig = plt.figure(figsize=(13.5, 4.6), dpi=90)
    views = [(25, -60), (85, -90), (0, 0)]
    verts = mesh.sample(6000) if not mesh.is_empty else np.zeros((0, 3))
    for k, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        ax.scatter(*truth[::3].T, s=0.4, c="0.75", depthshade=False, linewidths=0, label="truth")
        if len(verts):
            ax.scatter(*verts.T, s=0.4, c="tab:blue", depthshade=False, linewidths=0, label="returned")
        for old in clouds[:-1]:
            ax.scatter(*old.T, s=0.6, c="tab:orange", alpha=0.3, depthshade=False, linewidths=0)
        ax.scatter(*clouds[-1].T, s=1.5, c="tab:red", depthshade=False, linewidths=0, label="newest cloud")
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.tick_params(labelsize=5)
        if k == 0:
            ax.legend(fontsize=6, markerscale=8, loc="upper left")
    fig.suptitle(
        f"{path.stem}: genus {row['genus']} (truth {row['gt_genus']}), CD {row['cd_mm']:.1f} mm, "
        f"residual {row['residual_median_mm']} mm, tilt {row['tilt_deg']} deg, {row['points_newest']} pts",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _median(values: list) -> float | None:
    v = np.array([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else None


def summarise_served(rows: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """``summarise`` plus the residuals, rejections and a breakdown by tilt."""
    res = np.array([r["residual_median_mm"] for r in rows], np.float64)
    res = res[np.isfinite(res)]
    by_tilt = {}
    for name in sorted({tilt_bin(r["tilt_deg"]) for r in rows}, key=lambda b: float(b.split("-")[0])):
        sub = [r for r in rows if tilt_bin(r["tilt_deg"]) == name]
        s = summarise(sub, 0.0)
        by_tilt[name] = {k: s[k] for k in ("frames", "tsr", "cd_mm_mean")}
    return {
        **summarise(rows, seconds),
        "rejected": int(sum(r["rejected"] for r in rows)),
        "residual_median_mm": float(np.median(res)) if len(res) else float("nan"),
        "residual_p90_mm_median": float(
            np.median([r["residual_p90_mm"] for r in rows if np.isfinite(r["residual_p90_mm"])])
        )
        if len(res)
        else float("nan"),
        "fits_share": float(np.mean([r["fits"] for r in rows])),
        "feedforward_residual_median_mm": _median([r["feedforward_residual_mm"] for r in rows]),
        "refinement": {
            k: int(sum(r.get("refinement") == k for r in rows))
            for k in ("applied", "shortened", "reverted", "off")
        },
        "views_served": {
            str(v): sum(r.get("view") == v for r in rows)
            for v in sorted({r["view"] for r in rows if r.get("view") is not None})
        },
        "blends_served": {
            str(b): sum(r.get("blend") == b for r in rows)
            for b in sorted({r["blend"] for r in rows if r.get("blend") is not None})
        },
        "by_tilt": by_tilt,
    }


def comparison_chart(root: str | Path, out: str | Path) -> None:
    """Bars of CD (blue) and TSR (red) per method, one panel per suite and observation kind, from
    ``root/<method>/<suite>/summary.json`` (the layout of ``results/v2/compare_4000``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    methods = [m for m in ("parco", "parco_no_temporal", "inr_dom") if (root / m).is_dir()]
    labels = {"parco": "ParCo-SDF", "parco_no_temporal": "ParCo-SDF$^{-T}$", "inr_dom": "INR-DOM (ours)"}
    panels = [(s, k) for s in ("suite_in", "suite_shifted") for k in ("camera", "masking")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 3.6), dpi=100)
    for ax, (suite, kind) in zip(axes, panels, strict=True):
        rows = [
            json.loads((root / m / suite / "summary.json").read_text())["observations"][kind] for m in methods
        ]
        x = np.arange(len(methods))
        ax.bar(
            x - 0.2,
            [r["cd_mm_mean"] for r in rows],
            0.4,
            yerr=[r["cd_mm_std"] for r in rows],
            color="tab:blue",
            capsize=3,
        )
        ax.set_ylabel("Chamfer distance (mm)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.bar(x + 0.2, [100 * r["tsr"] for r in rows], 0.4, color="tab:red")
        ax2.set_ylim(0, 105)
        ax2.set_ylabel("TSR (%)", color="tab:red")
        ax.set_xticks(x, [labels[m] for m in methods], fontsize=7)
        ax.set_title(f"{suite.replace('suite_', '')} suite, {kind} ({rows[0]['frames']} windows)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``frames.csv`` written by ``evaluate_served``, with the fields the summaries use
    parsed back (sequence, frame, genus_match, cd_mm, fscore)."""
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows.append(
                {
                    **r,
                    "sequence": int(r["sequence"]),
                    "frame": int(r["frame"]),
                    "genus_match": r["genus_match"] == "True",
                    "cd_mm": float(r["cd_mm"]),
                    "fscore": float(r["fscore"]),
                }
            )
    return rows


def breakdown(frames_csv: str | Path, worst: int = 5) -> dict[str, Any]:
    """Where a run's Chamfer error comes from, per observation kind: the windows binned by the newest
    frame's point count and by the band's size, each bin's TSR, mean CD and share of the summed CD,
    and the ``worst`` episodes by mean CD (with their size, tilt and newest point count); where the run
    has ``side_errors``' columns, each bin's mean signed error of the unseen and seen sides. Where some
    window was served at a scale other than 1 (rescaling or a scale frame), also binned by that scale
    s, with the correlation of s with the true band scale (how well s measured the size). Over the
    windows that were meshed (a rejected window has no CD to attribute)."""
    rows = read_rows(frames_csv)
    return {
        kind: _breakdown([r for r in rows if r["observation"] == kind and np.isfinite(r["cd_mm"])], worst)
        for kind in sorted({r["observation"] for r in rows})
    }


def _breakdown(rows: list[dict[str, Any]], worst: int) -> dict[str, Any]:
    from parco.model.scoring import by_episode, scores

    total = sum(r["cd_mm"] for r in rows)

    sided = any(r.get("unseen_signed_mm") not in (None, "") for r in rows)

    def stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
        s = scores(rs)
        out = {
            **{k: s[k] for k in ("frames", "tsr", "cd_mm_mean")},
            "cd_share": sum(r["cd_mm"] for r in rs) / total if total else float("nan"),
        }
        if sided:  # where the unseen side lies: inside the true band (< 0) or outside it (> 0)
            for k in ("unseen_signed_mm", "unseen_abs_mm", "seen_signed_mm"):
                v = np.array([float(r[k]) for r in rs if r.get(k) not in (None, "")])
                v = v[np.isfinite(v)]
                out[k] = float(v.mean()) if len(v) else float("nan")
        return out

    def binned(values: list[float], edges: tuple[float, ...], fmt: str) -> dict[str, Any]:
        """The rows binned by ``values`` (one per row)."""
        by: dict[int, list[dict[str, Any]]] = {}
        for r, v in zip(rows, values, strict=True):
            by.setdefault(bin_index(v, edges), []).append(r)
        return {bin_name(i, edges, fmt): stats(by[i]) for i in sorted(by)}

    def column(field: str) -> list[float]:
        return [float(r[field]) for r in rows]

    ranked = sorted(by_episode(rows).values(), key=lambda rs: -scores(rs)["cd_mm_mean"])
    served = [_served_scale(r) for r in rows]
    by_scale: dict[str, Any] = {}
    if any(s != 1.0 for s in served):
        r_scale = float(np.corrcoef(served, column("band_scale"))[0, 1]) if len(rows) > 1 else float("nan")
        by_scale = {
            "by_served_scale": binned(served, SERVED_SCALE_BINS, ".2f"),
            "served_scale_vs_band_scale": r_scale,
        }
    return {
        "windows": len(rows),
        "cd_mm_mean": scores(rows)["cd_mm_mean"] if rows else float("nan"),
        "by_points_newest": binned(column("points_newest"), POINT_BINS, ".0f"),
        "by_band_scale": binned(column("band_scale"), SCALE_BINS, ".1f"),
        **by_scale,
        "worst_episodes": [
            {
                "sequence": rs[0]["sequence"],
                **stats(rs),
                "action": rs[0]["action"],
                "band_scale": float(rs[0]["band_scale"]),
                "tilt_deg": float(rs[0]["tilt_deg"]),
                "points_newest": int(rs[0]["points_newest"]),
            }
            for rs in ranked[:worst]
        ],
    }


def _served_scale(row: dict[str, Any]) -> float:
    """The scale a window was served at (the ``scale`` column; 1 where empty or absent)."""
    s = row.get("scale")
    return float(s) if s not in (None, "") else 1.0


def paired_difference(a_csv: str | Path, b_csv: str | Path) -> dict[str, Any]:
    """B minus A on the windows both scored (per observation kind): TSR, mean CD and F-score, each with
    a 95 % interval that resamples whole episodes, the two models' windows kept paired. Where the
    interval excludes 0 the difference is more than the episodes' luck."""
    a = {(r["observation"], r["sequence"], r["frame"]): r for r in read_rows(a_csv)}
    b = {(r["observation"], r["sequence"], r["frame"]): r for r in read_rows(b_csv)}
    out: dict[str, Any] = {}
    for kind in sorted({k[0] for k in a} & {k[0] for k in b}):
        keys = sorted(k for k in a.keys() & b.keys() if k[0] == kind)
        pairs = [{"sequence": k[1], "a": a[k], "b": b[k]} for k in keys]
        out[kind] = {"windows": len(pairs), "episodes": len({p["sequence"] for p in pairs})}
        out[kind].update(paired_scores(pairs))
    return out


def paired_scores(pairs: list[dict[str, Any]]) -> dict[str, Any]:
    """Paired windows ({"sequence", "a": row, "b": row}) -> per score (TSR, mean CD, F-score) A's, B's,
    B minus A and its 95 % interval resampling whole episodes."""
    from parco.model.scoring import episode_interval, scores

    def diff(rows: list[dict[str, Any]], key: str) -> float:
        return scores([r["b"] for r in rows])[key] - scores([r["a"] for r in rows])[key]

    return {
        key: {
            "a": scores([p["a"] for p in pairs])[key],
            "b": scores([p["b"] for p in pairs])[key],
            "b_minus_a": diff(pairs, key),
            "ci95": episode_interval(pairs, lambda rs, k=key: diff(rs, k)),
        }
        for key in ("tsr", "cd_mm_mean", "fscore_5mm")
    }


USAGE = """usage: python -m parco.bench.served_eval chart ROOT OUT.png
       python -m parco.bench.served_eval compare A/frames.csv B/frames.csv
       python -m parco.bench.served_eval breakdown RUN/frames.csv
           (the CD by newest-frame point count, by band size, and the worst episodes)
       python -m parco.bench.served_eval negatives BUNDLE OUT.json [VIEWS [DRAWS]]
           (what the engine says of clouds that are not bands, over DRAWS seeded draws of them)"""

if __name__ == "__main__":
    import sys

    if len(sys.argv) == 4 and sys.argv[1] == "chart":
        comparison_chart(sys.argv[2], sys.argv[3])
    elif len(sys.argv) in (4, 5, 6) and sys.argv[1] == "negatives":
        views = int(sys.argv[4]) if len(sys.argv) > 4 else None
        draws = int(sys.argv[5]) if len(sys.argv) > 5 else 1
        backend = EngineBackend(sys.argv[2], views=views)
        runs = [evaluate_negatives(backend, seed=seed) for seed in range(draws)]
        found = {
            "backend": backend.label,
            "draws": draws,
            "flagged": {k: sum(not r[k].get("fits", True) for r in runs) for k in runs[0]},
            "runs": runs,
        }
        Path(sys.argv[3]).write_text(json.dumps(found, indent=2) + "\n")
        print(json.dumps(found["flagged"]))
    elif len(sys.argv) == 3 and sys.argv[1] == "breakdown":
        print(json.dumps(breakdown(sys.argv[2]), indent=2))
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        print(json.dumps(paired_difference(sys.argv[2], sys.argv[3]), indent=2))
    else:
        raise SystemExit(USAGE)
