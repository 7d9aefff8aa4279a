"""The one world <-> model similarity transform and the model domain grid.

World coordinates are meters in the table frame (z up, table at z = 0). Model coordinates are
``x_model = (x_world - center) / scale``. The transform is fixed for a dataset and a trained model
(never per frame: the centroid of a partial cloud is biased by occlusion) and travels in the exported
manifest. With ``scale = 0.15`` m the paper's mask radii (0.15-0.25 model units = 2.25-3.75 cm)
remove patches comparable to the band's 2.5 cm tube radius.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from parco.core.metrics import principal_size


@dataclass(frozen=True)
class ModelFrame:
    """World (meters) <-> model units, and the cubic model domain [-half_extent, half_extent]^3."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.12)
    """World point (m) mapped to the model origin."""
    scale: float = 0.15
    """Meters per model unit."""
    half_extent: float = 1.6
    """Half side of the cubic model domain, in model units (1.6 units = 0.24 m)."""

    def to_model(self, points_world: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
        """(..., 3) meters -> model units; ``center`` overrides the frame's centre (per session)."""
        c = np.asarray(self.center if center is None else center, dtype=np.float64)
        return ((np.asarray(points_world, dtype=np.float64) - c) / self.scale).astype(np.float32)

    def to_world(self, points_model: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
        """(..., 3) model units -> meters."""
        c = np.asarray(self.center if center is None else center, dtype=np.float64)
        return (np.asarray(points_model, dtype=np.float64) * self.scale + c).astype(np.float32)

    def voxel_size(self, resolution: int) -> float:
        """Grid spacing in model units of a ``resolution``^3 lattice spanning the domain (ends included)."""
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution}")
        return 2.0 * self.half_extent / (resolution - 1)

    def grid_axis(self, resolution: int) -> np.ndarray:
        """The lattice coordinates along one axis, model units: ``resolution`` values in [-h, h]."""
        return np.linspace(-self.half_extent, self.half_extent, resolution, dtype=np.float64)

    @property
    def origin(self) -> np.ndarray:
        """Model coordinates of the grid's first corner."""
        return np.full(3, -self.half_extent, dtype=np.float64)

    def contains(self, points_model: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of model-space points inside the domain shrunk by ``margin``."""
        return np.all(np.abs(points_model) <= self.half_extent - margin, axis=-1)

    @property
    def world_half_extent(self) -> float:
        """Half side of the domain in meters."""
        return self.half_extent * self.scale

    def world_bounds(self, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners of the domain in meters, around the frame's or the given ``center``."""
        c = np.asarray(self.center if center is None else center, dtype=np.float64)
        return c - self.world_half_extent, c + self.world_half_extent

    def world_voxel_size(self, resolution: int) -> float:
        """Grid spacing of a ``resolution``^3 lattice in meters."""
        return self.voxel_size(resolution) * self.scale

    def to_dict(self) -> dict:
        return {"center": list(self.center), "scale": self.scale, "half_extent": self.half_extent}

    @classmethod
    def from_dict(cls, d: dict) -> ModelFrame:
        return cls(
            center=tuple(float(v) for v in d["center"]),
            scale=float(d["scale"]),
            half_extent=float(d["half_extent"]),
        )


DEFAULT_FRAME = ModelFrame()

ANCHORS = ("fixed", "observed_median")
"""How a window's model frame is placed: at the frame's fixed ``center`` (format v1 models), or at
``observation_anchor`` of the window's newest observation (the canonical frame of v2 models)."""


def observation_anchor(points: np.ndarray) -> np.ndarray:
    """The canonical frame's origin for a cloud (M, 3): its coordinate-wise median, float64.

    The one implementation used by training windows and by the engine. The median commutes with
    translation and scaling (so it is the same function in meters and in model units) and ignores
    up to half of the points being strays; it is biased towards the visible side of the band, the
    same way in training and serving, and the network learns that offset.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(p):
        raise ValueError("cannot anchor an empty cloud")
    return np.median(p, axis=0)


SCALE_BOUNDS = (0.7, 1.5)
"""The range ``observation_scale`` keeps s in: a cloud's size is a noisy estimate of its band's (its
log differs from the true surface's by a standard deviation of 0.09-0.13 on the camera windows of
``data/select`` and ``data/select_shifted``), so no window is shown at a size far from the one sent."""


NO_DEAD_ZONE = (1.0, 1.0)
"""``observation_scale``'s default dead zone: none, every window is brought to the reference."""


def observation_scale(
    points: np.ndarray,
    reference: float,
    bounds: tuple[float, float] = SCALE_BOUNDS,
    dead_zone: tuple[float, float] = NO_DEAD_ZONE,
    power: float = 1.0,
) -> float:
    """The canonical frame's scale s for a window whose newest cloud is ``points`` (M, 3), model units:
    the window is shown to the network divided by s, and its surface served as f(x) = s g(x / s).

    With r the cloud's in-plane size (``core.metrics.principal_size`` of its distinct points) over
    ``reference``, s is 1 while r is within ``dead_zone`` (low, high; the sizes a window is shown as
    sent), r / high above it and r / low below it (so a window is brought to the zone's nearer edge),
    then kept within ``bounds``; 1 when ``reference`` is 0 (a model without a scale frame) or the cloud
    has too few points to measure. Without a dead zone ((1, 1), the default) s is r, kept within bounds.
    ``power`` p in (0, 1] shrinks the measure towards the reference first (r -> r ** p; 1, the default:
    the full frame): a partial frame for measures noisier than the sizes they measure, its window shown
    at a size whose log is log(band) - p log(measure) (``bench/size_measures.py`` measures that spread).
    The one implementation used by training windows and by the engine. ``reference`` is in the units of
    ``points`` (model units in both callers); s is a ratio of sizes, so it is independent of the
    window's translation and rotation.
    """
    if reference <= 0:
        return 1.0
    size = principal_size(np.unique(np.asarray(points, np.float64).reshape(-1, 3), axis=0))
    if not np.isfinite(size) or size <= 0:
        return 1.0
    r = (size / reference) ** power
    z_lo, z_hi = dead_zone
    s = r / z_hi if r > z_hi else r / z_lo if r < z_lo else 1.0
    lo, hi = bounds
    return float(np.clip(s, lo, hi))


__all__ = [
    "ANCHORS",
    "DEFAULT_FRAME",
    "NO_DEAD_ZONE",
    "SCALE_BOUNDS",
    "ModelFrame",
    "asdict",
    "observation_anchor",
    "observation_scale",
]
