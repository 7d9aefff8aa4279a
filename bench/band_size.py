"""How much of the served error is the band's size, and whether the observations tell it.

The served model reconstructs a band larger or smaller than the ones it was trained on as a band nearer
their size (regression to the mean of what it saw). This measures that through the served engine: every
window of a dataset's camera views is served as sent (scale 1) and scaled by 1/s about its newest
cloud's centroid (a band s times smaller, the same camera geometry scaled with it), and the returned
mesh is scaled back by s and scored against the truth as usual (``served_eval``). A band of 1.25x the
rest size served at s = 1.25 is seen by the network as a rest-size band.

Per scale it writes the served evaluation (``s<scale>/frames.csv``, ``summary.json``) and per window
the served surface's size (``core.metrics.principal_size`` of its vertices, m) and
residuals, and its tube radius (``tube_radius``: 2 V / A of the closed mesh, m) (``s<scale>/sizes.json``);
``report.json`` holds, per scale and per band-size bin, the CD, TSR, F-score and the served size against
the truth's; per bin of the true tube radius, the same scores and the served radius against the true one
(with its range at the first scale: whether the observations tell a thick tube from a thin one); and
what three ways of picking the scale per
window from the observations alone would give (the lowest median residual at the newest frame, the
lowest feed-forward residual, and the scale at which the network's own surface has the size closest to
the reference dataset's mean true size), next to the best scale per window (which needs the truth).

    python -m parco.bench.band_size --data data/select_shifted --reference data/select \
        --scales 1,1.25,0.8 --windows 48 --out results/v2/band_size/select_shifted

Torch-free.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from parco.bench.served_eval import Backend, EngineBackend, Served, ServedEvalConfig, evaluate_served
from parco.core.mesh import Mesh
from parco.core.metrics import principal_size
from parco.model.data.dataset import BandDataset
from parco.model.data.stats import mean_band_size

SIZE_BINS = ((0.0, 0.8), (0.8, 0.9), (0.9, 1.1), (1.1, 1.2), (1.2, float("inf")))
"""Band-size bins (band_scale: the band against the rest size) of the report."""
TUBE_BINS_MM = ((0.0, 20.0), (20.0, 25.0), (25.0, 30.0), (30.0, 35.0), (35.0, float("inf")))
"""Bins of the true tube radius (mm; the rest band's is 25) of the report."""


def tube_radius(mesh: Mesh) -> float:
    """The mean radius of a closed tube-shaped surface, 2 V / A (units of the mesh): exact for a torus
    and for any tube of constant radius; NaN for an empty mesh."""
    if mesh.is_empty:
        return float("nan")
    tm = mesh.to_trimesh()
    return float(2.0 * abs(tm.volume) / tm.area) if tm.area > 0 else float("nan")


@dataclass
class Sized:
    """What ``ScaledBackend`` records of one served window."""

    size_m: float
    tube_radius_m: float
    residual_median_mm: float
    feedforward_median_mm: float | None
    points_newest: int


class ScaledBackend:
    """A backend's reconstructions of every window scaled by 1/s about its newest cloud's centroid p
    (x -> p + (x - p) / s), mapped back (y -> p + s (y - p)): mesh, centre and residuals in the
    window's own world metres. Records each served window's size in ``sized`` (in order)."""

    def __init__(self, inner: Backend, scale: float):
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        self.inner, self.scale = inner, float(scale)
        self.checkpoint, self.frame = inner.checkpoint, inner.frame
        self.min_points, self.window = inner.min_points, inner.window
        self.label = f"{inner.label}, scaled by 1/{self.scale:g}"
        self.sized: list[Sized] = []

    def reconstruct(self, clouds: list[np.ndarray], resolution: int) -> Served:
        s = self.scale
        p = np.asarray(clouds[-1], np.float64).mean(axis=0)
        r = self.inner.reconstruct([p + (np.asarray(c, np.float64) - p) / s for c in clouds], resolution)
        r.mesh = r.mesh.transformed(s, p * (1.0 - s))
        r.center = p + s * (np.asarray(r.center, np.float64) - p)
        r.residual_median_mm *= s
        r.residual_p90_mm *= s
        for name in ("feedforward_median_mm", "held_out_median_mm", "held_out_p90_mm"):
            if getattr(r, name) is not None:
                setattr(r, name, getattr(r, name) * s)
        self.sized.append(
            Sized(
                principal_size(r.mesh.vertices),
                tube_radius(r.mesh),
                r.residual_median_mm,
                r.feedforward_median_mm,
                len(clouds[-1]),
            )
        )
        return r


def _sequence(data: BandDataset, index: int):
    return next(s for s in data.sequences if s.index == index)


def truth_size(data: BandDataset, sequence: int, frame: int) -> float:
    """The size (m, ``principal_size``) of a frame's complete true cloud."""
    seq = _sequence(data, sequence)
    return principal_size(data.frame.to_world(seq.surface(frame)[0]))


def truth_tube_radius(data: BandDataset, sequence: int, frame: int) -> float:
    """The mean radius (m) of a frame's true tube (its nodes' radii: the band's, thinned where stretched)."""
    return float(np.mean(_sequence(data, sequence).state.radii[frame]))


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def read_scale(folder: Path) -> dict[tuple[int, int], dict[str, Any]]:
    """One scale's rows by (sequence, frame), each with its ``sizes.json`` entry (served windows)."""
    rows = list(csv.DictReader((folder / "frames.csv").open()))
    sized = iter(json.loads((folder / "sizes.json").read_text()))
    out = {}
    for r in rows:
        if r["rejected"] == "False":
            r.update(next(sized))
        out[(int(r["sequence"]), int(r["frame"]))] = r
    return out


def _scores(rows: list[dict[str, Any]]) -> dict[str, Any]:
    cd = np.array([_num(r["cd_mm"]) for r in rows])
    return {
        "windows": len(rows),
        "tsr": round(float(np.mean([r["genus_match"] == "True" for r in rows])), 4),
        "cd_mm_mean": round(float(np.mean(cd[np.isfinite(cd)])), 3),
        "fscore_mean": round(float(np.mean([_num(r["fscore"]) for r in rows])), 4),
    }


def report(out: Path, scales: list[float], data: BandDataset, reference_m: float) -> dict[str, Any]:
    """The report of the scales' runs in ``out`` (see the module's docstring)."""
    by = {s: read_scale(out / f"s{s:g}") for s in scales}
    keys = list(by[scales[0]])
    truth = {k: truth_size(data, *k) for k in keys}

    def picked(choose) -> dict[str, Any]:
        return _scores([by[choose(k)][k] for k in keys])

    def lowest(field: str):
        def choose(k):
            vals = [(_num(by[s][k].get(field)), i) for i, s in enumerate(scales)]
            return scales[min((v if np.isfinite(v) else np.inf, i) for v, i in vals)[1]]

        return choose

    def nearest_reference(k):
        gaps = [abs(_num(by[s][k].get("size_m")) / s - reference_m) for s in scales]
        return scales[int(np.nanargmin(gaps))] if np.isfinite(gaps).any() else scales[0]

    result: dict[str, Any] = {"reference_size_m": round(reference_m, 5), "scales": {}, "by_band_size": {}}
    for s in scales:
        result["scales"][f"{s:g}"] = _scores([by[s][k] for k in keys])
    for lo, hi in SIZE_BINS:
        ks = [k for k in keys if lo <= _num(by[scales[0]][k]["band_scale"]) < hi]
        if not ks:
            continue
        entry: dict[str, Any] = {
            "windows": len(ks),
            "truth_size_m": round(float(np.mean([truth[k] for k in ks])), 5),
        }
        for s in scales:
            ratio = [_num(by[s][k].get("size_m")) / truth[k] for k in ks]
            entry[f"{s:g}"] = {
                **_scores([by[s][k] for k in ks]),
                "served_over_true_size": round(float(np.nanmean(ratio)), 4),
            }
        result["by_band_size"][f"{lo:g}-{hi:g}"] = entry
    tube = {k: truth_tube_radius(data, *k) for k in keys}
    result["by_tube_radius_mm"] = {}
    for lo, hi in TUBE_BINS_MM:
        ks = [k for k in keys if lo <= 1000.0 * tube[k] < hi]
        if not ks:
            continue
        served = np.array([_num(by[scales[0]][k].get("tube_radius_m")) for k in ks]) * 1000.0
        entry = {
            "windows": len(ks),
            "truth_tube_mm": round(1000.0 * float(np.mean([tube[k] for k in ks])), 2),
            "served_tube_mm_range": [round(float(np.nanmin(served)), 2), round(float(np.nanmax(served)), 2)]
            if np.isfinite(served).any()
            else None,
        }
        for s in scales:
            ratio = [_num(by[s][k].get("tube_radius_m")) / tube[k] for k in ks]
            entry[f"{s:g}"] = {
                **_scores([by[s][k] for k in ks]),
                "served_over_true_tube": round(float(np.nanmean(ratio)), 4),
            }
        result["by_tube_radius_mm"][f"{lo:g}-{hi:g}"] = entry
    result["chosen_per_window"] = {
        "best_cd_needs_truth": picked(lambda k: min(scales, key=lambda s: _num(by[s][k]["cd_mm"]))),
        "lowest_residual": picked(lowest("residual_median_mm")),
        "lowest_feedforward_residual": picked(lowest("feedforward_median_mm")),
        "size_nearest_reference": picked(nearest_reference),
    }
    return result


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset with camera clouds (its val split is scored)")
    ap.add_argument(
        "--reference", required=True, help="a dataset of the training distribution: the mean true size"
    )
    ap.add_argument("--bundle", default="service/bundled")
    ap.add_argument(
        "--scales", default="1,1.25,0.8", help="comma-separated s; the first is the report's baseline"
    )
    ap.add_argument("--windows", type=int, default=0, help="score the first n windows (0: all)")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    scales = [float(v) for v in a.scales.split(",")]
    out = Path(a.out)
    # the network as sent at each scale: the report weighs the scales itself
    inner = EngineBackend(a.bundle, rescale_outside=(0.0, 0.0))
    cfg = ServedEvalConfig(observations=("camera",), negatives=False, max_windows=a.windows, stride=a.stride)
    for s in scales:
        t0 = time.perf_counter()
        backend = ScaledBackend(inner, s)
        evaluate_served(backend, a.data, out / f"s{s:g}", cfg)
        sizes = [
            {
                "size_m": x.size_m,
                "tube_radius_m": x.tube_radius_m,
                "residual_median_mm": x.residual_median_mm,
                "feedforward_median_mm": x.feedforward_median_mm,
            }
            for x in backend.sized
        ]
        (out / f"s{s:g}" / "sizes.json").write_text(json.dumps(sizes, indent=1))
        print(f"scale {s:g}: {time.perf_counter() - t0:.0f} s", flush=True)
    result = report(out, scales, BandDataset(a.data), mean_band_size(a.reference))
    result.update(data=a.data, reference=a.reference, bundle=a.bundle, windows=a.windows, stride=a.stride)
    (out / "report.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
