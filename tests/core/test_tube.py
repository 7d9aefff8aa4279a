import numpy as np
import pytest

from parco.core.tube import Tube, round_cone_sdf
from parco.model.data.band import DEFAULT_BAND as BAND

R, r = BAND.centerline_radius, BAND.tube_radius


def torus_sdf(q):
    return np.sqrt((np.hypot(q[:, 0], q[:, 1]) - R) ** 2 + q[:, 2] ** 2) - r


@pytest.fixture(scope="module")
def rest():
    return Tube.from_nodes(BAND.rest_nodes(center=(0, 0, 0)), np.full(BAND.n_nodes, r))


def test_sdf_exact_on_rest_torus(rest):
    q = np.random.default_rng(0).uniform(-0.13, 0.13, size=(20000, 3))
    # The polyline of 192 chords deviates from the circle by R (1 - cos(pi/192)) ~ 1e-5 m.
    np.testing.assert_allclose(rest.sdf(q), torus_sdf(q), atol=2e-5)


def test_banded_sdf_is_a_lower_bound_with_exact_sign(rest):
    q = np.random.default_rng(1).uniform(-0.2, 0.2, size=(20000, 3))
    exact, banded = rest.sdf(q), rest.sdf(q, band=0.01)
    assert np.all(np.sign(exact) == np.sign(banded))
    assert np.all(banded <= exact + 1e-12)
    near = np.abs(exact) < 0.01
    np.testing.assert_array_equal(banded[near], exact[near])


def test_round_cone_matches_sphere_and_capsule():
    p = np.array([[0.0, 0.0, 3.0], [0.5, 2.0, 0.0], [0.0, -2.0, 0.0]])
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    d = round_cone_sdf(p, a, b, np.float64(1.0), np.float64(1.0))  # a capsule of radius 1
    np.testing.assert_allclose(d, [2.0, np.hypot(0.5, 1.0) - 1.0, 1.0])


def test_surface_samples_on_surface_with_outward_normals(rest):
    pts, nrm = rest.sample_surface(8192, np.random.default_rng(2))
    assert pts.shape == nrm.shape == (8192, 3)
    assert np.abs(torus_sdf(pts)).max() < 2e-5
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    # Stepping along the normal goes outside, against it inside: signs agree with the SDF.
    assert np.all(rest.sdf(pts + 0.002 * nrm) > 0) and np.all(rest.sdf(pts - 0.002 * nrm) < 0)


def test_surface_samples_are_area_uniform(rest):
    pts, _ = rest.sample_surface(40000, np.random.default_rng(3))
    # On a torus the area element is r (R + r cos(theta)) dtheta dphi: E[cos theta] = r / (2 R),
    # and the outer half (cos > 0) holds (pi R + 2 r) / (2 pi R) of the area.
    cos_t = (np.hypot(pts[:, 0], pts[:, 1]) - R) / r
    assert abs(cos_t.mean() - r / (2 * R)) < 0.01
    assert abs((cos_t > 0).mean() - (np.pi * R + 2 * r) / (2 * np.pi * R)) < 0.01
    # Uniform around the ring.
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    hist, _ = np.histogram(phi, bins=8, range=(-np.pi, np.pi))
    assert hist.min() > 0.9 * hist.mean()


def test_contact_buries_no_samples():
    # Two straight strands of a stretched loop pressed into each other: no sample lies inside.
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    nodes = np.stack([0.15 * np.cos(t), 0.022 * np.sin(t), np.zeros_like(t)], axis=1)
    tube = Tube.from_nodes(nodes, np.full(48, 0.025))
    pts, _nrm = tube.sample_surface(4000, np.random.default_rng(4))
    assert np.abs(tube.sdf(pts)).max() < 1e-4
    # Between the strands' axes the union's surface is at |z| = sqrt(r^2 - 0.022^2) ~ 0.012: nothing
    # of the two tubes' own (now buried) surfaces survives in the seam.
    seam = (np.abs(pts[:, 0]) < 0.1) & (np.abs(pts[:, 1]) < 0.02) & (np.abs(pts[:, 2]) < 0.011)
    assert not seam.any()
    assert ((np.abs(pts[:, 0]) < 0.1) & (np.abs(pts[:, 1]) < 0.02)).any()  # the seam's roof is sampled


def test_transformed_scales_distance(rest):
    q = np.random.default_rng(5).uniform(-0.13, 0.13, size=(1000, 3))
    scaled = rest.transformed(0.15, np.array([0.0, 0.0, 0.12]))
    np.testing.assert_allclose(scaled.sdf((q - [0, 0, 0.12]) / 0.15), rest.sdf(q) / 0.15, atol=1e-9)
