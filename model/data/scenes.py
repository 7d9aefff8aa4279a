"""Per-episode scene variation (dataset format v2): band size, pose, camera and stray points.

A v2 dataset is many short independent episodes. Each one draws, from its own seed, a ``Scene``:

- the band's size: the simulated default O-ring scaled as a whole by ``band_scale`` (a similarity, so
  the physics stays the tuned one) and its tube radius by a further ``tube_scale``;
- its pose: a tilt about a random horizontal axis, a turn about the vertical, a lift off the table
  and a shift across it, applied rigidly to the band and the grippers for the whole episode (a band
  held in the air, or lying on a tilted support);
- a depth camera of its own: look-at the band from any azimuth and an elevation from near-horizontal
  to top-down, at 0.35-1.2 m, with its own focal length, principal point and depth noise;
- what a real cloud carries besides the band: stray points (table remnants around the band and
  outliers in the view, 0-5 % of the cloud) and a cap on the point count (log-uniform, 50-20,000).

``SceneRanges`` presets: ``fixed`` (format v1's scene: default band on the table, the fixed camera,
no strays), ``broad`` (the training distribution and the in-distribution test suite) and
``shifted`` (outside it: tilts 45-70 degrees, sizes +-20-30 %, closer and farther cameras, sparser
clouds, a twist-heavy action mix). Everything is a pure function of the episode seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from parco.model.data.actions import ActionConfig, rotvec_matrix
from parco.model.data.camera import DepthCamera
from parco.core.sampling import cap

Range = tuple[float, float] | tuple[tuple[float, float], ...]
"""A uniform range (lo, hi), or a union of such ranges (one is picked at random, by its length)."""


def draw(rng: np.random.Generator, r: Range) -> float:
    """One value uniform over a range or a union of ranges."""
    if isinstance(r[0], int | float):
        lo, hi = float(r[0]), float(r[1])
        return lo if hi <= lo else float(rng.uniform(lo, hi))
    parts = [(float(a), float(b)) for a, b in r]
    w = np.array([max(b - a, 1e-12) for a, b in parts])
    a, b = parts[int(rng.choice(len(parts), p=w / w.sum()))]
    return float(rng.uniform(a, b))


@dataclass(frozen=True)
class SceneRanges:
    """Random ranges an episode's scene is drawn from (meters, degrees, model-free)."""

    name: str = "fixed"
    """Preset name, recorded in the dataset."""
    band_scale: Range = (1.0, 1.0)
    """Uniform scale of the whole band (centerline and tube) against the default O-ring."""
    tube_scale: Range = (1.0, 1.0)
    """Further factor on the tube radius."""
    tilt_deg: Range = (0.0, 0.0)
    """Tilt of the band and grippers about a random horizontal axis through the table origin."""
    lift: Range = (0.0, 0.0)
    """Height (m) the tilted scene is raised by."""
    shift: float = 0.0
    """Largest horizontal shift (m) of the scene, uniform in a disc."""
    warmup_frames: tuple[int, int] = (0, 0)
    """Frames simulated (and discarded) before the recorded ones: episodes start mid-manipulation."""
    action_shares: tuple[float, float, float] = ActionConfig().shares
    """Target frame shares of ELONGATE, BEND, TWIST."""
    camera: str = "fixed"
    """'fixed': the dataset's one camera for every episode; 'random': drawn per episode below."""
    azimuth_deg: Range = (0.0, 360.0)
    """Camera azimuth around the band."""
    elevation_deg: Range = (5.0, 89.0)
    """Camera elevation above the horizontal (89 = top-down)."""
    distance: Range = (0.35, 1.2)
    """Camera distance (m) from the band's mean centre."""
    focal_px: Range = (200.0, 340.0)
    """Focal length (pixels) of the 320 x 240 sensor (fields of view about 50-77 degrees)."""
    principal_jitter_px: float = 6.0
    """Largest offset of the principal point from the image centre (pixels)."""
    noise_mm: Range = (0.5, 3.0)
    """Depth-noise std at the sensor's best depth (mm); it grows with depth as the default's does."""
    max_points: Range = (50.0, 20000.0)
    """Cap on the cloud's point count, drawn log-uniformly (a sensor's resolution and cropping)."""
    stray_fraction: Range = (0.0, 0.05)
    """Stray points added, as a fraction of the band's points: 70 % table remnants, 30 % outliers."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneRanges:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SceneRanges fields: {sorted(unknown)}")
        kw = {}
        for k, v in d.items():
            if isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kw[k] = v
        return cls(**kw)


FIXED = SceneRanges()
BROAD = SceneRanges(
    name="broad",
    band_scale=(0.8, 1.2),
    tube_scale=(0.8, 1.2),
    tilt_deg=(0.0, 45.0),
    lift=(0.0, 0.10),
    shift=0.06,
    warmup_frames=(0, 900),
    camera="random",
)
SHIFTED = SceneRanges(
    name="shifted",
    band_scale=((0.7, 0.8), (1.2, 1.3)),
    tube_scale=((0.75, 0.8), (1.2, 1.25)),
    tilt_deg=(45.0, 70.0),
    lift=(0.0, 0.12),
    shift=0.08,
    warmup_frames=(0, 900),
    action_shares=(0.15, 0.2, 0.55),
    camera="random",
    distance=((0.28, 0.35), (1.2, 1.5)),
    max_points=(30.0, 400.0),
    stray_fraction=(0.0, 0.05),
)
SCENES: dict[str, SceneRanges] = {s.name: s for s in (FIXED, BROAD, SHIFTED)}


@dataclass
class Scene:
    """One episode's concrete scene (world meters)."""

    band_scale: float = 1.0
    tube_scale: float = 1.0
    rotation: list = field(default_factory=lambda: np.eye(3).tolist())
    """(3, 3) rigid rotation of band and grippers about the table origin."""
    translation: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """(3,) applied after the rotation, meters."""
    warmup_frames: int = 0
    camera: dict | None = None
    """The episode's ``DepthCamera`` (None: the dataset's fixed camera)."""
    max_points: int | None = None
    """Cap on the camera cloud's point count (None: no cap)."""
    stray_fraction: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Scene:
        return cls(**d)

    def apply(self, nodes: np.ndarray, radii: np.ndarray, gpos: np.ndarray, grot: np.ndarray):
        """Scale and move a simulated episode: nodes (F, N, 3), radii (F, N), gripper positions
        (F, G, 3) and rotations (F, G, 3, 3) -> the same, in this scene (float32)."""
        r = np.asarray(self.rotation, np.float64)
        t = np.asarray(self.translation, np.float64)
        s = self.band_scale
        nodes = (s * nodes.astype(np.float64)) @ r.T + t
        gpos = (s * gpos.astype(np.float64)) @ r.T + t
        grot = np.einsum("ij,fgjk->fgik", r, grot.astype(np.float64))
        radii = radii.astype(np.float64) * s * self.tube_scale
        return (a.astype(np.float32) for a in (nodes, radii, gpos, grot))

    def depth_camera(self, fixed: DepthCamera) -> DepthCamera:
        return fixed if self.camera is None else DepthCamera.from_dict(self.camera)


def _tilt_rotation(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """A tilt by ``tilt_deg`` about a random horizontal axis, after a random turn about z."""
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    a = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(a), np.sin(a), 0.0])
    return rotvec_matrix(axis * np.deg2rad(tilt_deg)) @ rotvec_matrix(np.array([0.0, 0.0, yaw]))


def draw_scene(ranges: SceneRanges, rng: np.random.Generator) -> Scene:
    """The pose part of an episode's scene (the camera needs the simulated band: ``draw_camera``)."""
    if ranges.name == "fixed" and ranges == FIXED:
        return Scene()
    rot = _tilt_rotation(rng, draw(rng, ranges.tilt_deg))
    rho, phi = ranges.shift * np.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * np.pi)
    trans = [rho * np.cos(phi), rho * np.sin(phi), draw(rng, ranges.lift)]
    lo, hi = ranges.warmup_frames
    return Scene(
        band_scale=draw(rng, ranges.band_scale),
        tube_scale=draw(rng, ranges.tube_scale),
        rotation=rot.tolist(),
        translation=[float(v) for v in trans],
        warmup_frames=int(rng.integers(lo, hi + 1)),
        stray_fraction=draw(rng, ranges.stray_fraction),
        max_points=int(round(np.exp(draw(rng, tuple(np.log(ranges.max_points)))))),
    )


def draw_camera(ranges: SceneRanges, nodes: np.ndarray, radii: np.ndarray, rng: np.random.Generator) -> dict:
    """A look-at depth camera for an episode whose (moved) band is ``nodes`` (F, N, 3) meters."""
    centre = nodes.reshape(-1, 3).mean(axis=0)
    reach = float(np.linalg.norm(nodes.reshape(-1, 3) - centre, axis=1).max() + radii.max())
    az, el = np.deg2rad(draw(rng, ranges.azimuth_deg)), np.deg2rad(draw(rng, ranges.elevation_deg))
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    # Never inside the band's reach: the nearest band point stays >= 10 cm in front of the sensor.
    dist = max(draw(rng, ranges.distance), reach + 0.10)
    target = centre + rng.normal(0.0, 0.01, 3)
    eye = target + dist * direction
    up = (1.0, 0.0, 0.0) if abs(direction[2]) > 0.999 else (0.0, 0.0, 1.0)
    f = draw(rng, ranges.focal_px)
    jit = ranges.principal_jitter_px
    sigma = 1e-3 * draw(rng, ranges.noise_mm)
    base = DepthCamera()
    cam = DepthCamera(
        fx=f,
        fy=f * float(rng.uniform(0.99, 1.01)),
        cx=159.5 + float(rng.uniform(-jit, jit)),
        cy=119.5 + float(rng.uniform(-jit, jit)),
        eye=tuple(float(v) for v in eye),
        target=tuple(float(v) for v in target),
        up=up,
        noise_base=sigma,
        noise_quad=base.noise_quad * sigma / base.noise_base,
        min_depth=0.1,
        max_depth=3.0,
        table_z=None,  # the camera sees the band from the support's side; strays add the table
    )
    return cam.to_dict()


def add_strays(
    cloud: np.ndarray,
    scene: Scene,
    camera: DepthCamera,
    nodes: np.ndarray,
    radii: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """The camera's band cloud (M, 3) plus table remnants and outliers, then the point-count cap.

    Table remnants lie on the scene's support plane (the table moved with the band) in a ring around
    the band's footprint that the band does not cover, with the camera's depth noise; outliers are
    uniform in a box around the band, in front of the camera. Both are kept only where they project
    into the image.
    """
    n_stray = int(round(scene.stray_fraction * len(cloud)))
    out = [cloud]
    if n_stray:
        r = np.asarray(scene.rotation)
        t = np.asarray(scene.translation)
        normal, origin = r[:, 2], t
        eye = np.asarray(camera.eye)
        centre = nodes.mean(axis=0)
        n_table = int(round(0.7 * n_stray))
        if n_table and (eye - origin) @ normal > 0:  # the camera is on the table's upper side
            foot = centre - ((centre - origin) @ normal) * normal
            a = rng.uniform(0.0, 2.0 * np.pi, 4 * n_table)
            rho = np.sqrt(rng.uniform(0.0, 1.0, 4 * n_table)) * 0.22
            pts = foot + rho[:, None] * (np.cos(a)[:, None] * r[:, 0] + np.sin(a)[:, None] * r[:, 1])
            # Not under the band: farther than its tube from the centerline's footprint.
            flat = nodes - ((nodes - origin) @ normal)[:, None] * normal
            d = np.linalg.norm(pts[:, None, :] - flat[None, :, :], axis=-1).min(axis=1)
            pts = pts[d > 1.2 * float(radii.max())][:n_table]
            ray = pts - eye
            depth = np.linalg.norm(ray, axis=1)
            noise = camera.depth_sigma(depth) * rng.standard_normal(len(pts))
            out.append(pts + ray / depth[:, None] * noise[:, None])
        n_out = n_stray - (len(out[1]) if len(out) > 1 else 0)
        if n_out > 0:
            out.append(centre + rng.uniform(-0.2, 0.2, (n_out, 3)))
    pts = np.concatenate(out).astype(np.float64)
    if len(pts) > len(cloud):
        u, v, z = camera.project(pts)
        seen = (z > camera.min_depth) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        seen[: len(cloud)] = True
        pts = pts[seen]
    if scene.max_points is not None:
        pts = cap(pts, scene.max_points, rng)
    return pts.astype(np.float32)
