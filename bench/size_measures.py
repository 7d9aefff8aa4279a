"""How well a band's size can be read off what a camera sees: candidate measures for a scale frame.

A scale frame (``data.scale_reference``, ``core.frames.observation_scale``) divides each window by its
measured size over a reference, so the measure's error relative to the band's true scale is noise the
frame adds. For every ``stride``-th camera window of a dataset split (4 frames, canonical frame, cropped
as training crops them) this measures, per window:

- ``newest``: ``principal_size`` of the newest cloud's distinct points (what ``observation_scale`` uses);
- ``window``: ``principal_size`` of the distinct points of all the window's clouds;
- ``circle``: the radius of a least-squares circle through the newest cloud's points in their principal
  plane (an arc of a ring gives its radius; an in-plane spread does not);
- ``surface``: ``principal_size`` of the true surface (what no camera sees; the floor of the others);

and reports, for each, the spread of log(measure / band scale) over the windows (the noise a frame
built on it would add, whatever its reference) and its correlation with the band scale; and the spread
of log(band scale) itself (``band_scale_log_std``: what the network sees without a frame). A frame
built on a measure helps only where that measure's spread is below the band scale's own.

A partial frame (``data.scale_power`` p < 1) divides a window by (measure / reference) ** p instead,
which shrinks the measure towards the reference: the window is then shown at a size whose log spreads
as std(log band scale - p log measure). ``powers`` reports that spread for the newest cloud's measure
(the one ``observation_scale`` uses) at p = 0, 0.25, ..., 1 (0 is no frame, 1 the full frame), and the
power that minimises it with its spread (``best``, from the least-squares slope of log band scale on
log measure).

    python -m parco.bench.size_measures data/select [--split val] [--stride 4] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from parco.core.metrics import principal_size

MEASURES = ("newest", "window", "circle", "surface")
POWERS = (0.0, 0.25, 0.5, 0.75, 1.0)


def circle_radius(points: np.ndarray) -> float:
    """Radius of the least-squares (Kasa) circle through ``points`` projected on their two principal
    axes (units of the input; NaN below 8 points or for a degenerate fit)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 8:
        return float("nan")
    c = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov(c.T))
    xy = c @ vecs[:, 1:]  # the two largest axes
    a = np.column_stack([xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    r2 = sol[2] + (sol[0] ** 2 + sol[1] ** 2) / 4.0
    return float(np.sqrt(r2)) if r2 > 0 else float("nan")


def window_measures(item: dict[str, Any]) -> dict[str, float]:
    """The four measures of one window sample (model units)."""
    obs = np.asarray(item["observations"], np.float64)
    newest = np.unique(obs[-1], axis=0)
    return {
        "newest": principal_size(newest),
        "window": principal_size(np.unique(obs.reshape(-1, 3), axis=0)),
        "circle": circle_radius(newest),
        "surface": principal_size(np.asarray(item["surface_points"], np.float64)),
    }


def summarize(rows: list[dict[str, float]]) -> dict[str, Any]:
    """Per measure: windows measured, the standard deviation of log(measure / band scale), the
    correlation of log(measure) with log(band scale) and the median measure; and the standard deviation
    of log(band scale) over all the windows."""
    lb_all = np.log([r["band_scale"] for r in rows])
    out: dict[str, Any] = {"windows": len(rows), "band_scale_log_std": float(np.std(lb_all))}
    for m in MEASURES:
        pairs = np.array([(r[m], r["band_scale"]) for r in rows if np.isfinite(r[m]) and r[m] > 0])
        if len(pairs) < 3:
            out[m] = {"windows": len(pairs)}
            continue
        lm, lb = np.log(pairs[:, 0]), np.log(pairs[:, 1])
        out[m] = {
            "windows": len(pairs),
            "log_ratio_std": float(np.std(lm - lb)),
            "corr_log": float(np.corrcoef(lm, lb)[0, 1]) if np.ptp(lb) > 0 else float("nan"),
            "median": float(np.median(pairs[:, 0])),
        }
    out["powers"] = shown_spread(rows, "newest")
    return out


def shown_spread(rows: list[dict[str, float]], m: str) -> dict[str, Any]:
    """The log spread of the size a window is shown at under a partial frame on measure ``m``:
    std(log band scale - p log measure) for each p in ``POWERS``, and the minimising p (``best``)."""
    pairs = np.array([(r[m], r["band_scale"]) for r in rows if np.isfinite(r[m]) and r[m] > 0])
    if len(pairs) < 3:
        return {"measure": m, "windows": len(pairs)}
    lm, lb = np.log(pairs[:, 0]), np.log(pairs[:, 1])
    spread = {f"{p:g}": float(np.std(lb - p * lm)) for p in POWERS}
    var_m = float(np.var(lm))
    best = float(np.cov(lb, lm, bias=True)[0, 1] / var_m) if var_m > 0 else 0.0
    return {
        "measure": m,
        "windows": len(pairs),
        "spread": spread,
        "best": {"power": best, "spread": float(np.std(lb - best * lm))},
    }


def measure(root: str | Path, split: str = "val", stride: int = 4) -> dict[str, Any]:
    """Every ``stride``-th camera window of ``split``: its measures and the band's scale."""
    from parco.model.data.dataset import BandDataset
    from parco.model.data.windows import WindowConfig, WindowDataset

    layout = WindowConfig(observation="camera", canonical=True, stride=stride)
    ds = WindowDataset(BandDataset(root), split, layout)
    rows = []
    for i in range(len(ds)):
        item = ds[i]
        seq = ds.data.sequences[int(item["sequence"])]
        rows.append({**window_measures(item), "band_scale": float(seq.scene.band_scale)})
    return {"data": str(root), "split": split, "stride": stride, **summarize(rows)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--split", default="val")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    found = measure(a.data, a.split, a.stride)
    text = json.dumps(found, indent=2)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
