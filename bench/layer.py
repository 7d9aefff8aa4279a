"""Where the engine's volume alarm sits: the surface variation (``parco.core.layer``) of the clouds a
band gives and of clouds that fill a volume, measured on the points the engine keeps of each.

    python -m parco.bench.layer OUT.json DATASET[:SPLIT[:STRIDE]] ... [--draws 20]

For each dataset, every STRIDE-th window end of SPLIT (default ``val``, stride 4: the windows
``parco evaluate`` scores) gives its newest cloud, camera and masking, drawn exactly as the served
evaluation draws them (``served_eval.window_clouds``), prepared by the engine (crop, anchor, the N
points and the held-out ones). The negatives are the newest clouds of ``served_eval.negative_windows``
(what the served evaluation sends) over ``--draws`` seeded draws. The report gives each group's
quantiles and how many of its clouds lie above the engine's ``volume_alarm``. Only the engine's
preparation runs (no network), so it takes seconds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from parco.bench.served_eval import negative_windows, window_clouds
from parco.model.data.dataset import BandDataset
from parco.service.engine import Engine, EngineConfig, EngineError


def quantiles(values: list[float], alarm: float) -> dict[str, Any]:
    v = np.asarray(values, np.float64)
    q = np.percentile(v, [50, 95, 99]) if len(v) else [float("nan")] * 3
    return {
        "clouds": len(v),
        "min": float(v.min()) if len(v) else None,
        "median": float(q[0]),
        "p95": float(q[1]),
        "p99": float(q[2]),
        "max": float(v.max()) if len(v) else None,
        "above_alarm": int((v > alarm).sum()),
    }


def dataset_variations(engine: Engine, spec: str, seed: int = 1234) -> dict[str, list[float]]:
    """The newest clouds' surface variations of one ``DATASET[:SPLIT[:STRIDE]]``, per observation kind."""
    path, split, stride = [*spec.split(":"), "val", "4"][:3]
    data = BandDataset(path)
    T = engine.window
    out: dict[str, list[float]] = {"camera": [], "masking": []}
    for kind in out:
        for s in data.split(split):
            for t in range(T - 1, len(s), int(stride)):
                newest = window_clouds(data, s, t, T, kind, seed)[-1]
                if len(newest) < engine.min_points:
                    continue  # the service would refuse it: no flag to set
                try:
                    out[kind].append(engine.prepare(newest).surface_variation)
                except EngineError:
                    continue
    return out


def negative_variations(engine: Engine, draws: int) -> dict[str, list[float]]:
    """Each negative cloud's surface variation over ``draws`` seeded draws: the newest cloud of the
    window the served evaluation sends (``served_eval.negative_windows``)."""
    out: dict[str, list[float]] = {}
    for seed in range(draws):
        for name, window in negative_windows(seed, engine.window).items():
            out.setdefault(name, []).append(engine.prepare(window[-1]).surface_variation)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m parco.bench.layer", description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("datasets", nargs="+", help="DATASET[:SPLIT[:STRIDE]]")
    ap.add_argument("--bundle", default=None, help="bundle directory (default: the bundled model)")
    ap.add_argument("--draws", type=int, default=20)
    args = ap.parse_args(argv)
    cfg = EngineConfig(workers=1, encoder_threads=1)
    engine = Engine.load(args.bundle, cfg) if args.bundle else Engine.load(cfg=cfg)
    alarm = engine.cfg.volume_alarm
    report: dict[str, Any] = {"volume_alarm": alarm, "bands": {}, "negatives": {}}
    every: list[float] = []
    for spec in args.datasets:
        for kind, values in dataset_variations(engine, spec).items():
            report["bands"][f"{spec} {kind}"] = quantiles(values, alarm)
            every += values
    report["bands_all"] = quantiles(every, alarm)
    report["negatives"] = {k: quantiles(v, alarm) for k, v in negative_variations(engine, args.draws).items()}
    engine.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    r = main()
    print(json.dumps({"bands_all": r["bands_all"], "negatives": r["negatives"]}, indent=2))
