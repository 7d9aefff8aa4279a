"""The physical band: a rubber O-ring, 10 cm inner diameter, 5 cm cross-section diameter."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from parco.core.frames import DEFAULT_FRAME, ModelFrame
from parco.core.tube import Tube


@dataclass(frozen=True)
class BandSpec:
    """Rest geometry of the O-ring, meters."""

    centerline_radius: float = 0.075
    """Rest radius of the ring's centerline (inner diameter 10 cm + tube radius)."""
    tube_radius: float = 0.025
    """Rest radius of the circular cross-section."""
    n_nodes: int = 48
    """Nodes of the closed discrete rod."""

    @property
    def rest_length(self) -> float:
        """Rest length of the closed centerline (m)."""
        return 2.0 * np.pi * self.centerline_radius

    @property
    def rest_edge(self) -> float:
        """Rest length of one rod edge: chord of the rest circle between neighbouring nodes (m)."""
        return 2.0 * self.centerline_radius * np.sin(np.pi / self.n_nodes)

    def rest_nodes(self, center=(0.0, 0.0, 0.025)) -> np.ndarray:
        """(N, 3) nodes of the rest ring, lying flat (in the xy plane) around ``center``."""
        phi = 2.0 * np.pi * np.arange(self.n_nodes) / self.n_nodes
        ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1) * self.centerline_radius
        return ring + np.asarray(center, dtype=np.float64)


def thinned_radius(stretch: np.ndarray, r0: float) -> np.ndarray:
    """Incompressible thinning: a tube stretched by ``stretch`` keeps its volume, r = r0 / sqrt(stretch)."""
    return r0 / np.sqrt(np.maximum(stretch, 1e-6))


DEFAULT_BAND = BandSpec()


def rest_tube(frame: ModelFrame = DEFAULT_FRAME, band: BandSpec = DEFAULT_BAND) -> Tube:
    """The band at rest, lying flat on the table, as an exact tube in ``frame``'s model units (for
    the defaults: centerline radius 0.5, tube radius 0.167, centred 0.633 below the model origin).
    ``rest_tube().sample_surface(n, rng)`` draws area-uniform points of it with their normals."""
    nodes = band.rest_nodes()
    tube = Tube.from_nodes(nodes, np.full(len(nodes), band.tube_radius))
    return tube.transformed(frame.scale, np.asarray(frame.center))
