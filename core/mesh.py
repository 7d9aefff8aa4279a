"""The triangle mesh that leaves the system: vertices, faces, optional normals and colours, and exporters.

Marching cubes produces it (``parco.core.meshing``), evaluation measures it, and the service returns
it as GLB/PLY/OBJ bytes. Coordinates carry whatever units the producer used (model units from marching
cubes; ``transformed`` maps them to world meters). Exporters write coordinates as they are: no axis swap.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from parco.core.topology import TopologyFacts, topology_facts

FORMATS = ("glb", "ply", "obj")


class EmptyMeshError(ValueError):
    """The operation needs at least one triangle."""


# Blue (low) -> light grey -> red (high): a diverging map that reads as "error" without matplotlib.
_COLOR_STOPS = np.array([[59, 76, 192], [221, 221, 221], [180, 4, 38]], dtype=np.float64)
_NAN_COLOR = np.array([128, 128, 128, 255], dtype=np.uint8)


def error_colors(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """(V,) scalars -> (V, 4) uint8 RGBA, blue at ``vmin`` to red at ``vmax`` (clipped); NaN is grey."""
    x = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(x)
    lo = float(vmin) if vmin is not None else (float(x[finite].min()) if finite.any() else 0.0)
    hi = float(vmax) if vmax is not None else (float(x[finite].max()) if finite.any() else 1.0)
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(x)
    t = np.where(finite, t, 0.0) * (len(_COLOR_STOPS) - 1)
    i = np.minimum(t.astype(np.int64), len(_COLOR_STOPS) - 2)
    w = (t - i)[:, None]
    rgb = (1.0 - w) * _COLOR_STOPS[i] + w * _COLOR_STOPS[i + 1]  # (V, 3)
    out = np.empty((len(x), 4), dtype=np.uint8)
    out[:, :3] = np.round(rgb).astype(np.uint8)
    out[:, 3] = 255
    out[~finite] = _NAN_COLOR
    return out


@dataclass(eq=False)
class Mesh:
    """A triangle mesh; arrays are coerced to float32 vertices / int64 faces on construction."""

    vertices: np.ndarray
    """(V, 3) float32 positions."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices, counter-clockwise seen from outside."""
    vertex_normals: np.ndarray | None = None
    """(V, 3) float32 unit outward normals, or None."""
    vertex_colors: np.ndarray | None = None
    """(V, 4) uint8 RGBA, or None."""
    _topology: TopologyFacts | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(np.asarray(self.vertices, dtype=np.float32).reshape(-1, 3))
        faces = np.asarray(self.faces)
        if faces.size and not np.issubdtype(faces.dtype, np.integer):
            raise TypeError(f"faces must be integer indices, got {faces.dtype}")
        self.faces = np.ascontiguousarray(faces.astype(np.int64).reshape(-1, 3))
        n = len(self.vertices)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ValueError(f"face indices out of range for {n} vertices")
        if self.vertex_normals is not None:
            self.vertex_normals = np.asarray(self.vertex_normals, dtype=np.float32).reshape(-1, 3)
            if len(self.vertex_normals) != n:
                raise ValueError(f"{len(self.vertex_normals)} normals for {n} vertices")
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.ndim == 2 and c.shape[1] == 3:
                c = np.concatenate([c, np.full((len(c), 1), 255, dtype=c.dtype)], axis=1)
            self.vertex_colors = c.astype(np.uint8).reshape(-1, 4)
            if len(self.vertex_colors) != n:
                raise ValueError(f"{len(self.vertex_colors)} colours for {n} vertices")

    @classmethod
    def empty(cls) -> Mesh:
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))

    @property
    def is_empty(self) -> bool:
        """No triangles (a mesh of isolated vertices is empty too)."""
        return len(self.faces) == 0

    @property
    def topology(self) -> TopologyFacts:
        """Genus, components, watertightness (computed once; meshes are not mutated in place)."""
        if self._topology is None:
            self._topology = topology_facts(self.vertices, self.faces)
        return self._topology

    def transformed(self, scale: float, offset: np.ndarray | tuple[float, ...] = (0.0, 0.0, 0.0)) -> Mesh:
        """``v * scale + offset`` (e.g. model units -> world meters); normals unchanged, so scale > 0."""
        if not scale > 0:
            raise ValueError(f"scale must be > 0 to keep normals and winding, got {scale}")
        v = self.vertices.astype(np.float64) * float(scale) + np.asarray(offset, dtype=np.float64)
        return Mesh(v, self.faces, self.vertex_normals, self.vertex_colors)

    def rotated(self, rotation: np.ndarray) -> Mesh:
        """``v -> R v`` for a proper rotation ``R`` (3, 3): vertices and normals turned, winding kept."""
        r = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        if not (np.allclose(r.T @ r, np.eye(3), atol=1e-5) and np.linalg.det(r) > 0):
            raise ValueError("rotation must be orthonormal with determinant +1")
        n = None if self.vertex_normals is None else self.vertex_normals.astype(np.float64) @ r.T
        return Mesh(self.vertices.astype(np.float64) @ r.T, self.faces, n, self.vertex_colors)

    def colored_by(self, values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> Mesh:
        """A copy coloured per vertex from blue (``vmin``) to red (``vmax``), e.g. an error heat map."""
        values = np.asarray(values).reshape(-1)
        if len(values) != len(self.vertices):
            raise ValueError(f"{len(values)} values for {len(self.vertices)} vertices")
        return replace(self, vertex_colors=error_colors(values, vmin, vmax))

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, 3) float32 points uniformly distributed over the surface area (for Chamfer / F-score)."""
        if self.is_empty:
            raise EmptyMeshError("cannot sample points on a mesh without faces")
        rng = np.random.default_rng(seed)
        tri = self.vertices.astype(np.float64)[self.faces]  # (F, 3, 3)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        if not area.sum() > 0:
            raise EmptyMeshError("cannot sample points on a mesh of zero area")
        idx = rng.choice(len(area), size=n, p=area / area.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1.0  # fold the unit square onto the triangle
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        t = tri[idx]  # (n, 3, 3)
        p = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return p.astype(np.float32)

    # ---- exchange -------------------------------------------------------------------------------------

    def to_trimesh(self) -> trimesh.Trimesh:
        """A trimesh view for export or inspection; process=False keeps vertices, order and normals."""
        return trimesh.Trimesh(
            vertices=self.vertices,
            faces=self.faces,
            vertex_normals=self.vertex_normals,
            vertex_colors=self.vertex_colors,
            process=False,
            validate=False,
        )

    def to_bytes(self, format: str) -> bytes:
        """Serialise as ``glb``, binary ``ply`` or ``obj`` (an empty mesh gives a valid empty file)."""
        fmt = format.lower().lstrip(".")
        if fmt not in FORMATS:
            raise ValueError(f"unknown mesh format {format!r}; expected one of {FORMATS}")
        tm = self.to_trimesh()
        normals = self.vertex_normals is not None
        if fmt == "glb":
            return trimesh.exchange.gltf.export_glb(trimesh.Scene(tm), include_normals=normals)
        if fmt == "ply":
            return trimesh.exchange.ply.export_ply(tm, encoding="binary", vertex_normal=normals)
        if len(self.vertices) == 0:
            return b"# empty mesh\n"  # trimesh would write a malformed "v" / "f" pair here
        text = trimesh.exchange.obj.export_obj(
            tm, include_normals=normals, include_color=True, include_texture=False
        )
        return text.encode("utf-8")

    def to_glb(self) -> bytes:
        return self.to_bytes("glb")

    @classmethod
    def from_bytes(cls, data: bytes, format: str) -> Mesh:
        """Load bytes written by ``to_bytes`` (or any single-mesh file trimesh reads) without processing."""
        loaded = load_trimesh(data, format)
        if len(loaded.vertices) == 0:
            return cls.empty()
        # Only normals that came from the file: asking trimesh for vertex_normals would compute them.
        normals = loaded.vertex_normals if "vertex_normals" in loaded._cache else None
        colors = None
        if loaded.visual is not None and loaded.visual.kind == "vertex":
            colors = np.asarray(loaded.visual.vertex_colors)
        return cls(np.asarray(loaded.vertices), np.asarray(loaded.faces), normals, colors)


def load_trimesh(data: bytes, format: str) -> trimesh.Trimesh:
    """GLB / PLY / OBJ bytes -> one ``trimesh.Trimesh``, unprocessed (vertex order and the file's normals
    kept): a scene's meshes are placed by their node transforms and concatenated, an empty file gives an
    empty mesh and a point cloud a mesh without faces. The one reader of mesh files (``Mesh.from_bytes``,
    the client's ``as_trimesh``)."""
    fmt = format.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown mesh format {format!r}; expected one of {FORMATS}")
    loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, maintain_order=True)
    if isinstance(loaded, trimesh.Scene):
        # Scene.dump() would drop the normals read from the file, so place each geometry ourselves.
        geoms = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            g = loaded.geometry[name]
            if not isinstance(g, trimesh.Trimesh):
                continue
            if not np.allclose(transform, np.eye(4)):
                g = g.copy()
                g.apply_transform(transform)
            geoms.append(g)
        if not geoms:
            return trimesh.Trimesh()
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):  # a point cloud: vertices without faces
        points = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3)))).reshape(-1, 3)
        return trimesh.Trimesh(vertices=points, process=False)
    return loaded
