"""Ground-truth topology: genus 1 for the rest ring, 2 once a figure-8's crossing lobes touch."""

import numpy as np
import pytest
from parco.core.frames import DEFAULT_FRAME as FRAME
from parco.core.tube import Tube
from parco.model.data.band import DEFAULT_BAND as BAND
from parco.model.data.dataset import ground_truth_mesh


def figure_eight(separation: float, n: int = 96) -> np.ndarray:
    """A figure-8 (lemniscate of Gerono) whose two strands cross ``separation`` apart (centre to centre)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a = 0.15
    return np.stack([a * np.cos(t), a * np.sin(t) * np.cos(t), 0.12 + 0.5 * separation * np.sin(t)], axis=1)


def model_tube(nodes, r=BAND.tube_radius):
    return Tube.from_nodes(nodes, np.full(len(nodes), r)).transformed(FRAME.scale, np.asarray(FRAME.center))


@pytest.mark.parametrize("resolution", [64, 128])
def test_rest_ring_has_genus_one(resolution):
    mesh = ground_truth_mesh(model_tube(BAND.rest_nodes()), FRAME, resolution)
    t = mesh.topology
    assert (t.genus, t.components, t.watertight) == (1, 1, True)


@pytest.mark.parametrize("resolution", [64, 128])
def test_touching_figure_eight_has_genus_two(resolution):
    # Strands 4 cm apart with 2.5 cm radii overlap by 1 cm: the tube merges with itself.
    t = ground_truth_mesh(model_tube(figure_eight(0.04)), FRAME, resolution).topology
    assert (t.genus, t.components, t.watertight) == (2, 1, True)


def test_open_figure_eight_keeps_genus_one():
    # 7 cm apart: a 2 cm gap at the crossing, the same ring twisted.
    t = ground_truth_mesh(model_tube(figure_eight(0.07)), FRAME, 128).topology
    assert (t.genus, t.components) == (1, 1)


def test_ground_truth_mesh_lies_on_the_exact_surface():
    tube = model_tube(BAND.rest_nodes())
    mesh = ground_truth_mesh(tube, FRAME, 128)
    # Marching cubes interpolates linearly between lattice points: error well under a voxel.
    assert np.abs(tube.sdf(mesh.vertices)).max() < 0.1 * FRAME.voxel_size(128)
