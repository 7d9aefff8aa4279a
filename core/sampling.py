"""Bringing a point cloud to the fixed point count a network was trained on (one implementation,
used by the training windows and by the inference engine)."""

from __future__ import annotations

import numpy as np


def fixed_count(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` rows of ``points`` (M, C): a uniform subset if M >= n, else all rows plus random
    repeats. Raises ValueError on an empty cloud."""
    return split_count(points, n, rng)[0]


def split_count(points: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``fixed_count``'s ``n`` rows (the same draw from the same ``rng``) and the rows it left out, in
    their order (none when M <= n)."""
    m = len(points)
    if m == 0:
        raise ValueError("cannot resample an empty point cloud")
    if m >= n:
        idx = rng.choice(m, size=n, replace=False)
    else:
        idx = np.concatenate([np.arange(m), rng.choice(m, size=n - m, replace=True)])
    kept = np.zeros(m, bool)
    kept[idx] = True
    return points[np.sort(idx)], points[~kept]
