"""The band's exact geometry: a closed tube of varying radius around a smooth centerline.

The surface is defined as the boundary of the union of round cones (the convex hull of two spheres)
along a densified centerline: the rod's nodes are interpolated by a periodic cubic spline, sampled
``densify`` times per rod edge, and each dense segment carries linearly interpolated radii. Its signed
distance is exact outside the tube and inside it away from self-contact overlaps (where the minimum of
the parts' distances is a lower bound in magnitude, with the right sign). Everything is vectorised;
a KD-tree over segment midpoints keeps each query to a few candidate segments.

Units are whatever the inputs use (meters in the simulator, model units for training and meshing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree


def round_cone_sdf(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: np.ndarray, rb: np.ndarray, grad: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Exact signed distance from points ``p`` (..., 3) to round cones (a, ra) -> (b, rb) (..., 3)/(...).

    The round cone is the convex hull of the sphere of radius ``ra`` at ``a`` and ``rb`` at ``b``
    (requires |ra - rb| < |b - a|). In the plane of the axis and the point, with y along the axis from
    ``a`` and x the distance from it, the side is the line with unit normal (cos phi, sin phi),
    sin phi = (ra - rb) / |b - a|, touching both spheres; a point whose foot on that line falls before
    the tangent point of sphere a (or past that of sphere b) is nearest to that sphere.
    With ``grad``, also the unit gradient (..., 3).
    """
    ba = b - a
    length = np.sqrt(np.sum(ba * ba, axis=-1))
    e = ba / length[..., None]
    pa = p - a
    y = np.sum(pa * e, axis=-1)
    w = pa - y[..., None] * e
    x = np.sqrt(np.sum(w * w, axis=-1))
    sin_phi = (ra - rb) / length
    cos_phi = np.sqrt(1.0 - sin_phi * sin_phi)
    s = y * cos_phi - x * sin_phi  # position of the foot along the side line; tangent points at 0, L cos
    pb = p - b
    dist_a = np.sqrt(np.sum(pa * pa, axis=-1))
    dist_b = np.sqrt(np.sum(pb * pb, axis=-1))
    near_a, near_b = s < 0.0, s > length * cos_phi
    d = np.where(near_a, dist_a - ra, np.where(near_b, dist_b - rb, x * cos_phi + y * sin_phi - ra))
    if not grad:
        return d
    u = w / np.maximum(x, 1e-300)[..., None]
    g_side = cos_phi[..., None] * u + sin_phi[..., None] * e
    g = np.where(
        near_a[..., None],
        pa / np.maximum(dist_a, 1e-300)[..., None],
        np.where(near_b[..., None], pb / np.maximum(dist_b, 1e-300)[..., None], g_side),
    )
    return d, g


@dataclass(frozen=True)
class Tube:
    """A closed tube: dense centerline samples ``points`` (M, 3) and radii ``radii`` (M,)."""

    points: np.ndarray
    radii: np.ndarray

    @classmethod
    def from_nodes(cls, nodes: np.ndarray, radii: np.ndarray, densify: int = 4) -> Tube:
        """Interpolate a closed rod's (N, 3) nodes and (N,) radii by a periodic cubic spline."""
        nodes = np.asarray(nodes, dtype=np.float64)
        radii = np.asarray(radii, dtype=np.float64)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or radii.shape != nodes.shape[:1]:
            raise ValueError(f"expected nodes (N, 3) and radii (N,), got {nodes.shape} and {radii.shape}")
        n = len(nodes)
        s = np.arange(n + 1, dtype=np.float64)
        spline = CubicSpline(s, np.vstack([nodes, nodes[:1]]), bc_type="periodic")
        rspline = CubicSpline(s, np.concatenate([radii, radii[:1]]), bc_type="periodic")
        t = np.arange(n * densify, dtype=np.float64) / densify
        return cls(points=spline(t), radii=rspline(t))

    @property
    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closed-loop segments (a, b, ra, rb), each (M, 3) or (M,)."""
        return self.points, np.roll(self.points, -1, axis=0), self.radii, np.roll(self.radii, -1)

    @property
    def length(self) -> float:
        """Length of the closed dense centerline."""
        a, b, _, _ = self.segments
        return float(np.linalg.norm(b - a, axis=1).sum())

    def _search(self) -> tuple[cKDTree, float]:
        a, b, ra, rb = self.segments
        reach = 0.5 * np.linalg.norm(b - a, axis=1).max() + max(ra.max(), rb.max())
        return cKDTree(0.5 * (a + b)), reach

    def _nearest(self, q: np.ndarray, band: float | None, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (Q,) and nearest segment (Q,; -1 where only a lower bound was computed)."""
        a, b, ra, rb = self.segments
        m = len(a)
        tree, reach = self._search()
        k = min(k, m)
        d = np.empty(len(q))
        seg = np.full(len(q), -1, dtype=np.int64)
        todo = np.arange(len(q))
        if band is not None:
            # Distance to a segment is at least |p - midpoint| - reach: far points need no more.
            d1, _ = tree.query(q, k=1)
            far = d1 - reach > band
            d[far] = d1[far] - reach
            todo = np.flatnonzero(~far)
        if len(todo):
            dk, idx = tree.query(q[todo], k=k)
            dk, idx = dk.reshape(len(todo), k), idx.reshape(len(todo), k)
            dc = round_cone_sdf(q[todo, None, :], a[idx], b[idx], ra[idx], rb[idx])  # (n, k)
            j = np.argmin(dc, axis=1)
            best = dc[np.arange(len(todo)), j]
            near_seg = idx[np.arange(len(todo)), j]
            # Segments beyond the k-th candidate are at least dk[:, -1] - reach away; where that does
            # not settle the minimum, fall back to all segments.
            unsure = best > dk[:, -1] - reach
            if unsure.any() and k < m:
                best[unsure], near_seg[unsure] = self._brute_force(q[todo[unsure]])
            d[todo], seg[todo] = best, near_seg
        return d, seg

    def sdf(self, points: np.ndarray, band: float | None = None, k: int = 12) -> np.ndarray:
        """Signed distance (Q,) at query points (Q, 3): negative inside.

        With ``band``, points provably farther than ``band`` from the surface get a cheap lower bound
        instead of the exact value (sign still exact), which is all that sphere tracing and meshing need.
        """
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return self._nearest(q, band, k)[0].reshape(np.shape(points)[:-1])

    def sdf_and_normal(self, points: np.ndarray, k: int = 12) -> tuple[np.ndarray, np.ndarray]:
        """Exact signed distance (Q,) and its unit gradient (Q, 3), the outward normal on the surface."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d, seg = self._nearest(q, None, k)
        a, b, ra, rb = self.segments
        _, g = round_cone_sdf(q, a[seg], b[seg], ra[seg], rb[seg], grad=True)
        return d, g

    def _brute_force(self, q: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        a, b, ra, rb = self.segments
        d = np.empty(len(q))
        seg = np.empty(len(q), dtype=np.int64)
        for i in range(0, len(q), chunk):
            dc = round_cone_sdf(q[i : i + chunk, None, :], a, b, ra, rb)
            seg[i : i + chunk] = np.argmin(dc, axis=1)
            d[i : i + chunk] = dc[np.arange(len(dc)), seg[i : i + chunk]]
        return d, seg

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` area-uniform points on the tube's surface (n, 3) and their outward unit normals (n, 3).

        Candidates are drawn uniformly in (arc length, angle) weighted by the smooth tube's area element
        r (1 - r kappa . u), where u is the radial direction; candidates buried in another part of the
        tube (self-contact) are rejected; survivors are projected onto the exact surface.
        """
        c, r = self.points, self.radii
        m = len(c)
        seg = np.roll(c, -1, axis=0) - c
        seg_len = np.linalg.norm(seg, axis=1)
        tangent = seg / seg_len[:, None]
        # Discrete curvature vector at each segment's midpoint (turning of the tangent per unit length).
        kappa = (np.roll(tangent, -1, axis=0) - np.roll(tangent, 1, axis=0)) / (
            np.roll(seg_len, -1) + np.roll(seg_len, 1)
        )[:, None]
        # Any orthonormal frame per segment will do: the angle is uniform.
        helper = np.where(np.abs(tangent[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        e1 = np.cross(tangent, helper)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(tangent, e1)
        r_mid = 0.5 * (r + np.roll(r, -1))
        seg_weight = seg_len * r_mid
        r_seg_max = np.maximum(r, np.roll(r, -1))
        # Bound on (area element) / (proposal density r_mid) so that acceptance stays <= 1.
        bound = float(((r_seg_max / r_mid) * (1.0 + r_seg_max * np.linalg.norm(kappa, axis=1))).max())
        pts: list[np.ndarray] = []
        nrm: list[np.ndarray] = []
        have = 0
        while have < n:
            n_cand = int(1.6 * (n - have)) + 64
            j = rng.choice(m, size=n_cand, p=seg_weight / seg_weight.sum())
            u = rng.random(n_cand)
            theta = rng.random(n_cand) * 2.0 * np.pi
            radial = np.cos(theta)[:, None] * e1[j] + np.sin(theta)[:, None] * e2[j]
            rad = r[j] + u * (np.roll(r, -1)[j] - r[j])
            area = rad * np.clip(1.0 - rad * np.sum(kappa[j] * radial, axis=1), 0.0, None)
            keep = rng.random(n_cand) * bound * r_mid[j] < area
            p = c[j] + u[:, None] * seg[j] + rad[:, None] * radial
            p, radial = p[keep], radial[keep]
            # Candidates lie on the spline's tube, within ~1e-3 r of the exact (polyline) surface;
            # anything deeper is buried in another part of the band (self-contact).
            tol = 2e-3 * float(r.mean())
            d, normal = self.sdf_and_normal(p)
            ok = d > -tol
            p, d, normal = p[ok], d[ok], normal[ok]
            p = p - d[:, None] * normal
            on = np.abs(self.sdf(p)) < 0.1 * tol  # projection lands exactly except at contact seams
            p, normal = p[on], normal[on]
            pts.append(p)
            nrm.append(normal)
            have += len(p)
        return np.concatenate(pts)[:n], np.concatenate(nrm)[:n]

    def transformed(self, scale: float, offset: np.ndarray) -> Tube:
        """The same tube under x -> (x - offset) / scale (e.g. world meters -> model units)."""
        return Tube(points=(self.points - np.asarray(offset)) / scale, radii=self.radii / scale)
