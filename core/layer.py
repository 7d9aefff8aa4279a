"""Whether a point cloud samples a surface (a thin layer) or fills a volume.

A depth camera or the paper's masking sees a band as points on its surface: around any point, its
neighbours lie close to a plane. A cloud that fills a volume (a blob of points, a box) does not, and a
network asked for a surface will still return one through it, so the residual alone cannot tell (the
refinement and the test-time views can pass a surface through a few hundred points of a blob). The
measure is the surface variation of Pauly, Gross and Kobbelt (2002): for each point's k nearest
neighbours, the smallest eigenvalue of their covariance over the sum of the three. It is 0 on a plane,
1/3 for neighbours spread evenly in every direction, and independent of position, rotation and scale.
The cloud's value is the median over its points, so a few strays do not move it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

NEIGHBOURS = 32
"""k of the neighbourhoods: wide enough that a layer's noise is thin beside them at a few hundred points."""


def surface_variation(points: np.ndarray, k: int = NEIGHBOURS) -> float:
    """Median over the distinct points of ``points`` (M, 3) of their k-neighbourhood's surface variation,
    in [0, 1/3]: near 0 for a sampled surface, about 0.2 or more for a volume. Repeated points count once
    (a frame brought up to a fixed count repeats some); fewer than 4 distinct points give 0 (no volume
    can be told from them)."""
    x = np.unique(np.asarray(points, np.float64).reshape(-1, 3), axis=0)
    if len(x) < 4:
        return 0.0
    k = min(int(k), len(x))
    _, idx = cKDTree(x).query(x, k=k)
    nb = x[idx] - x[idx].mean(axis=1, keepdims=True)  # (M, k, 3)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    ev = np.linalg.eigvalsh(cov)  # ascending
    total = ev.sum(axis=1)
    var = np.divide(ev[:, 0], total, out=np.zeros(len(x)), where=total > 0)
    return float(np.median(np.clip(var, 0.0, None)))
