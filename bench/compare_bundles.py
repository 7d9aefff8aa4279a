"""Two bundles side by side in one process: mesh extraction at 128 (``--resolution``) and end-to-end latency.

    python -m parco.bench.compare_bundles OLD_BUNDLE NEW_BUNDLE --data data/suite_in --repeats 5

The old bundle runs without refinement by default (as it was served), the new one with the
engine's default refinement; ``--old-refine-steps N`` gives the old one the engine's refinement (its
guard and fallbacks too) with N steps, so ``--old-refine-steps 40`` serves both as the engine does;
``--old-window-below N`` gives the old one that ``RefineConfig.window_below`` (0: a sparse newest frame
refined on its own points, as before; default the engine's), so one bundle against itself times that;
``--old-rescale-outside LOW HIGH`` likewise its ``RescaleConfig.outside`` (``0 0``: never rescaled);
``--new-companion BUNDLE`` serves the new one with that companion bundle (``EngineConfig.companion``), so
one bundle against itself with a companion times what the companion costs; ``--new-companion-views K``
has the companion serve K of the new one's views instead (``EngineConfig.companion_views``);
``--new-views N`` serves the new one with N test-time views (``EngineConfig.views``), so a sixth view for
the companion (``--new-views 6 --new-companion-views 1``) is timed against the default's five.
Both engines get the same windows (the suite's depth-camera clouds), timed in alternation so that
the machine's load hits both alike; the best of ``--repeats`` is kept per window. Reported per
bundle: the median over windows of mesh extraction at 128 on its field (the same work whatever the
weights) and of end to end (clouds in, GLB bytes out: encode, aggregate, modulate, refine, mesh),
and the new / old ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from parco.bench.run import best_time
from parco.model.data.dataset import BandDataset
from parco.service.engine import Engine, EngineConfig


def compare(
    old: str,
    new: str,
    data: str,
    windows: int,
    repeats: int,
    old_refine: int,
    resolution: int = 128,
    old_window_below: int | None = None,
    old_rescale_outside: tuple[float, float] | None = None,
    new_companion: str | None = None,
    new_companion_views: int = 0,
    new_views: int | None = None,
) -> dict:
    """Median seconds per bundle of mesh extraction and of end to end at ``resolution``, and new / old."""
    refine = dataclasses.replace(EngineConfig.refine, steps=old_refine)
    if old_window_below is not None:
        refine = dataclasses.replace(refine, window_below=old_window_below)
    rescale = EngineConfig.rescale
    if old_rescale_outside is not None:
        rescale = dataclasses.replace(rescale, outside=tuple(float(v) for v in old_rescale_outside))
    old_cfg = EngineConfig(refine=refine, rescale=rescale)
    engines = {
        "old": Engine.load(old, old_cfg),
        "new": Engine.load(
            new,
            EngineConfig(
                companion=new_companion,
                companion_views=new_companion_views,
                views=EngineConfig.views if new_views is None else new_views,
            ),
        ),
    }
    seqs = BandDataset(data).split("val")[:windows]
    times: dict[str, dict[str, list[float]]] = {k: {"mesh": [], "end_to_end": []} for k in engines}
    for s in seqs:
        clouds = [c for c in (s.camera_points(f) for f in range(4)) if len(c) >= 16]
        for name, e in engines.items():
            field = e.window_field(clouds)
            mesh, _ = best_time(lambda e=e, f=field: e.mesh(f, resolution), repeats, warmup=False)
            end_to_end, _ = best_time(
                lambda e=e, c=clouds: e.reconstruct(c, resolution=resolution).to_bytes("glb"),
                repeats,
                warmup=False,
            )
            times[name]["mesh"].append(mesh)
            times[name]["end_to_end"].append(end_to_end)
    out = {
        name: {k: float(np.median(v)) for k, v in t.items()}
        | {
            "refine_steps": engines[name].cfg.refine.steps,
            "window_below": engines[name].window_below,
            "rescale_outside": list(engines[name].cfg.rescale.outside),
            "companion": engines[name].cfg.companion,
            "companion_views": engines[name].cfg.companion_views,
            "views": engines[name].cfg.views,
        }
        for name, t in times.items()
    }
    out["ratio_new_over_old"] = {k: out["new"][k] / out["old"][k] for k in ("mesh", "end_to_end")}
    out["windows"], out["repeats"], out["resolution"] = len(seqs), repeats, resolution
    for e in engines.values():
        e.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--data", default="data/suite_in")
    p.add_argument("--windows", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--old-refine-steps", type=int, default=0, help="the old bundle as served before (0)")
    p.add_argument("--resolution", type=int, default=128, help="mesh resolution of both")
    p.add_argument(
        "--old-window-below", type=int, default=None, help="the old one's refine window_below (the engine's)"
    )
    p.add_argument(
        "--old-rescale-outside",
        type=float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="the old one's rescaling gate (0 0: never; default the engine's)",
    )
    p.add_argument("--new-companion", default=None, metavar="BUNDLE", help="the new one's companion bundle")
    p.add_argument(
        "--new-companion-views",
        type=int,
        default=0,
        metavar="K",
        help="of the new one's views, the companion's",
    )
    p.add_argument(
        "--new-views",
        type=int,
        default=None,
        metavar="N",
        help="the new one's test-time views (default: the engine's, EngineConfig.views)",
    )
    p.add_argument("--out", default=None)
    a = p.parse_args()
    r = compare(
        a.old,
        a.new,
        a.data,
        a.windows,
        a.repeats,
        a.old_refine_steps,
        a.resolution,
        a.old_window_below,
        a.old_rescale_outside,
        a.new_companion,
        a.new_companion_views,
        a.new_views,
    )
    r["data"] = a.data
    print(json.dumps(r, indent=2))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(r, f, indent=2)


if __name__ == "__main__":
    main()
