"""Test-time views: the same window seen by the network in several orientations, the best one served.

The served models learn rotation invariance from augmentation (``data.augment_rotate_any``: every
training window turned by a uniformly random rotation), so they are only nearly invariant: the same
window turned by another rotation gives another guess of the band's unseen side and, now and then,
another topology. A window's view ``v`` turns its prepared points (model units around the window's
anchor) by ``R_v`` before encoding; its field answers in the window's frame through that rotation
(``SDFField.rotation``). Each view is refined towards the newest frame as usual, and the engine serves
the view whose surface passes closest to the newest frame's points (lowest median residual; the first
view on a tie): the one that explains what was seen best, an estimate made from the observations
alone, as the residual is.

View 0 is the identity, so one view is exactly the single-view engine. The other rotations are a fixed,
seeded draw of uniformly random rotations: the same engine gives the same views, window after window
and replica after replica.
"""

from __future__ import annotations

import numpy as np

VIEW_SEED = 7
"""Seed of the views' rotations (a property of the engine, not of a request)."""

MAX_VIEWS = 8
"""Most views an engine may take (each view costs one encoding of the window and one refinement)."""


def view_rotations(n: int, seed: int = VIEW_SEED) -> np.ndarray:
    """(n, 3, 3) float64 rotations: the identity, then ``n - 1`` uniformly random ones (unit quaternions
    from a seeded normal draw), each orthonormal with determinant +1."""
    if not 1 <= int(n) <= MAX_VIEWS:
        raise ValueError(f"views must be between 1 and {MAX_VIEWS}, got {n}")
    q = np.random.default_rng(seed).normal(size=(int(n) - 1, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )
    return np.concatenate([np.eye(3)[None], r.reshape(-1, 3, 3)], axis=0)


def beyond_cube(y: np.ndarray, half_extent: float) -> tuple[np.ndarray, np.ndarray]:
    """How far points (Q, 3) lie beyond the cube [-h, h]^3: per coordinate (Q, 3) and as the Euclidean
    distance to the cube (Q,), both 0 inside."""
    excess = np.maximum(np.abs(y) - half_extent, 0.0)
    return excess, np.linalg.norm(excess, axis=1)


__all__ = ["MAX_VIEWS", "VIEW_SEED", "beyond_cube", "view_rotations"]
