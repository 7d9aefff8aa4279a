"""How far the older frames' camera points lie from the newest frame's true surface.

Test-time refinement fits a window's field to its newest frame's points. When that frame has few (a
far or grazing camera), the window's older frames could lend theirs, at the price of a bias: the band
moved since. This measures that price on a dataset with camera clouds: for every ``stride``-th window
(the served evaluation's), the median |SDF| of each lag's camera points (0: the newest frame, 1: the
one before, ...) to the newest frame's exact tube (``Sequence.tube``), in millimetres, over all
windows and over those whose newest frame has fewer than ``--sparse`` points.

    python -m parco.bench.window_points --data data/suite_shifted --out results/v2/window_points_shifted.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from parco.model.data.dataset import BandDataset


def lag_residuals(data: BandDataset, split: str, window: int, stride: int) -> list[dict[str, Any]]:
    """Per scored window: the newest frame's point count and, per lag, the median |SDF| (mm) of that
    frame's camera points to the newest frame's tube (None for an empty frame)."""
    rows = []
    for s in data.split(split):
        for t in range(window - 1, len(s), stride):
            tube = s.tube(t, model_units=False)
            clouds = [s.camera_points(t - k) for k in range(window)]  # newest first
            lags = [float(np.median(np.abs(tube.sdf(c)))) * 1e3 if len(c) else None for c in clouds]
            rows.append({"sequence": s.index, "frame": t, "points_newest": len(clouds[0]), "lags": lags})
    return rows


def summarise(rows: list[dict[str, Any]], window: int) -> dict[str, Any]:
    """Median over windows of each lag's median |SDF| (mm), and how many windows had that lag."""
    out: dict[str, Any] = {"windows": len(rows)}
    for k in range(window):
        vals = [r["lags"][k] for r in rows if r["lags"][k] is not None]
        out[f"lag{k}_median_mm"] = round(float(np.median(vals)), 3) if vals else None
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder with camera clouds")
    ap.add_argument("--split", default="val")
    ap.add_argument("--window", type=int, default=4, help="frames per window (the model's T)")
    ap.add_argument("--stride", type=int, default=4, help="every n-th window, as the served evaluation")
    ap.add_argument("--sparse", type=int, default=100, help="a newest frame below this many points is sparse")
    ap.add_argument("--out", help="JSON file to write")
    a = ap.parse_args(argv)
    rows = lag_residuals(BandDataset(a.data), a.split, a.window, a.stride)
    result = {
        "data": a.data,
        "split": a.split,
        "stride": a.stride,
        "all": summarise(rows, a.window),
        f"newest_below_{a.sparse}": summarise([r for r in rows if r["points_newest"] < a.sparse], a.window),
    }
    print(json.dumps(result, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({**result, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
