"""Bringing a point cloud to the fixed point count a network was trained on (one implementation,
used by the training windows and by the inference engine)."""

from __future__ import annotations

import numpy as np


def fixed_count(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` rows of ``points`` (M, C): a uniform subset if M >= n, else all rows plus random
    repeats. Raises ValueError on an empty cloud."""
    m = len(points)
    if m == 0:
        raise ValueError("cannot resample an empty point cloud")
    if m >= n:
        idx = rng.choice(m, size=n, replace=False)
    else:
        idx = np.concatenate([np.arange(m), rng.choice(m, size=n - m, replace=True)])
    return points[np.sort(idx)]
