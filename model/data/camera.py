"""The fixed external depth camera that produces the evaluation observations.

A pinhole depth sensor (quarter-resolution Kinect-like by default) on a fixed look-at pose above the
table. One ray per pixel is sphere traced against the band's exact tube; a pixel yields a point only
if that first hit is not hidden by a gripper body (z-buffer visibility), and its depth gets axial
Gaussian noise that grows with depth, as a structured-light sensor's does. World units are meters.

Visibility is decided in two traces that together equal tracing the union of band and grippers: the
band is traced inside its bounding box only (the expensive SDF), then only the rays that hit it are
traced against the cheap gripper primitives from the eye up to that hit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from parco.model.data.gripper import DEFAULT_GRIPPER, GripperSpec, grippers_sdf
from parco.core.sampling import cap_index
from parco.core.tube import Tube

_HIT, _MISS, _UNRESOLVED = 1, 2, 0


def sphere_trace(
    sdf: Callable[[np.ndarray], np.ndarray],
    origin: np.ndarray,
    dirs: np.ndarray,
    t0: np.ndarray,
    t1: np.ndarray,
    tol: float,
    max_iter: int,
) -> tuple[np.ndarray, np.ndarray]:
    """March rays ``origin + t dirs`` (unit dirs (K, 3)) from t0 to t1 (K,) by a lower-bound SDF.

    Returns the final t (K,) and a status (K,): 1 hit (SDF below ``tol``), 2 left [t0, t1], 0 still
    unresolved after ``max_iter`` steps (grazing rays). Finished rays leave the active set.
    """
    t = np.array(t0, dtype=np.float64)
    status = np.full(len(t), _UNRESOLVED, dtype=np.int8)
    status[t >= t1] = _MISS
    active = np.flatnonzero(status == _UNRESOLVED)
    for _ in range(max_iter):
        if not len(active):
            break
        d = sdf(origin + t[active, None] * dirs[active])  # (A,)
        hit = d < tol
        t_next = t[active] + np.maximum(d, 0.0)
        miss = ~hit & (t_next >= t1[active])
        status[active[hit]] = _HIT
        status[active[miss]] = _MISS
        t[active[~hit]] = t_next[~hit]
        active = active[~(hit | miss)]
    return t, status


@dataclass(frozen=True)
class DepthCamera:
    """A fixed pinhole depth camera (OpenCV axes: x right, y down, z forward), world meters."""

    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    fx: float = 262.5
    """Focal length along u, pixels (a Kinect's 525 at quarter resolution)."""
    fy: float = 262.5
    """Focal length along v, pixels."""
    cx: float = 159.5
    """Principal point u, pixels (pixel centers at integer coordinates)."""
    cy: float = 119.5
    """Principal point v, pixels."""
    eye: tuple[float, float, float] = (0.45, -0.55, 0.55)
    """Camera center, world meters: in front of and above the table, looking down at about 35 degrees."""
    target: tuple[float, float, float] = (0.0, 0.0, 0.1)
    """World point on the optical axis."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World direction that appears up in the image."""
    noise_base: float = 0.0012
    """Axial depth noise std at ``noise_ref_depth``, meters."""
    noise_quad: float = 0.0019
    """Growth of the noise std with (depth - noise_ref_depth)^2, 1/m (Kinect-like)."""
    noise_ref_depth: float = 0.4
    """Depth at which the noise std is smallest, meters."""
    dropout: float = 0.0
    """Probability that a valid pixel returns nothing anyway."""
    min_depth: float = 0.4
    """Nearest measurable depth, meters (closer surfaces return nothing)."""
    max_depth: float = 3.0
    """Farthest measurable depth, meters."""
    table_z: float | None = 0.0
    """Height of the table plane that ends every ray (None: no table)."""
    hit_tol: float = 2e-4
    """Sphere-tracing hit tolerance, meters."""
    max_iter: int = 96
    """Sphere-tracing step limit; rays still unresolved then (grazing) return nothing."""
    trace_band: float = 0.003
    """Distance below which the band's SDF is evaluated exactly (a cheap lower bound farther away)."""

    # --- pose and projection ------------------------------------------------------------------

    @property
    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation (3, 3): columns are the camera's x (right), y (down), z (forward)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (self.eye, self.target, self.up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        norm = np.linalg.norm(right)
        if norm < 1e-9:
            raise ValueError("camera 'up' is parallel to the viewing direction")
        right /= norm
        return np.stack([right, np.cross(forward, right), forward], axis=1)

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(..., 3) world meters -> camera coordinates (z = depth)."""
        return (np.asarray(points_world, dtype=np.float64) - np.asarray(self.eye)) @ self.rotation

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates u, v and depth (...,) of world points (..., 3); u, v integers at centers."""
        pc = self.to_camera(points_world)
        z = pc[..., 2]
        return self.fx * pc[..., 0] / z + self.cx, self.fy * pc[..., 1] / z + self.cy, z

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """World directions (K, 3) through flat pixel indices (K,), scaled to unit depth (camera z = 1)."""
        v, u = np.divmod(np.asarray(pixels), self.width)
        d_cam = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(len(u))], axis=1)
        return d_cam @ self.rotation.T

    def ray_directions(self) -> np.ndarray:
        """Unit world directions (H, W, 3) of every pixel's ray."""
        d = self.pixel_rays(np.arange(self.width * self.height))
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).reshape(self.height, self.width, 3)

    def depth_sigma(self, depth: np.ndarray) -> np.ndarray:
        """Axial noise std (meters) at the given depths (meters)."""
        return self.noise_base + self.noise_quad * (np.asarray(depth) - self.noise_ref_depth) ** 2

    def noiseless(self) -> DepthCamera:
        """The same camera without depth noise or dropout (for exact checks)."""
        return replace(self, noise_base=0.0, noise_quad=0.0, dropout=0.0)

    # --- observation --------------------------------------------------------------------------

    def _band_pixels(self, tube: Tube, margin: float) -> np.ndarray:
        """Flat indices of the pixels whose rays can reach the tube: the union of the image boxes of
        cubes around every dense centerline point (each cube contains the tube near that point)."""
        a, b, ra, rb = tube.segments
        half = np.maximum(ra, rb) + 0.5 * np.linalg.norm(b - a, axis=1) + margin  # (M,)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        cubes = tube.points[:, None, :] + half[:, None, None] * corners  # (M, 8, 3)
        u, v, z = self.project(cubes)
        if np.any(z <= 0):
            raise ValueError("the band reaches behind the camera")
        u0 = np.clip(np.floor(u.min(axis=1)).astype(int), 0, self.width)
        u1 = np.clip(np.ceil(u.max(axis=1)).astype(int) + 1, 0, self.width)
        v0 = np.clip(np.floor(v.min(axis=1)).astype(int), 0, self.height)
        v1 = np.clip(np.ceil(v.max(axis=1)).astype(int) + 1, 0, self.height)
        mask = np.zeros((self.height, self.width), dtype=bool)
        for i in range(len(u0)):
            mask[v0[i] : v1[i], u0[i] : u1[i]] = True
        return np.flatnonzero(mask)

    def _slab(self, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit t (K,) of unit rays from the eye through the box [lo, hi]."""
        eye = np.asarray(self.eye, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            ta, tb = (lo - eye) * inv, (hi - eye) * inv  # (K, 3)
        t_in = np.nan_to_num(np.minimum(ta, tb), nan=-np.inf).max(axis=1)
        t_out = np.nan_to_num(np.maximum(ta, tb), nan=np.inf).min(axis=1)
        return np.maximum(t_in, 0.0), t_out

    def trace(
        self,
        tube: Tube,
        gripper_positions: np.ndarray,
        gripper_rotations: np.ndarray,
        gripper_spec: GripperSpec = DEFAULT_GRIPPER,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free visible band pixels: flat pixel indices (K,) ascending and their depths (K,) m."""
        eye = np.asarray(self.eye, dtype=np.float64)
        pixels = self._band_pixels(tube, margin=1e-3)
        rays = self.pixel_rays(pixels)  # (K, 3), camera z = 1
        ray_len = np.linalg.norm(rays, axis=1)
        dirs = rays / ray_len[:, None]
        r_max = float(tube.radii.max())
        lo, hi = tube.points.min(axis=0) - r_max - 1e-3, tube.points.max(axis=0) + r_max + 1e-3
        t0, t1 = self._slab(dirs, lo, hi)
        if self.table_z is not None:
            # Rays end on the table: nothing under it is seen.
            with np.errstate(divide="ignore"):
                t_table = np.where(dirs[:, 2] < 0, (self.table_z - eye[2]) / dirs[:, 2], np.inf)
            t1 = np.minimum(t1, t_table)
        t, status = sphere_trace(
            lambda p: tube.sdf(p, band=self.trace_band), eye, dirs, t0, t1, self.hit_tol, self.max_iter
        )
        hit = status == _HIT
        pixels, dirs, t, ray_len = pixels[hit], dirs[hit], t[hit], ray_len[hit]

        # Occlusion: does the segment eye -> hit touch a gripper first?
        positions = np.asarray(gripper_positions, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(gripper_rotations, dtype=np.float64).reshape(-1, 3, 3)
        visible = np.ones(len(t), dtype=bool)
        if len(positions) and len(t):
            c_local, radius = gripper_spec.bounding_sphere()
            t_end = t - self.hit_tol
            near = np.zeros(len(t), dtype=bool)
            for pos, rot in zip(positions, rotations, strict=True):
                c = pos + rot @ c_local
                s = np.clip((c - eye) @ dirs.T, 0.0, t_end)  # closest approach along each segment
                near |= np.linalg.norm(eye + s[:, None] * dirs - c, axis=1) < radius + self.hit_tol
            idx = np.flatnonzero(near)
            if len(idx):
                _, g_status = sphere_trace(
                    lambda p: grippers_sdf(p, positions, rotations, gripper_spec),
                    eye,
                    dirs[idx],
                    np.zeros(len(idx)),
                    t_end[idx],
                    self.hit_tol,
                    self.max_iter,
                )
                # A hit or an unresolved (grazing) ray both count as hidden.
                visible[idx] = g_status == _MISS
        return pixels[visible], (t / ray_len)[visible]

    def observe(
        self,
        tube: Tube,
        gripper_positions: np.ndarray,
        gripper_rotations: np.ndarray,
        rng: np.random.Generator,
        gripper_spec: GripperSpec = DEFAULT_GRIPPER,
        max_points: int | None = None,
    ) -> np.ndarray:
        """One depth frame's band points (M, 3) float32, world meters, in pixel order.

        Only pixels whose first hit is the band return a point (grippers occlude, the table ends
        rays); each depth gets N(0, depth_sigma(depth)^2) noise along the pixel's ray, pixels drop out
        with probability ``dropout``, depths outside [min_depth, max_depth] are lost, and at most
        ``max_points`` survivors are kept (uniformly, without replacement).
        """
        pixels, depth = self.trace(tube, gripper_positions, gripper_rotations, gripper_spec)
        if self.dropout > 0:
            keep = rng.random(len(depth)) >= self.dropout
            pixels, depth = pixels[keep], depth[keep]
        if self.noise_base > 0 or self.noise_quad > 0:
            depth = depth + self.depth_sigma(depth) * rng.standard_normal(len(depth))
        ok = (depth >= self.min_depth) & (depth <= self.max_depth)
        pixels, depth = pixels[ok], depth[ok]
        if max_points is not None and len(depth) > max_points:
            keep = cap_index(len(depth), max_points, rng)
            pixels, depth = pixels[keep], depth[keep]
        points = np.asarray(self.eye) + self.pixel_rays(pixels) * depth[:, None]
        return points.astype(np.float32)

    # --- storage ------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("eye", "target", "up"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DepthCamera:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DepthCamera fields: {sorted(unknown)}")
        kw = dict(d)
        for key in ("eye", "target", "up"):
            if key in kw:
                kw[key] = tuple(float(v) for v in kw[key])
        return cls(**kw)


DEFAULT_CAMERA = DepthCamera()
