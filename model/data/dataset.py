"""The on-disk rubber-band dataset: writing it (``generate``) and reading it (``BandDataset``).

Layout of a dataset folder (all arrays little-endian numpy files)::

    dataset.json            format name and version, the world->model frame, band, simulator and
                            camera parameters, generation settings, and per-sequence facts and stats
    seq_000/state.npz       the simulated state, world meters, F frames, N rod nodes, G = 2 grippers:
                              nodes (F, N, 3) f32, radii (F, N) f32, gripper_pos (F, G, 3) f32,
                              gripper_rot (F, G, 3, 3) f32, gripper_active (F, G) bool,
                              action (F,) i8 (0 settle, 1 elongate, 2 bend, 3 twist),
                              contacts (F,) i8 (self-contact regions; genus = 1 + contacts)
    seq_000/surface.npy     (F, S, 6) f16: the complete cloud P* per frame, S area-uniform samples,
                            columns x, y, z in MODEL units then the outward unit normal
    seq_000/camera_points.npy  (P, 3) f32 world meters: the fixed depth camera's partial clouds of
    seq_000/camera_offsets.npy (F + 1,) i64  all frames, concatenated; frame f is rows
                            offsets[f]:offsets[f + 1] (written for held-out sequences by default)

The last sequence is held out for validation; the others are for training. Everything is a pure
function of the generation settings and the seed.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.lib.format import open_memmap
from tqdm import tqdm

from model.data.band import DEFAULT_BAND, BandSpec
from model.data.camera import DepthCamera
from model.data.gripper import GripperSpec
from model.data.simulator import SequenceState, SimConfig, simulate_sequence
from model.geometry.frames import DEFAULT_FRAME, ModelFrame
from model.geometry.mesh import Mesh
from model.geometry.meshing import mesh_sdf
from model.geometry.tube import Tube

FORMAT = "parco-band"
VERSION = 1
STATE_FIELDS = ("nodes", "radii", "gripper_pos", "gripper_rot", "gripper_active", "action", "contacts")


@dataclass(frozen=True)
class GenerateConfig:
    """What ``parco data generate`` makes."""

    sequences: int = 5
    """Number of sequences; the last one is held out."""
    frames: int = 2000
    """Frames per sequence (30 Hz)."""
    seed: int = 0
    """Master seed: sequence i is simulated from SeedSequence([seed, i])."""
    surface_points: int = 8192
    """Area-uniform samples of the complete surface per frame."""
    camera: str = "held_out"
    """Which sequences get depth-camera observations: 'held_out', 'all' or 'none'."""
    workers: int = 2
    """Worker processes."""
    chunk: int = 50
    """Frames per work item."""


def sequence_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def frame_rng(seed: int, index: int, frame: int, stream: int) -> np.random.Generator:
    """Independent, order-free randomness per (sequence, frame, purpose)."""
    return np.random.default_rng([seed, index, frame, stream])


@dataclass
class _Job:
    directory: str
    seed: int
    index: int
    start: int
    stop: int
    surface_points: int
    camera: bool
    frame: dict = field(default_factory=dict)
    camera_cfg: dict | None = None


def _surface_and_camera(job: _Job) -> tuple[int, int, list[np.ndarray] | None]:
    """Worker: complete clouds (written into the memmap) and camera clouds for frames [start, stop)."""
    frame = ModelFrame.from_dict(job.frame)
    state = np.load(Path(job.directory) / "state.npz")
    surface = np.load(Path(job.directory) / "surface.npy", mmap_mode="r+")
    camera = DepthCamera.from_dict(job.camera_cfg) if job.camera else None
    clouds = [] if camera is not None else None
    for f in range(job.start, job.stop):
        tube = Tube.from_nodes(state["nodes"][f], state["radii"][f])
        pts, nrm = tube.sample_surface(job.surface_points, frame_rng(job.seed, job.index, f, 0))
        surface[f, :, :3] = frame.to_model(pts)
        surface[f, :, 3:] = nrm
        if camera is not None:
            cloud = camera.observe(
                tube, state["gripper_pos"][f], state["gripper_rot"][f], frame_rng(job.seed, job.index, f, 1)
            )
            clouds.append(np.asarray(cloud, dtype=np.float32))
    surface.flush()
    return job.index, job.start, clouds


def _simulate(args: tuple[int, int, str, dict]) -> int:
    index, frames, directory, sim = args
    state = simulate_sequence(frames, seed=sim.pop("_seed"), sim=SimConfig(**sim))
    np.savez(Path(directory) / "state.npz", **{k: getattr(state, k) for k in STATE_FIELDS})
    return index


def generate(
    out: str | Path,
    cfg: GenerateConfig = GenerateConfig(),
    sim: SimConfig = SimConfig(),
    frame: ModelFrame = DEFAULT_FRAME,
    camera: DepthCamera | None = None,
    progress: bool = True,
) -> dict:
    """Simulate, sample and observe a whole dataset into ``out``; returns its metadata."""
    if cfg.sequences < 2:
        raise ValueError("need at least 2 sequences (the last one is held out)")
    if cfg.camera not in ("held_out", "all", "none"):
        raise ValueError(f"camera must be 'held_out', 'all' or 'none', got {cfg.camera!r}")
    camera = camera or DepthCamera()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dirs = [out / f"seq_{i:03d}" for i in range(cfg.sequences)]
    for d in dirs:
        d.mkdir(exist_ok=True)
    sim_args = [
        (i, cfg.frames, str(d), {**asdict(sim), "_seed": sequence_seed(cfg.seed, i)})
        for i, d in enumerate(dirs)
    ]
    held_out = cfg.sequences - 1
    with_camera = [
        cfg.camera == "all" or (cfg.camera == "held_out" and i == held_out) for i in range(cfg.sequences)
    ]
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, cfg.workers)) as pool:
        for _ in tqdm(
            pool.imap_unordered(_simulate, sim_args),
            total=len(sim_args),
            desc="simulate",
            unit="seq",
            disable=not progress,
        ):
            pass
        t_sim = time.perf_counter() - t0
        jobs = []
        for i, d in enumerate(dirs):
            open_memmap(
                d / "surface.npy", mode="w+", dtype=np.float16, shape=(cfg.frames, cfg.surface_points, 6)
            ).flush()
            for s in range(0, cfg.frames, cfg.chunk):
                jobs.append(
                    _Job(
                        str(d),
                        cfg.seed,
                        i,
                        s,
                        min(s + cfg.chunk, cfg.frames),
                        cfg.surface_points,
                        with_camera[i],
                        frame.to_dict(),
                        camera.to_dict(),
                    )
                )
        clouds: dict[int, dict[int, list[np.ndarray]]] = {i: {} for i in range(cfg.sequences)}
        bar = tqdm(
            total=cfg.frames * cfg.sequences, desc="surfaces+camera", unit="frame", disable=not progress
        )
        for index, start, cl in pool.imap_unordered(_surface_and_camera, jobs):
            if cl is not None:
                clouds[index][start] = cl
            bar.update(len(cl) if cl is not None else min(cfg.chunk, cfg.frames - start))
        bar.close()
    for i, d in enumerate(dirs):
        if with_camera[i]:
            per_frame = [c for s in sorted(clouds[i]) for c in clouds[i][s]]
            offsets = np.concatenate([[0], np.cumsum([len(c) for c in per_frame])]).astype(np.int64)
            np.save(d / "camera_points.npy", np.concatenate(per_frame).astype(np.float32))
            np.save(d / "camera_offsets.npy", offsets)
    seconds = time.perf_counter() - t0
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "frame": frame.to_dict(),
        "band": asdict(DEFAULT_BAND),
        "sim": asdict(sim),
        "camera": camera.to_dict(),
        "gripper": asdict(GripperSpec()),
        "generate": asdict(cfg),
        "generation_seconds": round(seconds, 1),
        "simulation_seconds": round(t_sim, 1),
        "sequences": [
            {
                "name": d.name,
                "index": i,
                "split": "val" if i == held_out else "train",
                "seed": sequence_seed(cfg.seed, i),
                "frames": cfg.frames,
                "camera": with_camera[i],
            }
            for i, d in enumerate(dirs)
        ],
    }
    (out / "dataset.json").write_text(json.dumps(meta, indent=2))
    return meta


class Sequence:
    """One simulated sequence on disk, read lazily."""

    def __init__(self, directory: Path, meta: dict, frame: ModelFrame):
        self.directory = directory
        self.meta = meta
        self.frame = frame
        self.index: int = meta["index"]
        self.split: str = meta["split"]

    def __len__(self) -> int:
        return int(self.meta["frames"])

    @cached_property
    def state(self) -> SequenceState:
        with np.load(self.directory / "state.npz") as z:
            return SequenceState(**{k: z[k] for k in STATE_FIELDS})

    @cached_property
    def _surface(self) -> np.ndarray:
        return np.load(self.directory / "surface.npy", mmap_mode="r")

    def surface(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Complete cloud of frame ``f``: points (S, 3) model units and unit normals (S, 3), float32."""
        s = np.asarray(self._surface[f], dtype=np.float32)
        n = s[:, 3:]
        return s[:, :3], n / np.linalg.norm(n, axis=1, keepdims=True)

    @property
    def has_camera(self) -> bool:
        return (self.directory / "camera_offsets.npy").exists()

    @cached_property
    def _camera(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.load(self.directory / "camera_points.npy", mmap_mode="r"),
            np.load(self.directory / "camera_offsets.npy"),
        )

    def camera_points(self, f: int) -> np.ndarray:
        """The depth camera's partial cloud of frame ``f`` in world meters (M, 3)."""
        if not self.has_camera:
            raise FileNotFoundError(f"{self.directory.name} has no camera observations")
        pts, off = self._camera
        return np.asarray(pts[off[f] : off[f + 1]], dtype=np.float32)

    def tube(self, f: int, model_units: bool = True) -> Tube:
        """The exact band geometry of frame ``f`` (model units by default)."""
        tube = Tube.from_nodes(self.state.nodes[f], self.state.radii[f])
        if model_units:
            tube = tube.transformed(self.frame.scale, np.asarray(self.frame.center))
        return tube

    def gt_mesh(self, f: int, resolution: int) -> Mesh:
        """Ground-truth mesh of frame ``f`` at ``resolution``, model units (see ``ground_truth_mesh``)."""
        return ground_truth_mesh(self.tube(f), self.frame, resolution)


def ground_truth_mesh(tube: Tube, frame: ModelFrame, resolution: int) -> Mesh:
    """Marching-cubes mesh of a model-unit tube's exact SDF over the model domain.

    This is the ground truth that evaluation compares against: its genus is the frame's genus at that
    resolution (a contact thinner than about a voxel may not show).
    """
    band = 2.0 * frame.voxel_size(resolution)
    mesh, _ = mesh_sdf(lambda p: tube.sdf(p, band=band).astype(np.float32), frame, resolution)
    return mesh


class BandDataset:
    """A dataset folder written by :func:`generate`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / "dataset.json"
        if not path.exists():
            raise FileNotFoundError(
                f"no dataset at {self.root} (missing dataset.json); run `parco data generate --out DIR` first"
            )
        self.meta = json.loads(path.read_text())
        if self.meta.get("format") != FORMAT or self.meta.get("version") != VERSION:
            raise ValueError(
                f"{path}: expected {FORMAT} v{VERSION}, got "
                f"{self.meta.get('format')} v{self.meta.get('version')}"
            )
        self.frame = ModelFrame.from_dict(self.meta["frame"])
        self.band = BandSpec(**self.meta["band"])
        self.sequences = [Sequence(self.root / s["name"], s, self.frame) for s in self.meta["sequences"]]

    def split(self, name: str) -> list[Sequence]:
        """Sequences of a split: 'train' or 'val'."""
        return [s for s in self.sequences if s.split == name]

    @property
    def camera(self) -> DepthCamera:
        return DepthCamera.from_dict(self.meta["camera"])
