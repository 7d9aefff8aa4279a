"""Sliding windows of partial observations with the complete target of the window's last frame.

A window ending at frame t holds the T partial observations of frames t-T+1 .. t (each brought to a
fixed point count) and the complete cloud of frame t with its normals and the band's centerline (the
INR-DOM skeleton loss needs it). Items are numpy dicts, deterministic given (seed, index), so the
same index gives the same sample in every epoch, worker and process: training draws fresh
augmentations by passing a different ``epoch``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parco.model.data.dataset import BandDataset, Sequence
from parco.model.data.observe import MaskingConfig, mask_augment
from parco.core.frames import NO_DEAD_ZONE, SCALE_BOUNDS, observation_anchor, observation_scale
from parco.core.sampling import cap, fixed_count


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut and what each sample holds."""

    window: int = 4
    """T: frames per window."""
    points_per_frame: int = 512
    """Points per partial observation fed to the encoder (``DataConfig.points_per_frame``)."""
    surface_points: int = 2048
    """Complete-cloud points per target (subset of the stored cloud)."""
    observation: str = "masking"
    """'masking' (the paper's augmentation), 'camera' (the dataset's depth cameras) or 'mixed' (per
    window, the camera with probability ``camera_share``, else masking)."""
    camera_share: float = 0.5
    """Share of camera windows when ``observation == 'mixed'``."""
    canonical: bool = False
    """Centre the window on ``observation_anchor`` of its newest observation (the engine's canonical
    frame) and drop points outside the model domain around it (the dataset frame's ``half_extent``),
    as the engine does."""
    anchor_jitter: float = 0.0
    """Training only: move that centre by a uniform offset in a ball of this radius (model units), so
    the network tolerates a streaming session keeping its anchor while the band moves a little."""
    rotate_any: bool = False
    """Turn the whole window by a uniformly random 3D rotation (before anchoring)."""
    sparse_share: float = 0.0
    """Training only: share of camera windows thinned to a sparse view, every cloud of the window
    keeping a uniform subset of one point count drawn log-uniformly in ``sparse_points`` (as a
    coarser or farther camera's capped cloud; the count is per window, as a camera's cap is per
    episode). Thinning happens on the raw clouds, before the anchor and the crop, like the cap."""
    sparse_points: tuple[int, int] = (50, 400)
    """Range of that point count (inclusive)."""
    scale_reference: float = 0.0
    """With ``canonical``: divide the window (targets included) by ``observation_scale`` of its newest
    cropped observation against this reference size (model units); 0: no scale frame."""
    scale_bounds: tuple[float, float] = SCALE_BOUNDS
    """The range that scale is kept in."""
    scale_dead_zone: tuple[float, float] = NO_DEAD_ZONE
    """Measured sizes (over the reference) shown as sent; (1, 1): none."""
    scale_power: float = 1.0
    """The partial frame's power (``observation_scale``'s ``power``); 1: the full frame."""
    stride: int = 1
    """Step between consecutive window ends."""
    min_obs_points: int = 16
    """A frame seeing fewer points reuses the nearest earlier frame that saw enough."""
    masking: MaskingConfig = MaskingConfig()
    """Augmentation parameters (paper values)."""
    rotate: bool = False
    """Turn the whole window by a random angle about the vertical (model z) axis through the origin."""
    mirror: bool = False
    """Mirror the whole window through the vertical x = 0 plane with probability 1/2."""


class WindowDataset:
    """Windows over the given sequences of a :class:`BandDataset`."""

    def __init__(
        self,
        data: BandDataset,
        split: str,
        cfg: WindowConfig = WindowConfig(),
        seed: int = 0,
        frames: slice | None = None,
    ):
        if cfg.observation not in ("masking", "camera", "mixed"):
            raise ValueError(f"observation must be 'masking', 'camera' or 'mixed', got {cfg.observation!r}")
        self.data = data
        self.cfg = cfg
        self.seed = seed
        self.epoch = 0
        self.sequences: list[Sequence] = data.split(split)
        if not self.sequences:
            raise ValueError(f"split {split!r} has no sequences")
        if cfg.observation in ("camera", "mixed") and not all(s.has_camera for s in self.sequences):
            raise ValueError(f"split {split!r} lacks camera observations")
        ends = []
        for s in self.sequences:
            t = np.arange(cfg.window - 1, len(s), cfg.stride)
            if frames is not None:
                t = t[frames]
            ends.append(np.stack([np.full_like(t, s.index), t], axis=1))
        self.index = np.concatenate(ends)  # (W, 2): sequence index, last frame
        self._by_index = {s.index: s for s in self.sequences}

    def __len__(self) -> int:
        return len(self.index)

    def observation(self, seq: Sequence, f: int, rng: np.random.Generator, kind: str | None = None) -> np.ndarray:
        """The raw partial cloud of frame ``f`` in model units (M, 3)."""
        if (kind or self.cfg.observation) == "camera":
            return self.data.frame.to_model(seq.camera_points(f))
        pts, nrm = seq.surface(f)
        return mask_augment(pts, nrm, rng, self.cfg.masking).points

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if self.cfg.canonical or self.cfg.rotate_any or self.cfg.sparse_share or self.cfg.observation == "mixed":
            return self._canonical_item(i)
        si, t = (int(v) for v in self.index[i])
        seq = self._by_index[si]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        obs = []
        last_good = None
        for f in range(t - self.cfg.window + 1, t + 1):
            pts = self.observation(seq, f, rng)
            if len(pts) >= self.cfg.min_obs_points:
                last_good = pts
            elif last_good is not None:
                pts = last_good
            else:  # nothing usable yet: look back before the window
                g = f - 1
                while len(pts) < self.cfg.min_obs_points and g >= 0:
                    pts = self.observation(seq, g, rng)
                    g -= 1
            obs.append(fixed_count(pts, self.cfg.points_per_frame, rng))
        surf, nrm = seq.surface(t)
        pick = rng.choice(len(surf), size=min(self.cfg.surface_points, len(surf)), replace=False)
        tube = seq.tube(t)
        item = {
            "observations": np.stack(obs).astype(np.float32),  # (T, N, 3)
            "surface_points": surf[pick],  # (S, 3)
            "surface_normals": nrm[pick],  # (S, 3)
            "centerline": tube.points.astype(np.float32),  # (M, 3)
            "centerline_radii": tube.radii.astype(np.float32),  # (M,)
            "sequence": np.int64(si),
            "frame": np.int64(t),
        }
        if self.cfg.rotate or self.cfg.mirror:
            item = symmetry_transform(item, self._symmetry(rng))
        return item

    def _canonical_item(self, i: int) -> dict[str, np.ndarray]:
        """A window as the engine sees one: raw clouds (optionally turned by a random rotation),
        centred on the newest cloud's anchor, cropped to the domain, brought to the point count.

        Everything (observations, target cloud, normals, centerline) is moved by the same rigid
        motion, and with a scale frame (``scale_reference``) divided by the same scale, so the targets
        stay exact. ``centre`` records the anchor in the dataset's model units, ``rotation`` the turn
        and ``scale`` the scale (1 without a scale frame), so a sample maps back:
        x_dataset = R^T (scale x + centre)."""
        cfg = self.cfg
        si, t = (int(v) for v in self.index[i])
        seq = self._by_index[si]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        kind = cfg.observation
        if kind == "mixed":
            kind = "camera" if rng.random() < cfg.camera_share else "masking"
        r = random_rotation(rng) if cfg.rotate_any else np.eye(3)
        raw = [self.observation(seq, f, rng, kind) @ r.T for f in range(t - cfg.window + 1, t + 1)]
        g = t - cfg.window
        while len(raw[-1]) < cfg.min_obs_points and g >= 0:  # the newest frame must anchor the window
            raw[-1] = self.observation(seq, g, rng, kind) @ r.T
            g -= 1
        if kind == "camera" and cfg.sparse_share > 0:  # its own stream: the rest of the window is unchanged
            thin = np.random.default_rng([self.seed, self.epoch, i, 1])
            if thin.random() < cfg.sparse_share:
                raw = thin_clouds(raw, cfg.sparse_points, thin)
        centre = observation_anchor(raw[-1]) if cfg.canonical and len(raw[-1]) else np.zeros(3)
        if cfg.anchor_jitter > 0:
            v = rng.normal(size=3)
            centre = centre + v / np.linalg.norm(v) * cfg.anchor_jitter * rng.uniform() ** (1 / 3)
        h = self.data.frame.half_extent
        clouds = [pts - centre for pts in raw]
        if cfg.canonical:
            clouds = [p[np.all(np.abs(p) <= h, axis=1)] for p in clouds]
        scale = 1.0
        if cfg.canonical and len(clouds[-1]):
            scale = observation_scale(
                clouds[-1], cfg.scale_reference, cfg.scale_bounds, cfg.scale_dead_zone, cfg.scale_power
            )
        if scale != 1.0:  # the engine's ``rescaled_window``: divided, then cropped again
            clouds = [p / scale for p in clouds]
            clouds = [p[np.all(np.abs(p) <= h, axis=1)] for p in clouds]
        obs, last_good = [], None
        for pts in clouds:
            if len(pts) >= cfg.min_obs_points:
                last_good = pts
            elif last_good is not None:
                pts = last_good
            elif not len(pts):
                pts = np.zeros((1, 3))  # nothing seen at all: the encoder gets one point at the anchor
            obs.append(fixed_count(pts, cfg.points_per_frame, rng))
        # Frames before the first usable one repeat it (the engine's windows only hold usable frames).
        first = next((k for k, o in enumerate(obs) if len(np.unique(o, axis=0)) >= cfg.min_obs_points), None)
        if first:
            obs[:first] = [obs[first]] * first
        surf, nrm = seq.surface(t)
        pick = rng.choice(len(surf), size=min(cfg.surface_points, len(surf)), replace=False)
        tube = seq.tube(t)
        return {
            "observations": np.stack(obs).astype(np.float32),  # (T, N, 3)
            "surface_points": ((surf[pick] @ r.T - centre) / scale).astype(np.float32),  # (S, 3)
            "surface_normals": (nrm[pick] @ r.T).astype(np.float32),  # (S, 3)
            "centerline": ((tube.points @ r.T - centre) / scale).astype(np.float32),  # (M, 3)
            "centerline_radii": (tube.radii / scale).astype(np.float32),  # (M,)
            "sequence": np.int64(si),
            "frame": np.int64(t),
            "centre": centre.astype(np.float32),  # (3,) dataset model units (after the rotation)
            "rotation": r.astype(np.float32),  # (3, 3)
            "scale": np.float32(scale),
            "camera": np.bool_(kind == "camera"),
        }

    def _symmetry(self, rng: np.random.Generator) -> np.ndarray:
        """A random 3x3 orthogonal map that keeps the table plane and the up axis (drawn last, so
        windows without it are identical to those of a config that never had it)."""
        m = np.eye(3)
        if self.cfg.rotate:
            a = rng.uniform(0.0, 2.0 * np.pi)
            m = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        if self.cfg.mirror and rng.random() < 0.5:
            m = m @ np.diag([-1.0, 1.0, 1.0])
        return m


def thin_clouds(clouds: list[np.ndarray], points: tuple[int, int], rng: np.random.Generator) -> list[np.ndarray]:
    """Each cloud cut to a uniform subset (in its stored order) of one count drawn log-uniformly in
    ``points``; clouds already that small stay whole."""
    lo, hi = points
    n = int(round(np.exp(rng.uniform(np.log(lo), np.log(hi)))))
    return [cap(c, n, rng) for c in clouds]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix uniform on SO(3) (a normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def symmetry_transform(item: dict[str, np.ndarray], m: np.ndarray) -> dict[str, np.ndarray]:
    """Apply an orthogonal map ``m`` to every point and direction of a window sample.

    Distances are preserved, so the targets stay exact: the SDF of the moved band at a moved point
    equals the original SDF, and the normals (the SDF gradient) move with the same map."""
    out = dict(item)
    for key in ("observations", "surface_points", "surface_normals", "centerline"):
        out[key] = (item[key] @ m.T).astype(item[key].dtype)
    return out
