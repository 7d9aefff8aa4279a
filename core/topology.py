"""Combinatorial topology of triangle meshes: Euler characteristic, genus, components, watertightness.

The band's ground truth is one closed surface of genus 1; these facts are how training evaluation, the
benchmarks and the service check that a reconstruction has the right shape, not just a small error.
Everything is computed from the face array as given (vertex indices, not positions), vectorised with
numpy/scipy. Meshes whose coincident vertices are not shared (e.g. loaded from STL) should go through
``merge_duplicate_vertices`` first; ``parco.core.meshing.extract_mesh`` already shares them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def _faces(faces: np.ndarray) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    return f.astype(np.int64, copy=False)


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) with min index first, and how many faces use each (E,)."""
    f = _faces(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)  # (3F, 2)
    e.sort(axis=1)
    # One int64 key per edge: a 1-D unique is several times faster than unique(axis=0).
    n = int(e.max()) + 1 if len(e) else 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    return np.stack([keys // n, keys % n], axis=1), counts


def _vertex_labels(n: int, edges: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the graph on ``n`` vertices with the given edges."""
    if n == 0:
        return 0, np.zeros(0, dtype=np.int64)
    w = np.ones(len(edges), dtype=np.int8)
    graph = coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)


def _compact(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Renumber the referenced vertices 0..V-1 so unreferenced ones count nowhere."""
    f = _faces(faces)
    used, inv = np.unique(f, return_inverse=True)
    return len(used), inv.reshape(f.shape)


def euler_characteristic(vertices: np.ndarray, faces: np.ndarray) -> int:
    """chi = V - E + F, with V the number of vertices referenced by ``faces`` (isolated ones ignored)."""
    del vertices  # topology is a property of the faces; kept in the signature for symmetry with genus
    n_v, f = _compact(faces)
    edges, _ = _edges(f)
    return int(n_v - len(edges) + len(f))


def components(faces: np.ndarray) -> int:
    """Number of connected components (faces connected through shared vertices)."""
    n_v, f = _compact(faces)
    edges, _ = _edges(f)
    return int(_vertex_labels(n_v, edges)[0])


def is_watertight(faces: np.ndarray) -> bool:
    """True when every edge is shared by exactly two faces. A mesh with no faces is not watertight."""
    f = _faces(faces)
    if len(f) == 0:
        return False
    _, counts = _edges(f)
    return bool(np.all(counts == 2))


def _boundary_loops(n_v: int, edges: np.ndarray, counts: np.ndarray) -> int:
    """Number of boundary loops: components of the graph of edges used by a single face."""
    b = edges[counts == 1]
    if len(b) == 0:
        return 0
    _, labels = _vertex_labels(n_v, b)
    return len(np.unique(labels[np.unique(b)]))


def genus(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Total genus over components, ``(2*C - chi - B) / 2`` with B boundary loops.

    For closed orientable surfaces (B = 0) this is the classic ``(2*C - chi) / 2``: a sphere 0, a torus 1,
    two separate tori 2. Non-manifold or non-orientable input gives a number without that meaning.
    """
    del vertices
    n_v, f = _compact(faces)
    edges, counts = _edges(f)
    chi = n_v - len(edges) + len(f)
    n_c = _vertex_labels(n_v, edges)[0]
    return int((2 * n_c - chi - _boundary_loops(n_v, edges, counts)) // 2)


def merge_duplicate_vertices(
    vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-7
) -> tuple[np.ndarray, np.ndarray]:
    """Weld vertices closer than ``tol`` (transitively) and drop the faces that collapse.

    Returns (vertices (V', 3), faces (F', 3)); faces that become degenerate (a repeated index) or
    duplicate another face (same vertex set) are removed. Unreferenced vertices are kept.
    """
    v = np.asarray(vertices)
    f = _faces(faces)
    if len(v) == 0:
        return v.copy(), f.copy()
    pairs = cKDTree(v).query_pairs(r=tol, output_type="ndarray")  # (P, 2)
    _, labels = _vertex_labels(len(v), pairs)
    # The first vertex of each cluster represents it, so the output keeps the input's order.
    _, first = np.unique(labels, return_index=True)  # (K,) first[label] = lowest vertex index
    order = np.sort(first)
    new_id = np.searchsorted(order, first)  # (K,) label -> output index
    nf = new_id[labels][f]  # (F, 3)
    ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 2] != nf[:, 0])
    nf = nf[ok]
    _, keep = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    return v[order], nf[np.sort(keep)]


@dataclass(frozen=True)
class TopologyFacts:
    """What a reconstruction's surface looks like topologically."""

    genus: int
    """Total genus over components (1 for an intact band)."""
    components: int
    """Connected components (1 for an intact band)."""
    watertight: bool
    """Every edge shared by exactly two faces."""
    euler: int
    """Euler characteristic V - E + F."""
    n_vertices: int
    """Vertices in the mesh (including unreferenced ones)."""
    n_faces: int
    """Triangles in the mesh."""

    def to_dict(self) -> dict:
        return asdict(self)


def topology_facts(vertices: np.ndarray, faces: np.ndarray) -> TopologyFacts:
    """All of the above in one pass over the edges."""
    f = _faces(faces)
    n_v, cf = _compact(f)
    edges, counts = _edges(cf)
    chi = n_v - len(edges) + len(cf)
    n_c = _vertex_labels(n_v, edges)[0]
    g = (2 * n_c - chi - _boundary_loops(n_v, edges, counts)) // 2
    return TopologyFacts(
        genus=int(g),
        components=int(n_c),
        watertight=bool(len(cf) > 0 and np.all(counts == 2)),
        euler=int(chi),
        n_vertices=len(np.asarray(vertices)),
        n_faces=len(cf),
    )
