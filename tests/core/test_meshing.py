import numpy as np
import pytest
import trimesh
from skimage.measure import marching_cubes

from parco.core.frames import ModelFrame
from parco.core.mesh import EmptyMeshError, Mesh, error_colors
from parco.core.meshing import dense_grid, extract_mesh, mesh_sdf, sparse_grid
from parco.core.metrics import chamfer_distance

FRAME = ModelFrame()  # domain [-1.6, 1.6]^3


def sphere(radius=0.8, c=(0.0, 0.0, 0.0)):
    return lambda p: np.linalg.norm(p - np.asarray(c), axis=1) - radius


def torus(big=0.5, small=1.0 / 6.0, c=(0.0, 0.0, -0.1)):
    """The band at rest in model units: 7.5 cm centreline, 2.5 cm tube, 0.15 m per unit."""
    c = np.asarray(c)

    def f(p):
        q = p - c
        return np.sqrt((np.hypot(q[:, 0], q[:, 1]) - big) ** 2 + q[:, 2] ** 2) - small

    return f


class Counting:
    def __init__(self, fn):
        self.fn, self.n, self.max_batch = fn, 0, 0

    def __call__(self, p):
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 3
        self.n += len(p)
        self.max_batch = max(self.max_batch, len(p))
        return self.fn(p)


# ---- lattices ------------------------------------------------------------------------------------------


def test_dense_grid_index_order_and_chunking():
    f = Counting(lambda p: p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2])
    g = dense_grid(f, FRAME, 9, chunk=50)
    assert g.shape == (9, 9, 9) and g.dtype == np.float32
    assert f.n == 9**3 and f.max_batch == 50
    ax = FRAME.grid_axis(9)
    for ix, iy, iz in [(0, 0, 0), (8, 0, 3), (2, 7, 5), (8, 8, 8)]:
        assert g[ix, iy, iz] == pytest.approx(ax[ix] + 10 * ax[iy] + 100 * ax[iz], abs=1e-4)


SHAPES = {
    "torus": torus(),
    # A small ring whose hole (radius 0.03) and tube (0.06) are one to two voxels at R = 64.
    "thin_ring": torus(big=0.09, small=0.06, c=(0.31, -0.2, 0.13)),
    # A thin, off-centre plate: two close sheets.
    "plate": lambda p: np.maximum(np.abs(p[:, 2] - 0.05) - 0.04, np.linalg.norm(p[:, :2], axis=1) - 0.9),
    # Cut by the domain boundary: capped at the faces of the cube.
    "cut_sphere": sphere(1.9, c=(0.2, 0.0, 0.0)),
}


@pytest.mark.parametrize("resolution", [64, 128])
@pytest.mark.parametrize("shape", list(SHAPES))
def test_sparse_matches_dense(shape, resolution):
    sdf = SHAPES[shape]
    dense = dense_grid(sdf, FRAME, resolution)
    sparse, stats = sparse_grid(sdf, FRAME, resolution)
    # Same sign everywhere, so the same cells are crossed; exact values there, so the same mesh.
    np.testing.assert_array_equal(sparse < 0, dense < 0)
    md, ms = extract_mesh(dense, FRAME), extract_mesh(sparse, FRAME)
    assert not md.is_empty
    np.testing.assert_array_equal(ms.vertices, md.vertices)
    np.testing.assert_array_equal(ms.faces, md.faces)
    assert chamfer_distance(ms.vertices, md.vertices) < 0.5 * FRAME.voxel_size(resolution)
    assert ms.topology == md.topology and ms.topology.watertight
    assert stats.n_evaluations < resolution**3
    assert stats.n_evaluations == sum(stats.evaluations_per_level.values())


@pytest.mark.parametrize("resolution, coarse", [(50, 8), (97, 8), (65, 16), (40, 4), (33, 1), (3, 8)])
def test_sparse_matches_dense_on_any_lattice(resolution, coarse):
    sdf = torus()
    dense = dense_grid(sdf, FRAME, resolution)
    sparse, _ = sparse_grid(sdf, FRAME, resolution, coarse=coarse)
    np.testing.assert_array_equal(sparse < 0, dense < 0)
    md, ms = extract_mesh(dense, FRAME), extract_mesh(sparse, FRAME)
    np.testing.assert_array_equal(ms.vertices, md.vertices)
    np.testing.assert_array_equal(ms.faces, md.faces)


def test_fill_values_have_the_sign_of_the_field_far_from_the_surface():
    sdf = torus()
    dense = dense_grid(sdf, FRAME, 64)
    sparse, _ = sparse_grid(sdf, FRAME, 64)
    exact = sparse == dense
    assert 0.05 < exact.mean() < 0.5  # most points were filled, not evaluated
    assert np.all(np.abs(sparse) > 0)  # no filled value sits on the surface
    # Filled values interpolate the field linearly, so they never overshoot it by much.
    assert np.abs(sparse - dense).max() < 0.2


def test_sparse_margin_covers_steeper_than_distance_fields():
    steep = lambda p: 1.8 * torus()(p)  # noqa: E731  (a learned SDF need not be 1-Lipschitz)
    dense = dense_grid(steep, FRAME, 64)
    sparse, _ = sparse_grid(steep, FRAME, 64, margin=2.0)
    np.testing.assert_array_equal(extract_mesh(sparse, FRAME).vertices, extract_mesh(dense, FRAME).vertices)


def test_sparse_uses_far_fewer_evaluations():
    sdf = Counting(torus())
    _, stats = sparse_grid(sdf, FRAME, 128)
    assert sdf.n == stats.n_evaluations
    assert 128**3 / stats.n_evaluations > 10  # measured ~29x
    sdf = Counting(torus())
    _, stats = sparse_grid(sdf, FRAME, 256)
    assert 256**3 / stats.n_evaluations > 30  # measured ~55x


def test_sparse_grid_rejects_bad_parameters():
    with pytest.raises(ValueError):
        sparse_grid(torus(), FRAME, 32, coarse=6)
    with pytest.raises(ValueError):
        sparse_grid(torus(), FRAME, 32, margin=0.5)
    with pytest.raises(ValueError):
        dense_grid(torus(), FRAME, 1)
    with pytest.raises(ValueError, match="returned"):
        dense_grid(lambda p: np.zeros(3), FRAME, 8)


# ---- marching cubes ------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [1.0, -1.0])
@pytest.mark.parametrize("method", ["sparse", "dense"])
def test_field_without_a_crossing_gives_an_empty_mesh(method, value):
    const = Counting(lambda p: np.full(len(p), value, dtype=np.float32))
    mesh, stats = mesh_sdf(const, FRAME, 64, method=method)
    assert mesh.is_empty and len(mesh.vertices) == 0
    assert mesh.topology.n_faces == 0 and not mesh.topology.watertight
    expected = 9**3 if method == "sparse" else 64**3  # sparse stops at the coarse lattice
    assert stats.n_evaluations == const.n == expected


def test_sphere_mesh_geometry_normals_and_winding():
    r, res = 0.8, 64
    voxel = FRAME.voxel_size(res)
    mesh = extract_mesh(dense_grid(sphere(r), FRAME, res), FRAME)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radius - r).max() < 0.05 * voxel  # model units, not lattice indices
    radial = mesh.vertices / radius[:, None]
    assert np.einsum("ij,ij->i", mesh.vertex_normals, radial).min() > 0.99  # outward
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-5)
    volume = mesh.to_trimesh().volume  # positive: faces wound counter-clockwise seen from outside
    assert volume == pytest.approx(4 / 3 * np.pi * r**3, rel=0.01)
    facts = mesh.topology
    assert (facts.genus, facts.components, facts.watertight) == (0, 1, True)


def test_normals_fn_is_used_and_normalised():
    calls = []

    def normals_fn(p):
        calls.append(len(p))
        return 3.0 * p  # analytic gradient direction of a sphere, deliberately not unit length

    mesh, _ = mesh_sdf(sphere(0.8), FRAME, 48, normals_fn=normals_fn)
    assert calls == [len(mesh.vertices)]
    expected = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    np.testing.assert_allclose(mesh.vertex_normals, expected, atol=1e-6)


def test_surfaces_cut_by_the_domain_are_closed_on_its_faces():
    mesh = extract_mesh(dense_grid(sphere(1.9, c=(0.2, 0.0, 0.0)), FRAME, 48), FRAME)
    h = FRAME.half_extent
    assert np.abs(mesh.vertices).max() <= h
    assert np.isclose(np.abs(mesh.vertices), h).any(axis=1).sum() > 100  # cap vertices on the faces
    facts = mesh.topology
    assert (facts.genus, facts.components, facts.watertight) == (0, 1, True)
    # A filled domain has no surface, even though padding would give it one.
    assert extract_mesh(np.full((16, 16, 16), -1.0, np.float32), FRAME).is_empty


def test_cropped_marching_cubes_equals_full_lattice():
    res = 64
    grid = dense_grid(torus(), FRAME, res)
    mesh = extract_mesh(grid, FRAME)
    v, f, _, _ = marching_cubes(grid, 0.0, spacing=(FRAME.voxel_size(res),) * 3)
    v = v - FRAME.half_extent
    assert len(v) == len(mesh.vertices) and len(f) == len(mesh.faces)
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(v, axis=0), atol=1e-5)


def test_lattice_values_on_the_level_do_not_duplicate_vertices():
    res = 21
    a = np.float32(FRAME.grid_axis(res)[15])
    grid = dense_grid(lambda p: np.abs(p).max(axis=1) - a, FRAME, res)  # a cube with faces on the lattice
    assert (grid == 0).sum() > 100
    raw, _, _, _ = marching_cubes(grid, 0.0)
    assert len(np.unique(raw, axis=0)) < len(raw)  # what the nudge prevents
    mesh = extract_mesh(grid, FRAME)
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)
    assert mesh.topology.watertight and mesh.topology.genus == 0
    assert np.abs(np.abs(mesh.vertices).max(axis=1) - a).max() < 1e-3 * FRAME.voxel_size(res)


def test_extract_mesh_rejects_bad_grids():
    with pytest.raises(ValueError):
        extract_mesh(np.zeros((4, 4, 5), np.float32), FRAME)
    g = np.ones((8, 8, 8), np.float32)
    g[3, 3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        extract_mesh(g, FRAME)


def test_mesh_sdf_stats():
    mesh, stats = mesh_sdf(torus(), FRAME, 32, method="dense")
    assert stats.n_evaluations == 32**3 and stats.method == "dense" and stats.resolution == 32
    assert 0 <= stats.seconds_eval <= stats.seconds_grid <= stats.seconds_total
    assert mesh.topology.genus == 1
    with pytest.raises(ValueError):
        mesh_sdf(torus(), FRAME, 32, method="octree")


# ---- Mesh ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def band_mesh():
    mesh, _ = mesh_sdf(torus(), FRAME, 48)
    return mesh.colored_by(mesh.vertices[:, 0])


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
def test_round_trip_through_files(band_mesh, fmt):
    data = band_mesh.to_bytes(fmt)
    assert data == band_mesh.to_bytes(f".{fmt.upper()}")  # the same bytes, however the format is spelled
    back = Mesh.from_bytes(data, fmt)
    assert len(back.vertices) == len(band_mesh.vertices) and len(back.faces) == len(band_mesh.faces)
    np.testing.assert_allclose(back.vertices, band_mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, band_mesh.faces)
    np.testing.assert_allclose(back.vertex_normals, band_mesh.vertex_normals, atol=1e-5)
    np.testing.assert_array_equal(back.vertex_colors, band_mesh.vertex_colors)
    assert back.topology == band_mesh.topology
    # Through trimesh as any other reader would see it.
    tm = trimesh.load(trimesh.util.wrap_as_stream(data), file_type=fmt, process=False, force="mesh")
    assert len(tm.faces) == len(band_mesh.faces)


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
def test_empty_mesh_exports(fmt):
    data = Mesh.empty().to_bytes(fmt)
    back = Mesh.from_bytes(data, fmt)
    assert back.is_empty and len(back.vertices) == 0


def test_plain_mesh_round_trip_has_no_normals_or_colours():
    ico = trimesh.creation.icosphere(subdivisions=1)
    back = Mesh.from_bytes(Mesh(ico.vertices, ico.faces).to_bytes("ply"), "ply")
    assert back.vertex_normals is None and back.vertex_colors is None
    with pytest.raises(ValueError):
        Mesh(ico.vertices, ico.faces).to_bytes("stl")


def test_transformed_and_colored_by(band_mesh):
    world = band_mesh.transformed(FRAME.scale, FRAME.center)
    np.testing.assert_allclose(world.vertices, FRAME.to_world(band_mesh.vertices), atol=1e-6)
    np.testing.assert_array_equal(world.vertex_normals, band_mesh.vertex_normals)
    np.testing.assert_array_equal(world.faces, band_mesh.faces)
    with pytest.raises(ValueError):
        band_mesh.transformed(-1.0)
    colors = error_colors(np.array([0.0, 0.5, 1.0, 7.0, np.nan]), vmin=0.0, vmax=1.0)
    assert colors.dtype == np.uint8 and colors.shape == (5, 4)
    blue, red = colors[0], colors[2]
    assert blue[2] > blue[0] and red[0] > red[2]  # low is blue, high is red
    np.testing.assert_array_equal(colors[3], colors[2])  # clipped
    assert colors[4, 0] == colors[4, 1] == colors[4, 2]  # NaN is grey
    with pytest.raises(ValueError):
        band_mesh.colored_by(np.zeros(3))


def test_sample_points_lie_on_the_surface():
    mesh, _ = mesh_sdf(sphere(0.8), FRAME, 64)
    pts = mesh.sample(5000, seed=1)
    assert pts.shape == (5000, 3) and pts.dtype == np.float32
    assert np.abs(np.linalg.norm(pts, axis=1) - 0.8).max() < 0.01
    assert np.abs(pts.mean(axis=0)).max() < 0.03  # spread over the whole sphere
    np.testing.assert_array_equal(pts, mesh.sample(5000, seed=1))
    with pytest.raises(EmptyMeshError):
        Mesh.empty().sample(10)


def test_mesh_validates_its_arrays():
    with pytest.raises(ValueError):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(TypeError):
        Mesh(np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), vertex_normals=np.zeros((2, 3)))
