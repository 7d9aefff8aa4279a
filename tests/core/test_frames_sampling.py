import numpy as np
import pytest

from parco.core.frames import DEFAULT_FRAME, ModelFrame
from parco.core.sampling import cap, cap_index, fixed_count


def test_model_frame_round_trip_and_domain():
    f = DEFAULT_FRAME
    p = np.random.default_rng(0).uniform(-0.2, 0.3, size=(100, 3))
    np.testing.assert_allclose(f.to_world(f.to_model(p)), p, atol=1e-6)
    assert f.scale * f.half_extent == pytest.approx(0.24)
    assert f.voxel_size(129) == pytest.approx(3.2 / 128)
    assert f.grid_axis(5)[0] == -f.half_extent and f.grid_axis(5)[-1] == f.half_extent
    assert ModelFrame.from_dict(f.to_dict()) == f
    np.testing.assert_allclose(f.to_model(p, center=np.zeros(3)), p / 0.15, rtol=1e-6)


def test_fixed_count_subsets_and_repeats():
    rng = np.random.default_rng(0)
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    few = fixed_count(pts, 4, rng)
    assert few.shape == (4, 3) and len({tuple(r) for r in few}) == 4
    many = fixed_count(pts, 25, rng)
    assert many.shape == (25, 3) and {tuple(r) for r in many} == {tuple(r) for r in pts}
    with pytest.raises(ValueError, match="empty"):
        fixed_count(pts[:0], 4, rng)


def test_cap_keeps_a_uniform_ordered_subset_of_a_larger_cloud_and_a_smaller_one_whole():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert cap(pts, 10, rng) is pts and cap(pts, 50, rng) is pts
    assert rng.bit_generator.state == state  # nothing drawn for a cloud within the cap
    sub = cap(pts, 4, rng)
    assert sub.shape == (4, 3)
    idx = sub[:, 0].astype(int) // 3
    assert np.all(np.diff(idx) > 0)  # distinct rows, in their stored order
    # The same draw as the generator's idiom, so capped clouds are reproducible across versions.
    again = np.random.default_rng(0)
    np.testing.assert_array_equal(idx, np.sort(again.choice(10, size=4, replace=False)))
    np.testing.assert_array_equal(cap_index(10, 4, np.random.default_rng(0)), idx)
    np.testing.assert_array_equal(cap_index(3, 4, rng), [0, 1, 2])
    # Every row is as likely to be kept.
    counts = np.bincount(np.concatenate([cap_index(10, 3, rng) for _ in range(3000)]), minlength=10)
    assert counts.min() > 0.8 * 900 and counts.max() < 1.2 * 900
