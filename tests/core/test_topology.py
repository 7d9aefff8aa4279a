import numpy as np
import pytest
import trimesh

from parco.core.frames import ModelFrame
from parco.core.meshing import dense_grid, extract_mesh
from parco.core.topology import (
    components,
    euler_characteristic,
    genus,
    is_watertight,
    merge_duplicate_vertices,
    topology_facts,
)

FRAME = ModelFrame()


def sphere(c=(0.0, 0.0, 0.0), radius=0.5):
    return lambda p: np.linalg.norm(p - np.asarray(c), axis=1) - radius


def torus(c=(0.0, 0.0, 0.0), big=0.5, small=0.15):
    c = np.asarray(c)

    def f(p):
        q = p - c
        return np.sqrt((np.hypot(q[:, 0], q[:, 1]) - big) ** 2 + q[:, 2] ** 2) - small

    return f


def union(*fs):
    return lambda p: np.min([f(p) for f in fs], axis=0)


def mc(sdf, resolution=64):
    m = extract_mesh(dense_grid(sdf, FRAME, resolution), FRAME)
    return m.vertices, m.faces


@pytest.mark.parametrize(
    "sdf, expected_genus, expected_components",
    [
        (sphere(), 0, 1),
        (torus(), 1, 1),
        # Two rings 0.1 apart whose tubes (r = 0.12) fuse: one junction, a double torus.
        (union(torus((-0.45, 0, 0), 0.4, 0.12), torus((0.45, 0, 0), 0.4, 0.12)), 2, 1),
        # Two rings whose centrelines cross twice: a thickened graph of cycle rank 3.
        (union(torus((-0.25, 0, 0), 0.5, 0.1), torus((0.25, 0, 0), 0.5, 0.1)), 3, 1),
        (union(sphere((-0.8, 0, 0), 0.4), sphere((0.8, 0, 0), 0.4)), 0, 2),
        (union(torus((-0.8, 0, 0), 0.5, 0.12), torus((0.8, 0, 0.5), 0.5, 0.12)), 2, 2),
    ],
)
def test_genus_and_components_of_marching_cubes_meshes(sdf, expected_genus, expected_components):
    v, f = mc(sdf)
    facts = topology_facts(v, f)
    assert facts.genus == expected_genus
    assert facts.components == expected_components
    assert facts.watertight
    assert facts.euler == 2 * expected_components - 2 * expected_genus
    assert genus(v, f) == expected_genus and components(f) == expected_components
    assert facts.n_vertices == len(v) and facts.n_faces == len(f)


def test_trimesh_primitives():
    ico = trimesh.creation.icosphere(subdivisions=2)
    assert (genus(ico.vertices, ico.faces), components(ico.faces), is_watertight(ico.faces)) == (0, 1, True)
    assert euler_characteristic(ico.vertices, ico.faces) == 2
    tor = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    v, f = merge_duplicate_vertices(tor.vertices, tor.faces, tol=1e-6)
    assert (genus(v, f), components(f), is_watertight(f)) == (1, 1, True)
    box = trimesh.creation.box()
    assert topology_facts(box.vertices, box.faces).genus == 0


def test_boundaries_break_watertightness_but_not_genus():
    tor = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    v, f = merge_duplicate_vertices(tor.vertices, tor.faces, tol=1e-6)
    holed = f[1:]  # one triangle removed: one boundary loop
    assert not is_watertight(holed)
    assert genus(v, holed) == 1
    assert euler_characteristic(v, holed) == -1
    tri = np.array([[0, 1, 2]])
    facts = topology_facts(np.eye(3), tri)
    assert (facts.genus, facts.components, facts.watertight, facts.euler) == (0, 1, False, 1)


def test_unreferenced_vertices_do_not_count():
    ico = trimesh.creation.icosphere(subdivisions=1)
    v = np.concatenate([ico.vertices, np.ones((5, 3))])
    facts = topology_facts(v, ico.faces)
    assert (facts.euler, facts.genus, facts.components) == (2, 0, 1)
    assert facts.n_vertices == len(v)


def test_merge_duplicate_vertices_restores_a_triangle_soup():
    ico = trimesh.creation.icosphere(subdivisions=2)
    soup_v = ico.vertices[ico.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    assert components(soup_f) == len(ico.faces) and not is_watertight(soup_f)
    v, f = merge_duplicate_vertices(soup_v, soup_f, tol=1e-9)
    assert len(v) == len(ico.vertices) and len(f) == len(ico.faces)
    assert topology_facts(v, f).genus == 0 and is_watertight(f) and components(f) == 1
    # Same triangles, same orientation (up to the new numbering).
    np.testing.assert_allclose(v[f], ico.vertices[ico.faces])


def test_merge_drops_collapsed_and_duplicate_faces():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1e-9, 0, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 3, 4], [3, 1, 2]])  # face 1 collapses (0 ~ 3), face 2 duplicates face 0
    mv, mf = merge_duplicate_vertices(v, f, tol=1e-6)
    assert len(mv) == 4
    np.testing.assert_array_equal(mf, [[0, 1, 2]])


def test_empty_and_bad_input():
    empty = np.zeros((0, 3), dtype=np.int64)
    facts = topology_facts(np.zeros((0, 3)), empty)
    assert (facts.genus, facts.components, facts.watertight) == (0, 0, False)
    assert (facts.euler, facts.n_faces) == (0, 0)
    with pytest.raises(ValueError):
        components(np.zeros((4, 2), dtype=np.int64))
