import numpy as np
import pytest

from parco.core.metrics import ChamferParts, FScore, chamfer_distance, fscore


def lattice(n=5, spacing=1.0):
    g = np.arange(n, dtype=np.float64) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def test_identical_sets_are_at_zero():
    a = np.random.default_rng(0).normal(size=(500, 3))
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a, a[::-1].copy()) == 0.0  # order does not matter
    assert fscore(a, a, threshold=1e-6) == 1.0


def test_two_single_points():
    assert chamfer_distance([[0.0, 0.0, 0.0]], [[3.0, 4.0, 0.0]]) == pytest.approx(5.0)


def test_grid_against_shifted_grid():
    a = lattice()
    # Shifted by 0.3 < half the spacing: every point's nearest neighbour is its own shifted copy.
    assert chamfer_distance(a, a + np.array([0.3, 0.0, 0.0])) == pytest.approx(0.3)
    assert chamfer_distance(a, a + np.array([0.0, 0.2, 0.2])) == pytest.approx(np.hypot(0.2, 0.2))


def test_each_direction_is_averaged_over_its_own_set():
    a = np.zeros((1, 3))
    b = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    parts = chamfer_distance(a, b, return_parts=True)
    assert isinstance(parts, ChamferParts)
    np.testing.assert_allclose(parts.d_ab, [0.0])
    np.testing.assert_allclose(parts.d_ba, [0.0, 10.0])
    # 0.5 * (mean over a: 0 + mean over b: 5), not the pooled mean 10/3 nor a sum.
    assert parts.cd == pytest.approx(2.5)
    assert chamfer_distance(a, b) == pytest.approx(2.5)
    assert chamfer_distance(b, a) == pytest.approx(2.5)


def test_chamfer_is_euclidean_not_squared():
    a = lattice(3, spacing=10.0)
    assert chamfer_distance(a, a + np.array([0.0, 0.0, 2.0])) == pytest.approx(2.0)


def test_fscore_on_a_subset():
    x = np.arange(10, dtype=np.float64) * 10.0
    a = np.stack([x, np.zeros(10), np.zeros(10)], axis=1)
    b = a[:6]
    parts = fscore(a, b, threshold=0.5, return_parts=True)
    assert isinstance(parts, FScore)
    assert parts.precision == pytest.approx(0.6)  # 6 of the 10 points of a lie on b
    assert parts.recall == pytest.approx(1.0)
    assert parts.f == pytest.approx(2 * 0.6 / 1.6)
    assert fscore(b, a, threshold=0.5) == pytest.approx(0.75)


def test_fscore_threshold_is_inclusive_and_zero_when_nothing_matches():
    a = np.zeros((1, 3))
    b = np.array([[0.5, 0.0, 0.0]])
    assert fscore(a, b, threshold=0.5) == 1.0
    assert fscore(a, b, threshold=0.25) == 0.0


def test_empty_and_malformed_inputs_raise():
    a = np.zeros((3, 3))
    with pytest.raises(ValueError, match="empty"):
        chamfer_distance(a, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="empty"):
        fscore(np.zeros((0, 3)), a, threshold=0.1)
    with pytest.raises(ValueError):
        chamfer_distance(np.zeros((3, 2)), a)
    with pytest.raises(ValueError):
        fscore(a, a, threshold=0.0)
    with pytest.raises(ValueError):
        chamfer_distance(np.array([[np.nan, 0.0, 0.0]]), a)
