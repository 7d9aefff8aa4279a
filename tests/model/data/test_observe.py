import numpy as np
from parco.core.frames import DEFAULT_FRAME
from parco.core.tube import Tube
from parco.model.data.band import DEFAULT_BAND as BAND
from parco.model.data.observe import MaskingConfig, mask_augment


def complete_cloud(n=8192, seed=0):
    tube = Tube.from_nodes(BAND.rest_nodes(), np.full(BAND.n_nodes, BAND.tube_radius))
    pts, nrm = tube.sample_surface(n, np.random.default_rng(seed))
    return DEFAULT_FRAME.to_model(pts), nrm


def test_masking_follows_the_paper():
    pts, nrm = complete_cloud()
    cfg = MaskingConfig(max_points=100000)
    rng = np.random.default_rng(1)
    ks, radii, vis_share = [], [], []
    dirs = []
    for _ in range(300):
        view = mask_augment(pts, nrm, rng, cfg)
        # Everything kept faces the sensor and lies outside every mask.
        idx = np.flatnonzero(
            np.isin(pts.view([("", pts.dtype)] * 3), view.points.view([("", pts.dtype)] * 3))
        )
        assert np.all(nrm[idx] @ view.view_dir < 0)
        d = np.linalg.norm(view.points[:, None] - view.centers[None], axis=-1)
        assert np.all(d > view.radii)
        ks.append(len(view.radii))
        radii.extend(view.radii)
        vis_share.append(view.n_visible / len(pts))
        dirs.append(view.view_dir)
    ks, radii, dirs = np.array(ks), np.array(radii), np.array(dirs)
    assert set(ks) == {2, 3, 4, 5, 6}
    assert abs(ks.mean() - 4.0) < 0.25
    assert radii.min() >= 0.15 and radii.max() <= 0.25 and abs(radii.mean() - 0.2) < 0.005
    # Half the normals face any direction: about half the surface is visible before masking.
    assert abs(np.mean(vis_share) - 0.5) < 0.03
    # Directions are uniform on the sphere: mean ~ 0, second moment ~ I/3.
    assert np.abs(dirs.mean(axis=0)).max() < 0.12
    np.testing.assert_allclose(dirs.T @ dirs / len(dirs), np.eye(3) / 3, atol=0.06)


def test_masking_subsamples_to_the_maximum():
    pts, nrm = complete_cloud()
    view = mask_augment(pts, nrm, np.random.default_rng(2), MaskingConfig(max_points=256))
    assert view.points.shape == (256, 3)
    assert view.points.dtype == np.float32


def test_masking_is_deterministic_given_the_rng():
    pts, nrm = complete_cloud()
    a = mask_augment(pts, nrm, np.random.default_rng(3)).points
    b = mask_augment(pts, nrm, np.random.default_rng(3)).points
    np.testing.assert_array_equal(a, b)
