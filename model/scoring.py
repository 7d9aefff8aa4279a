"""Scoring a reconstruction against the simulator's truth: one implementation for every path.

Training-time validation, ``parco evaluate`` on torch checkpoints and the served-path evaluation
(the engine in-process, or a running service over HTTP) all score a model-unit mesh with
``score_mesh`` against a ``GroundTruth`` expressed in the frame that mesh was made in:

- genus of the predicted mesh against the genus of the exact SDF's mesh over the same domain at the
  same resolution; TSR = the share of frames that match;
- Chamfer distance CD = 0.5 * (mean over mesh vertices of the distance to the nearest point of the
  complete cloud P* + mean over P* of the distance to the nearest mesh vertex), in mm; an empty mesh
  scores CD = inf, excluded from the CD mean and counted separately;
- F-score at 5 mm between the same two point sets;
- where the window's observed points are known (``side_errors``), the same mesh split into the side
  the window saw and the side it did not, with the exact signed distance of each side's vertices to
  the true tube: whether the unseen side lies inside the band (too small there) or outside it.

Torch-free.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from parco.core.frames import ModelFrame
from parco.core.mesh import Mesh
from parco.core.metrics import chamfer_distance, fscore, nearest_distances
from parco.core.tube import Tube
from parco.model.data.dataset import Sequence, ground_truth_mesh

FSCORE_MM = 5.0
SEEN_MM = 10.0
"""A mesh vertex (or a true surface point) within this of an observed point is on the seen side
(``side_errors``): about a quarter of the rest tube's diameter, a few times the depth noise."""
SIDE_COLUMNS = ("seen_share", "seen_signed_mm", "unseen_signed_mm", "unseen_abs_mm", "truth_unseen_mm")


@dataclass
class GroundTruth:
    """One frame's truth in the model units of the frame its prediction was meshed in."""

    tube: Tube
    """The exact band geometry (model units)."""
    cloud: np.ndarray
    """(S, 3) the complete cloud P* (model units)."""
    mm_per_unit: float
    """Millimetres per model unit."""
    key: tuple | None = None
    """Cache key of its genus (None: not cached, e.g. a window-specific frame)."""


def frame_truth(
    seq: Sequence,
    f: int,
    rotation: np.ndarray | None = None,
    centre: np.ndarray | None = None,
    scale: float | None = None,
):
    """Frame ``f``'s truth in the dataset's model units, moved by x -> (R x - centre) / scale (a
    window's canonical frame) when given; its millimetres per unit then grow by the scale."""
    tube, cloud = seq.tube(f), seq.surface(f)[0].astype(np.float64)
    mm = 1000.0 * seq.frame.scale
    if rotation is None and centre is None and scale is None:
        return GroundTruth(tube, cloud, mm, key=(str(seq.directory), f))
    r = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    c = np.zeros(3) if centre is None else np.asarray(centre, np.float64)
    s = 1.0 if scale is None else float(scale)
    return GroundTruth(Tube((tube.points @ r.T - c) / s, tube.radii / s), (cloud @ r.T - c) / s, mm * s)


def world_truth(seq: Sequence, f: int, frame: ModelFrame, center: np.ndarray) -> GroundTruth:
    """Frame ``f``'s truth in the model units of ``frame`` centred on the world point ``center`` (m):
    the frame the engine meshed a window in."""
    world = seq.tube(f, model_units=False)
    cloud = seq.frame.to_world(seq.surface(f)[0]).astype(np.float64)
    c = np.asarray(center, np.float64)
    return GroundTruth(world.transformed(frame.scale, c), (cloud - c) / frame.scale, 1000.0 * frame.scale)


_GT_GENUS: dict[tuple, int] = {}


def gt_genus(truth: GroundTruth, frame: ModelFrame, resolution: int) -> int:
    """Genus of the exact SDF's mesh over the domain, at ``resolution`` (cached per frame when keyed)."""
    key = None if truth.key is None else (*truth.key, resolution, frame.half_extent)
    if key is not None and key in _GT_GENUS:
        return _GT_GENUS[key]
    genus = ground_truth_mesh(truth.tube, frame, resolution).topology.genus
    if key is not None:
        _GT_GENUS[key] = genus
    return genus


def score_mesh(mesh: Mesh, truth: GroundTruth, frame: ModelFrame, resolution: int) -> dict[str, Any]:
    """Per-frame metrics of a model-unit mesh against the truth in the same model units."""
    genus_true = gt_genus(truth, frame, resolution)
    topo = mesh.topology if not mesh.is_empty else None
    row: dict[str, Any] = {
        "genus": topo.genus if topo else -1,
        "gt_genus": genus_true,
        "genus_match": bool(topo is not None and topo.genus == genus_true),
        "components": topo.components if topo else 0,
        "watertight": bool(topo.watertight) if topo else False,
        "n_vertices": len(mesh.vertices),
    }
    if mesh.is_empty:
        return {**row, "cd_mm": float("inf"), "fscore": 0.0}
    verts, cloud = mesh.vertices * truth.mm_per_unit, truth.cloud * truth.mm_per_unit
    row["cd_mm"] = float(chamfer_distance(verts, cloud))
    row["fscore"] = float(fscore(verts, cloud, FSCORE_MM))
    return row


def side_errors(
    mesh: Mesh, truth: GroundTruth, observed: np.ndarray, seen_mm: float = SEEN_MM
) -> dict[str, float]:
    """Where a model-unit mesh is wrong, split by what its window saw (``observed``: the window's
    points, model units of the same frame): ``seen_share``, the share of the mesh's vertices within
    ``seen_mm`` of an observed point; ``seen_signed_mm`` and ``unseen_signed_mm``, the median exact
    signed distance (negative inside the true tube) of those vertices and of the rest; ``unseen_abs_mm``,
    the mean |distance| of the rest; ``truth_unseen_mm``, the mean distance from the true surface points
    farther than ``seen_mm`` from every observed point to the nearest vertex (the completeness of the
    unseen side). A negative ``unseen_signed_mm`` says the surface nobody saw lies inside the band: the
    band guessed too small or too thin there; positive: too large. NaN where a side is empty."""
    nan = float("nan")
    out = dict.fromkeys(SIDE_COLUMNS, nan)
    obs = np.asarray(observed, np.float64).reshape(-1, 3)
    if mesh.is_empty or not len(obs):
        return out
    verts = np.asarray(mesh.vertices, np.float64)
    limit = seen_mm / truth.mm_per_unit
    seen_tree = cKDTree(obs)
    seen = seen_tree.query(verts, distance_upper_bound=limit)[0] <= limit
    signed = truth.tube.sdf(verts) * truth.mm_per_unit
    out["seen_share"] = float(seen.mean())
    if seen.any():
        out["seen_signed_mm"] = float(np.median(signed[seen]))
    if (~seen).any():
        out["unseen_signed_mm"] = float(np.median(signed[~seen]))
        out["unseen_abs_mm"] = float(np.abs(signed[~seen]).mean())
    unseen_truth = seen_tree.query(truth.cloud, distance_upper_bound=limit)[0] > limit
    if unseen_truth.any():
        d = nearest_distances(truth.cloud[unseen_truth], verts)
        out["truth_unseen_mm"] = float(d.mean() * truth.mm_per_unit)
    return out


def item_truth(seq: Sequence, item: dict[str, np.ndarray]) -> GroundTruth:
    """The truth of a window sample's target frame, in the sample's frame (canonical or the dataset's)."""
    s = item.get("scale")
    scale = None if s is None else float(s)
    return frame_truth(seq, int(item["frame"]), item.get("rotation"), item.get("centre"), scale)


def scene_tilt_deg(seq: Sequence) -> float:
    """Angle (degrees) between the episode's support normal and the world's up axis."""
    r = np.asarray(seq.scene.rotation, np.float64)
    return float(np.degrees(np.arccos(np.clip(r[2, 2], -1.0, 1.0))))


def summarise(rows: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    by_action = {
        name: scores([r for r in rows if r["action"] == name]) for name in sorted({r["action"] for r in rows})
    }
    return {
        **scores(rows),
        # Windows of one episode are strongly correlated: intervals resample whole episodes.
        "tsr_ci95": episode_interval(rows, lambda rs: scores(rs)["tsr"]),
        "cd_mm_mean_ci95": episode_interval(rows, lambda rs: scores(rs)["cd_mm_mean"]),
        "episodes": len({r["sequence"] for r in rows}),
        "empty_meshes": int(np.sum(~np.isfinite([r["cd_mm"] for r in rows]))),
        "gt_genus2_frames": int(sum(r["gt_genus"] == 2 for r in rows)),
        "seconds": round(seconds, 1),
        # TSR and CD per action label of the evaluated frame (where the failures are).
        "by_action": {a: {k: v[k] for k in ("frames", "tsr", "cd_mm_mean")} for a, v in by_action.items()},
    }


def by_episode(rows: list[dict[str, Any]]) -> dict[Any, list[dict[str, Any]]]:
    """Per-window rows grouped by their episode (``row["sequence"]``), in order of first appearance."""
    groups: dict[Any, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["sequence"], []).append(r)
    return groups


def episode_interval(
    rows: list[dict[str, Any]],
    stat: Callable[[list[dict[str, Any]]], float],
    level: float = 0.95,
    draws: int = 2000,
    seed: int = 0,
) -> list[float]:
    """[low, high] percentile-bootstrap interval of ``stat`` over per-window rows, resampling whole
    episodes (``row["sequence"]``) with replacement: the windows of one episode share its band, pose
    and camera, so treating them as independent would make the interval too narrow. Seeded, so a
    summary is reproducible; ``[nan, nan]`` without rows."""
    episodes = list(by_episode(rows).values())
    if not episodes:
        return [float("nan"), float("nan")]
    rng = np.random.default_rng(seed)
    values = np.array(
        [
            stat([r for k in rng.integers(len(episodes), size=len(episodes)) for r in episodes[k]])
            for _ in range(draws)
        ]
    )
    values = values[np.isfinite(values)]
    if not len(values):
        return [float("nan"), float("nan")]
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return [round(float(lo), 4), round(float(hi), 4)]


def scores(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """TSR, Chamfer (over the non-empty meshes) and F-score of a set of per-frame rows."""
    cd = np.array([r["cd_mm"] for r in rows])
    finite = cd[np.isfinite(cd)]
    return {
        "frames": len(rows),
        "tsr": float(np.mean([r["genus_match"] for r in rows])),
        "cd_mm_mean": float(finite.mean()) if len(finite) else float("inf"),
        "cd_mm_std": float(finite.std()) if len(finite) else float("nan"),
        "cd_mm_median": float(np.median(finite)) if len(finite) else float("inf"),
        "fscore_5mm": float(np.mean([r["fscore"] for r in rows])),
    }
