"""SDF -> lattice of values -> triangle mesh: the one marching-cubes path for data, evaluation and service.

An SDF is any callable ``sdf_fn(points (Q, 3) float32, model units) -> (Q,) float32``, negative inside.
A learned SDF is a network, so what costs is the number of points it is asked about. ``sparse_grid``
therefore evaluates a coarse sub-lattice and refines only the cells that can contain the surface
(8 -> 4 -> 2 -> 1 lattice steps). Values next to the surface are exact, so its mesh matches
``dense_grid``'s vertex for vertex; everything else is interpolated from same-sign corners.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from skimage.measure import marching_cubes

from parco.core.frames import ModelFrame
from parco.core.mesh import Mesh

SDFFn = Callable[[np.ndarray], np.ndarray]
NormalsFn = Callable[[np.ndarray], np.ndarray]

# Corner offsets of a cell, and the 3x3x3 lattice points of a cell split in two along each axis.
# int32 index arithmetic throughout the refinement: half the memory traffic, exact up to R = 1290.
_CORNERS = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3).astype(np.int32)
_SPLIT_POINTS = np.stack(np.meshgrid(*[[0, 1, 2]] * 3, indexing="ij"), -1).reshape(27, 3).astype(np.int32)
_SPLIT_EDGES = _SPLIT_POINTS[np.any(_SPLIT_POINTS == 1, axis=1)]  # (19, 3) the split points not corners


def _evaluate(sdf_fn: SDFFn, points: np.ndarray, chunk: int) -> np.ndarray:
    """(Q, 3) float32 -> (Q,) float32, at most ``chunk`` points per call (bounds a network's memory)."""
    out = np.empty(len(points), dtype=np.float32)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        v = np.asarray(sdf_fn(p), dtype=np.float32).reshape(-1)
        if len(v) != len(p):
            raise ValueError(f"sdf_fn returned {len(v)} values for {len(p)} points")
        out[s : s + chunk] = v
    return out


def _lattice_points(axis: np.ndarray, lin: np.ndarray, r: int) -> np.ndarray:
    """Linear indices into an (r, r, r) C-order lattice -> (Q, 3) float32 model coordinates."""
    ix, rem = np.divmod(lin, r * r)
    iy, iz = np.divmod(rem, r)
    return np.stack([axis[ix], axis[iy], axis[iz]], axis=1).astype(np.float32)


def _check_resolution(resolution: int) -> int:
    r = int(resolution)
    if r < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    return r


def dense_grid(sdf_fn: SDFFn, frame: ModelFrame, resolution: int, chunk: int = 65536) -> np.ndarray:
    """(R, R, R) float32 SDF at every lattice point, indexed [ix, iy, iz] like ``frame.grid_axis``."""
    r = _check_resolution(resolution)
    axis = frame.grid_axis(r)
    out = np.empty(r**3, dtype=np.float32)
    for s in range(0, r**3, chunk):
        lin = np.arange(s, min(s + chunk, r**3), dtype=np.int64)
        out[lin] = _evaluate(sdf_fn, _lattice_points(axis, lin, r), chunk)
    return out.reshape(r, r, r)


@dataclass
class SparseGridStats:
    """What the coarse-to-fine evaluation cost."""

    n_evaluations: int = 0
    """SDF evaluations in total (a dense grid costs R^3)."""
    seconds_eval: float = 0.0
    """Time spent inside ``sdf_fn``."""
    seconds_total: float = 0.0
    """Wall time of ``sparse_grid``, bookkeeping included."""
    evaluations_per_level: dict[int, int] = field(default_factory=dict)
    """Lattice step -> evaluations made at that step."""
    active_cells_per_level: dict[int, int] = field(default_factory=dict)
    """Lattice step -> cells kept for refinement at that step."""


def _unique_indices(x: np.ndarray, size: int) -> np.ndarray:
    """Sorted unique values of indices ``x`` in [0, size): a bitmap for many, sort + diff for few.

    (numpy's own unique is hash-based and several times slower than either here.)
    """
    if len(x) * 64 > size:
        mark = np.zeros(size, dtype=bool)
        mark[x] = True
        return np.flatnonzero(mark)
    x = np.sort(x)
    return x[np.concatenate([[True], x[1:] != x[:-1]])] if len(x) else x


def _refine_axis(v: np.ndarray, ax: int, size: int) -> np.ndarray:
    """Dyadic refinement along ``ax`` from n to ``size`` <= 2n - 1 points.

    Old points land on even indices; odd ones get the mean of their two neighbours, so every new value
    is a convex combination of the corners of one coarse cell.
    """
    n_even, n_odd = (size + 1) // 2, size // 2
    shape = list(v.shape)
    shape[ax] = size
    out = np.empty(shape, dtype=np.float32)
    pre = (slice(None),) * ax
    out[(*pre, slice(0, None, 2))] = v[(*pre, slice(0, n_even))]
    mid = out[(*pre, slice(1, None, 2))]
    np.add(v[(*pre, slice(0, n_odd))], v[(*pre, slice(1, n_odd + 1))], out=mid)
    mid *= 0.5
    return out


def _refine(v: np.ndarray, size: int) -> np.ndarray:
    """(n, n, n) -> (size, size, size) by ``_refine_axis`` along each axis."""
    for ax in (2, 1, 0):
        v = _refine_axis(v, ax, size)
    return v


def _refine_into(v: np.ndarray, out: np.ndarray, slabs: int = 8) -> np.ndarray:
    """``_refine`` into the preallocated (size,)^3 ``out``, a few slabs at a time.

    The last level is the one array as large as the output; refining it in slabs avoids two
    output-sized temporaries (allocating fresh memory costs as much as the arithmetic here).
    """
    size = out.shape[0]
    n_even, n_odd = (size + 1) // 2, size // 2
    for k0 in range(0, n_even, slabs):
        k1 = min(k0 + slabs, n_even)
        t = v[k0 : min(k1 + 1, len(v))]  # coarse slabs k0..k1 (k1 feeds the last odd row)
        t = _refine_axis(_refine_axis(t, 2, size), 1, size)  # (k, size, size)
        out[2 * k0 : 2 * k1 : 2] = t[: k1 - k0]
        c = max(0, min(k1, n_odd) - k0)  # odd rows 2k + 1 for k in [k0, k0 + c)
        if c:
            mid = out[2 * k0 + 1 : 2 * (k0 + c) : 2]
            np.add(t[:c], t[1 : c + 1], out=mid)
            mid *= 0.5
    return out


def sparse_grid(
    sdf_fn: SDFFn,
    frame: ModelFrame,
    resolution: int,
    coarse: int = 8,
    margin: float = 2.0,
    chunk: int = 65536,
) -> tuple[np.ndarray, SparseGridStats]:
    """Narrow-band evaluation of the same (R, R, R) lattice as ``dense_grid``.

    The lattice is evaluated every ``coarse`` points (a power of two), then each cell of step s is split
    only if a corner lies within ``margin * s * sqrt(3)/2`` voxels of the surface (|sdf| at most the cell's
    half diagonal times ``margin``, which covers SDFs up to ``margin``-Lipschitz) or its corners differ in
    sign. Cells that fail the test have corners of one sign and no surface inside; their points are filled
    by interpolating those corners, level by level, so filled values are convex combinations of same-sign
    values: the right sign and never zero, hence no false crossing. All points of the step-2 cells that
    pass are evaluated, so every fine cell that the surface crosses has exact corners.

    When R - 1 is not a multiple of a level's step, that level's last cell is clipped at the domain
    boundary (it is smaller than s, so the test stays conservative).
    """
    t_start = time.perf_counter()
    r = _check_resolution(resolution)
    if r > 1290:
        raise ValueError(f"resolution {r} > 1290 overflows the int32 lattice indices")
    if coarse < 1 or coarse & (coarse - 1):
        raise ValueError(f"coarse must be a power of two, got {coarse}")
    if not margin >= 1.0:
        raise ValueError(f"margin must be >= 1 (it scales a Lipschitz bound), got {margin}")
    step = coarse
    while step > 1 and step > r - 1:
        step //= 2
    axis = frame.grid_axis(r)
    voxel = frame.voxel_size(r)
    stats = SparseGridStats()

    def n_points(s: int) -> int:
        """Points per axis of the step-s sub-lattice: 0, s, 2s, ... and the clipped last one, r - 1."""
        return math.ceil((r - 1) / s) + 1

    # Exact values for the levels that test cells live on the step-q sub-lattice (1/8 of the points).
    q = min(step, 2)
    m = n_points(q)
    store = np.empty(m**3, dtype=np.float32)
    known = np.zeros(m**3, dtype=bool)
    evaluated: list[tuple[int, tuple[np.ndarray, ...], np.ndarray]] = []  # (step, fine (x, y, z), values)

    def evaluate(f: tuple[np.ndarray, ...], s: int) -> None:
        """SDF at fine lattice indices f = (x, y, z), each (Q,); kept for the fill and the tests."""
        points = np.stack([axis[f[0]], axis[f[1]], axis[f[2]]], axis=1).astype(np.float32)
        t0 = time.perf_counter()
        vals = _evaluate(sdf_fn, points, chunk)
        stats.seconds_eval += time.perf_counter() - t0
        if s >= q:
            j = [np.where(fi == r - 1, m - 1, fi // q) for fi in f]
            lin = (j[0] * m + j[1]) * m + j[2]
            store[lin] = vals
            known[lin] = True
        evaluated.append((s, f, vals))
        stats.n_evaluations += len(vals)
        stats.evaluations_per_level[s] = len(vals)

    def spread(base: np.ndarray, offsets: np.ndarray, scale: int, top: int) -> list[np.ndarray]:
        """Per axis, min((base + offset) * scale, top): (B, 3) x (O, 3) -> three (B, O) index arrays."""
        return [np.minimum((base[:, None, i] + offsets[None, :, i]) * scale, top) for i in range(3)]

    # Step ``step``: the whole coarse sub-lattice; every cell is a candidate.
    n = n_points(step)
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.int32)] * 3, indexing="ij"), -1).reshape(-1, 3)
    evaluate(tuple(np.minimum(ijk[:, i] * step, r - 1) for i in range(3)), step)
    cells = ijk[np.all(ijk < n - 1, axis=1)]  # (M, 3) lower corners, in step units

    s = step
    while s > 1:
        # Corners in store units: a step-s index k sits at k * s / q there, clipped to the last point.
        j = spread(cells, _CORNERS, s // q, m - 1)  # 3 x (M, 8)
        v = store[(j[0] * m + j[1]) * m + j[2]]  # (M, 8), all known
        thr = margin * s * (math.sqrt(3.0) / 2.0) * voxel
        neg = v < 0.0
        active = (np.abs(v).min(axis=1) <= thr) | (neg.any(axis=1) & ~neg.all(axis=1))
        parents = cells[active]  # (A, 3)
        stats.active_cells_per_level[s] = len(parents)
        h = s // 2
        # Points of the step-h lattice inside the kept cells (their children's corners), minus known ones.
        if h >= q:
            j = spread(2 * parents, _SPLIT_POINTS, h // q, m - 1)  # 3 x (A, 27)
            lin = ((j[0] * m + j[1]) * m + j[2]).reshape(-1)
            lin = _unique_indices(lin[~known[lin]], m**3)
            j = np.unravel_index(lin, (m, m, m))
            f = tuple(np.where(ji == m - 1, r - 1, ji * q) for ji in j)
        else:  # the parents' corners are known; every other point has an odd index on some axis
            f = spread(2 * parents, _SPLIT_EDGES, 1, r - 1)  # 3 x (A, 19)
            on_store = ((f[0] % 2 == 0) | (f[0] == r - 1)) & ((f[1] % 2 == 0) | (f[1] == r - 1))
            on_store &= (f[2] % 2 == 0) | (f[2] == r - 1)  # only where r - 1 is odd and clipping hit it
            lin = ((f[0] * r + f[1]) * r + f[2])[~on_store]
            f = np.unravel_index(_unique_indices(lin, r**3), (r, r, r))
        evaluate(f, h)
        if h > 1:
            children = (2 * parents[:, None, :] + _CORNERS).reshape(-1, 3)
            cells = children[np.all(children < n_points(h) - 1, axis=1)]  # drop cells past the clipped end
        s = h

    # Fill: refine each level from the one above, then put back the exact values of every point
    # evaluated at that step or a coarser one (all of them lie on the step-s sub-lattice).
    def put_back(grid: np.ndarray, s: int) -> None:
        k = grid.shape[0]
        flat = grid.reshape(-1)
        for s_eval, f, vals in evaluated:
            if s_eval >= s:
                j = f if s == 1 else [np.where(fi == r - 1, k - 1, fi // s) for fi in f]
                flat[(j[0] * k + j[1]) * k + j[2]] = vals

    grid = np.empty((n,) * 3, dtype=np.float32)
    put_back(grid, step)
    s = step
    while s > 1:
        s //= 2
        if s > 1:
            grid = _refine(grid, n_points(s))
        else:
            grid = _refine_into(grid, np.empty((r, r, r), dtype=np.float32))
        put_back(grid, s)
    stats.seconds_total = time.perf_counter() - t_start
    return grid, stats


def _inside_bounds(inside: np.ndarray) -> list[tuple[int, int]]:
    """Per axis, the (lo, hi) index range (inclusive) holding inside points."""
    out = []
    for ax in range(3):
        others = tuple(i for i in range(3) if i != ax)
        idx = np.flatnonzero(inside.any(axis=others))
        out.append((int(idx[0]), int(idx[-1])))
    return out


def extract_mesh(
    grid: np.ndarray,
    frame: ModelFrame,
    level: float = 0.0,
    normals_fn: NormalsFn | None = None,
    compute_normals: bool = True,
) -> Mesh:
    """Marching cubes (Lewiner) of an (R, R, R) lattice over ``frame``'s domain; vertices in model units.

    Inside is ``grid < level``. A field without both an inside and an outside point gives an empty Mesh.
    Surfaces cut by the domain boundary are closed: the lattice is padded with an outside value and the
    cap vertices are clipped onto the boundary faces, so no open rim is left at the domain's faces.
    Only the bounding box of the inside points (plus one point) is meshed, which keeps large, mostly
    empty lattices cheap. Lattice values exactly equal to ``level`` are nudged outside by 1e-4 voxel so
    that no two vertices coincide.

    Normals: ``normals_fn(points (V, 3)) -> (V, 3)`` when given (e.g. the SDF's autograd gradient),
    otherwise the grid's gradient as interpolated by marching cubes; outward, unit length.
    """
    g = np.asarray(grid, dtype=np.float32)
    if g.ndim != 3 or len(set(g.shape)) != 1:
        raise ValueError(f"grid must be a cubic (R, R, R) array, got shape {g.shape}")
    if not np.isfinite(g).all():
        raise ValueError("grid contains non-finite values")
    r = g.shape[0]
    voxel = frame.voxel_size(r)
    inside = g < level
    if not inside.any() or inside.all():
        return Mesh.empty()

    bounds = _inside_bounds(inside)
    crop = tuple(slice(max(lo - 1, 0), min(hi + 2, r)) for lo, hi in bounds)
    sub = g[crop]
    pad = [(int(lo == 0), int(hi == r - 1)) for lo, hi in bounds]
    outside_value = level + max(float(np.abs(sub - level).max()), voxel)
    sub = np.pad(sub, pad, mode="constant", constant_values=outside_value)
    sub = np.where(sub == level, np.float32(level + 1e-4 * voxel), sub)

    verts, faces, normals, _ = marching_cubes(sub, level=level, spacing=(voxel,) * 3, method="lewiner")
    start = np.array([c.start - p[0] for c, p in zip(crop, pad, strict=True)], dtype=np.float64)
    h = frame.half_extent
    verts = np.clip(verts.astype(np.float64) + start * voxel - h, -h, h).astype(np.float32)

    if normals_fn is not None:
        normals = np.asarray(normals_fn(verts), dtype=np.float64).reshape(-1, 3)
    elif compute_normals:
        normals = -normals.astype(np.float64)  # skimage's point down the gradient, i.e. inward for an SDF
    else:
        normals = None
    if normals is not None:
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return Mesh(verts, faces, normals)


@dataclass(frozen=True)
class MeshingStats:
    """Cost of one ``mesh_sdf`` call."""

    resolution: int
    """Lattice points per axis."""
    method: str
    """"sparse" or "dense"."""
    n_evaluations: int
    """SDF evaluations (R^3 for dense)."""
    seconds_eval: float
    """Time spent inside ``sdf_fn``."""
    seconds_grid: float
    """Time to build the lattice of values, evaluations included."""
    seconds_extract: float
    """Marching cubes and normals."""
    seconds_total: float
    """Everything."""

    def to_dict(self) -> dict:
        return asdict(self)


class _Metered:
    """Wraps an SDF to count points and time spent in it."""

    def __init__(self, fn: SDFFn) -> None:
        self.fn, self.n, self.seconds = fn, 0, 0.0

    def __call__(self, points: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.fn(points)
        self.seconds += time.perf_counter() - t0
        self.n += len(points)
        return out


def mesh_sdf(
    sdf_fn: SDFFn,
    frame: ModelFrame,
    resolution: int,
    method: str = "sparse",
    normals_fn: NormalsFn | None = None,
    coarse: int = 8,
    margin: float = 2.0,
    chunk: int = 65536,
) -> tuple[Mesh, MeshingStats]:
    """The entry point: SDF -> Mesh in model units, with what it cost."""
    t0 = time.perf_counter()
    metered = _Metered(sdf_fn)
    if method == "sparse":
        grid, _ = sparse_grid(metered, frame, resolution, coarse=coarse, margin=margin, chunk=chunk)
    elif method == "dense":
        grid = dense_grid(metered, frame, resolution, chunk=chunk)
    else:
        raise ValueError(f"method must be 'sparse' or 'dense', got {method!r}")
    t1 = time.perf_counter()
    mesh = extract_mesh(grid, frame, normals_fn=normals_fn)
    t2 = time.perf_counter()
    stats = MeshingStats(
        resolution=int(resolution),
        method=method,
        n_evaluations=metered.n,
        seconds_eval=metered.seconds,
        seconds_grid=t1 - t0,
        seconds_extract=t2 - t1,
        seconds_total=t2 - t0,
    )
    return mesh, stats
