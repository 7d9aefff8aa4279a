"""Surface variation: near 0 on sampled surfaces, about 0.2 on volumes, blind to pose and scale."""

from __future__ import annotations

import numpy as np
import pytest

from parco.core.layer import surface_variation


def torus_surface(n: int, rng: np.random.Generator, big=0.075, small=0.025, noise=0.0) -> np.ndarray:
    """Points on the band at rest (meters: 7.5 cm centreline, 2.5 cm tube), the side a camera above sees."""
    u, v = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, np.pi, n)  # v in [0, pi): the upper half
    r = big + small * np.cos(v)
    p = np.column_stack([r * np.cos(u), r * np.sin(u), small * np.sin(v)])
    return p + rng.normal(0.0, noise, p.shape)


def rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_surfaces_are_near_zero_and_volumes_are_not():
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-1, 1, (512, 2)), np.zeros(512)])
    assert surface_variation(plane) == pytest.approx(0.0, abs=1e-9)
    band = surface_variation(torus_surface(512, rng))  # the tube's curvature within a neighbourhood
    noisy_band = surface_variation(torus_surface(512, rng, noise=0.003))  # 3 mm of depth noise
    sparse_band = surface_variation(torus_surface(128, rng, noise=0.003))
    blob = surface_variation(rng.normal(0.0, 0.03, (512, 3)))
    box = surface_variation(rng.uniform(-0.1, 0.1, (512, 3)))
    assert band < 0.035 and band < noisy_band < 0.07 and sparse_band < 0.07
    assert blob > 0.18 and box > 0.15
    assert surface_variation(rng.normal(size=(512, 3))) <= 1 / 3


def test_it_ignores_position_rotation_scale_and_repeats():
    rng = np.random.default_rng(1)
    x = torus_surface(400, rng, noise=0.001)
    base = surface_variation(x)
    moved = (x @ rotation(rng).T) * 3.7 + np.array([1.0, -2.0, 0.5])
    assert surface_variation(moved) == pytest.approx(base, rel=1e-6)
    repeated = np.concatenate([x, x[rng.choice(len(x), 112)]])  # a frame brought up to a fixed count
    assert surface_variation(repeated) == pytest.approx(base, rel=1e-12)
    assert surface_variation(rng.permutation(x)) == pytest.approx(base, rel=1e-12)


def test_small_clouds():
    rng = np.random.default_rng(2)
    assert surface_variation(np.zeros((3, 3))) == 0.0  # fewer than 4 distinct points: nothing to tell
    assert surface_variation(np.repeat(rng.normal(size=(3, 3)), 5, axis=0)) == 0.0
    # fewer points than k: each neighbourhood is the whole cloud
    tetra = surface_variation(rng.normal(size=(10, 3)), k=32)
    assert 0.0 < tetra <= 1 / 3
    assert surface_variation(rng.normal(size=(10, 3)).astype(np.float32) * [1, 1, 0]) < 1e-6
