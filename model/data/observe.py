"""The paper's masked augmentation: partial observations synthesised from a complete cloud.

Exactly as in the paper's experimental setup: a view direction v ~ U(S^2); points whose normal
satisfies n . v < 0 are visible (they face a sensor looking along v); then K ~ U{2, ..., 6}
spherical masks with centres drawn uniformly from the visible points and radii ~ U[0.15, 0.25]
model units remove robot-like occlusions; the rest is subsampled to a fixed maximum count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parco.core.sampling import cap


@dataclass(frozen=True)
class MaskingConfig:
    """Parameters of the masked augmentation (paper values by default; model units)."""

    min_masks: int = 2
    """Smallest number of spherical masks K."""
    max_masks: int = 6
    """Largest number of spherical masks K (inclusive)."""
    min_radius: float = 0.15
    """Smallest mask radius, model units."""
    max_radius: float = 0.25
    """Largest mask radius, model units."""
    max_points: int = 2048
    """Visible points kept at most (uniform subsample)."""


@dataclass(frozen=True)
class MaskedView:
    """One augmented observation and how it was made (for tests and previews)."""

    points: np.ndarray
    view_dir: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    n_visible: int


def random_direction(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the unit sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def mask_augment(
    points: np.ndarray, normals: np.ndarray, rng: np.random.Generator, cfg: MaskingConfig = MaskingConfig()
) -> MaskedView:
    """Partial observation of a complete cloud ``points`` (N, 3) with unit ``normals`` (N, 3)."""
    v = random_direction(rng)
    visible = points[normals @ v < 0.0]
    k = int(rng.integers(cfg.min_masks, cfg.max_masks + 1))
    if len(visible) == 0:
        return MaskedView(visible, v, np.zeros((0, 3)), np.zeros(0), 0)
    centers = visible[rng.integers(0, len(visible), size=k)]
    radii = rng.uniform(cfg.min_radius, cfg.max_radius, size=k)
    d2 = np.sum((visible[:, None, :] - centers[None, :, :]) ** 2, axis=-1)  # (M, K)
    kept = visible[np.all(d2 > radii[None, :] ** 2, axis=1)]
    kept = cap(kept, cfg.max_points, rng)
    return MaskedView(kept.astype(np.float32), v, centers, radii, len(visible))
