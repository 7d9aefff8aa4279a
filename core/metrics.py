"""Point-set distances between a reconstruction and its ground truth: Chamfer distance and F-score.

The one definition used by training evaluation, the benchmarks and the paper's tables. Units are those
of the inputs (model units or meters); callers convert to mm for reporting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def _points(p: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(p, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    if len(x) == 0:
        raise ValueError(f"{name} is empty: a distance to an empty point set is undefined")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains non-finite coordinates")
    return x


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance from each point of ``a`` to its nearest neighbour in ``b``."""
    a, b = _points(a, "a"), _points(b, "b")
    d, _ = cKDTree(b).query(a, k=1, workers=-1)
    return d


@dataclass(frozen=True)
class ChamferParts:
    """Chamfer distance with the per-point terms it averages."""

    d_ab: np.ndarray
    """(N,) distance from each point of a to the nearest point of b."""
    d_ba: np.ndarray
    """(M,) distance from each point of b to the nearest point of a."""
    cd: float
    """0.5 * (mean(d_ab) + mean(d_ba))."""


def chamfer_distance(a: np.ndarray, b: np.ndarray, return_parts: bool = False) -> float | ChamferParts:
    """Symmetric Chamfer distance between point sets a (N, 3) and b (M, 3).

    Defined as ``0.5 * (mean_{x in a} min_{y in b} |x - y| + mean_{y in b} min_{x in a} |x - y|)``:
    Euclidean (not squared) distances, each direction averaged over its own set, then the two averaged.
    With ``return_parts`` returns a ``ChamferParts`` holding the per-point distances as well.
    """
    d_ab = nearest_distances(a, b)
    d_ba = nearest_distances(b, a)
    cd = 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))
    return ChamferParts(d_ab=d_ab, d_ba=d_ba, cd=cd) if return_parts else cd


@dataclass(frozen=True)
class FScore:
    """F-score at one distance threshold with its two halves."""

    precision: float
    """Share of a (the reconstruction) within the threshold of b."""
    recall: float
    """Share of b (the ground truth) within the threshold of a."""
    f: float
    """Harmonic mean of precision and recall (0 when both are 0)."""


def fscore(a: np.ndarray, b: np.ndarray, threshold: float, return_parts: bool = False) -> float | FScore:
    """F-score of reconstruction a against ground truth b; distances ``<= threshold`` count as hits."""
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    precision = float(np.mean(nearest_distances(a, b) <= threshold))
    recall = float(np.mean(nearest_distances(b, a) <= threshold))
    denom = precision + recall
    f = 2.0 * precision * recall / denom if denom > 0 else 0.0
    return FScore(precision=precision, recall=recall, f=f) if return_parts else f


def principal_size(points: np.ndarray) -> float:
    """A point set's in-plane size: the geometric mean of the standard deviations of its points along
    their two principal axes (units of the input; NaN below 4 points), whatever its pose. For a band's
    surface it grows with the band's size and hardly with stretching, which lengthens one axis and
    shortens the other: on the true surfaces of ``data/select``, per unit of band scale, 0.055 for the
    elongated bands against 0.056-0.057 for bent and settled ones (the principal axis alone: 0.070
    against 0.058); a twist folds the band and lowers it (0.050)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 4:
        return float("nan")
    ev = np.maximum(np.linalg.eigvalsh(np.cov(p.T)), 0.0)  # ascending
    return float(np.sqrt(np.sqrt(ev[-1] * ev[-2])))
