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


def cap_index(m: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``n`` of ``m`` rows, ascending: a uniform subset where m > n (one draw from
    ``rng``), else all of them (no draw)."""
    if m <= n:
        return np.arange(m)
    return np.sort(rng.choice(m, size=n, replace=False))


def cap(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``n`` rows of ``points``, in their order: a uniform subset (``cap_index``) of a larger
    cloud, ``points`` itself otherwise. A sensor's point cap, a thinned view."""
    return points if len(points) <= n else points[cap_index(len(points), n, rng)]
