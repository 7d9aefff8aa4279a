"""Test-time rescaling: a band larger than the trained ones, shown to the network at a trained size.

The served network reconstructs a band outside the sizes it was trained on (band scale 0.8-1.2) as one
nearer their size. Serving the window scaled by 1/s (a band s times smaller) and the surface scaled
back by s is exact for a signed distance (``ScaledField``: f(x) = s g(x / s)), so a large band can be
shown to the network at a size it knows.

The engine serves every window as sent first, then measures the served surface's size at
``resolution``: its in-plane size (``core.metrics.principal_size``, the geometric mean of the
standard deviations along its two principal axes, which stretching hardly moves) over the bundle's
``band_size_m`` (the mean of that size over its training distribution's true surfaces). When the
ratio leaves ``outside``, the window is served again at the matching scale of ``by`` and that field is
served instead (``Engine.served_field``; ``Residual.scale``, ``Residual.size_ratio``).

It is off by default. The gate ``outside=(0, 1.125)`` (larger bands only) was chosen on the camera
windows of ``data/select`` (the training distribution) and ``data/select_shifted`` (bands 0.7-0.8x and
1.2-1.3x, tilts 45-75 degrees), 144 each: the lowest threshold of 1.1-1.3 at which neither set lost TSR
or CD (``python -m parco.bench.rescale_gate``). Scored on the test suites afterwards, it took the
shifted suite's camera views from TSR 0.841 to 0.855 and CD 9.64 to 8.15 mm (beyond the episodes'
luck), but cost the in-distribution suite's CD 4.92 -> 5.55 mm (beyond it too): 0.58 mm of the 0.64
is three episodes of bands 1.12-1.17x with thin tubes (tube scale 0.81-0.84), whose surfaces were
1-8 mm worse shown 1.25 times smaller. So it is a setting for cells that see bands larger than the
trained ones (``PARCO_RESCALE_OUTSIDE='[0, 1.125]'``), not the default. An earlier gate on the principal axis
alone rescaled stretched bands of the trained sizes too and cost ``data/select`` TSR 0.826 -> 0.785;
showing small bands larger (s = 0.8) did not help them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RescaleConfig:
    """When a window is served rescaled, and by how much."""

    outside: tuple[float, float] = (0.0, 0.0)
    """(low, high): a served surface whose size over the bundle's ``band_size_m`` is below low or above
    high is served again rescaled; (0, 0): never, the default. ``(0, 1.125)`` rescales larger bands only:
    chosen on ``data/select`` and ``data/select_shifted``, it cost the in-distribution suite CD (the
    module's docstring)."""
    by: tuple[float, float] = (0.8, 1.25)
    """The scale s for a surface below ``outside``'s low (s < 1: the band shown larger) and above its
    high (s > 1: shown smaller)."""
    resolution: int = 48
    """Resolution of the mesh whose size is measured."""

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.outside)
        if not (lo == hi == 0.0 or 0.0 <= lo < 1.0 < hi):
            raise ValueError(f"outside must be (0, 0) or 0 <= low < 1 < high, got {self.outside}")
        down, up = (float(v) for v in self.by)
        if not 0.0 < down < 1.0 < up:
            raise ValueError(f"by must be 0 < s_low < 1 < s_high, got {self.by}")

    @property
    def enabled(self) -> bool:
        return float(self.outside[1]) > 0.0

    def scale_for(self, ratio: float) -> float:
        """The scale a served surface of ``ratio`` (its size over the trained mean) is served at: 1 within
        ``outside`` (or NaN: no surface to measure)."""
        if not self.enabled or not np.isfinite(ratio):
            return 1.0
        if ratio > self.outside[1]:
            return float(self.by[1])
        if ratio < self.outside[0]:
            return float(self.by[0])
        return 1.0


def scaled_points(points: np.ndarray | None, scale: float, half_extent: float) -> np.ndarray | None:
    """Model-unit points (around the window's anchor) as the window scaled by 1/``scale`` shows them,
    the ones that leave the domain dropped (None stays None)."""
    if points is None:
        return None
    y = np.asarray(points, np.float32) / np.float32(scale)
    return np.ascontiguousarray(y[np.all(np.abs(y) <= half_extent, axis=1)])


__all__ = ["RescaleConfig", "scaled_points"]
