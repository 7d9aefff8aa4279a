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
    seq_000/camera_points.npy  (P, 3) f32 world meters: the depth camera's partial clouds of
    seq_000/camera_offsets.npy (F + 1,) i64  all frames, concatenated; frame f is rows
                            offsets[f]:offsets[f + 1] (written for held-out sequences by default)
    seq_000/scene.json      (v2) the episode's ``Scene``: band and tube scale, rigid pose, warm-up
                            frames, its own camera (or null: the dataset's fixed camera), the
                            point-count cap and the stray-point fraction
    seq_000/done.json       (v2) written last: the sequence is complete (generation resumes after it)

Format v2 (this writer) adds ``scene.json`` and per-dataset ``scene`` ranges (``parco.model.data.scenes``)
to v1, whose readers it still serves: a v1 folder reads as the ``fixed`` scene. The last
``val_sequences`` sequences are held out for validation; the others are for training. Everything is a
pure function of the generation settings and the seed.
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

from parco.model.data.actions import ActionConfig
from parco.model.data.band import DEFAULT_BAND, BandSpec
from parco.model.data.camera import DepthCamera
from parco.model.data.gripper import GripperSpec
from parco.model.data.scenes import SCENES, Scene, SceneRanges, add_strays, draw_camera, draw_scene
from parco.model.data.simulator import (
    SequenceState,
    SimConfig,
    count_contacts,
    min_index_gap,
    non_neighbour_pairs,
    simulate_sequence,
)
from parco.core.frames import DEFAULT_FRAME, ModelFrame
from parco.core.mesh import Mesh
from parco.core.meshing import mesh_sdf
from parco.core.sampling import cap
from parco.core.tube import Tube

FORMAT = "parco-band"
VERSION = 2
READABLE_VERSIONS = (1, 2)
STATE_FIELDS = ("nodes", "radii", "gripper_pos", "gripper_rot", "gripper_active", "action", "contacts")


@dataclass(frozen=True)
class GenerateConfig:
    """What ``parco data generate`` makes."""

    sequences: int = 5
    """Number of sequences (episodes); the last ``val_sequences`` are held out. At least 2."""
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
    scene: str = "fixed"
    """Scene ranges of each episode (``parco.model.data.scenes``): 'fixed', 'broad' or 'shifted'."""
    val_sequences: int = 1
    """How many of the last sequences are held out."""
    store_points: int = 0
    """Keep at most this many camera points per frame on disk (a uniform subset; 0 keeps all)."""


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
    store_points: int = 0


def _surface_and_camera(job: _Job) -> tuple[int, int, list[np.ndarray] | None]:
    """Worker: complete clouds (written into the memmap) and camera clouds for frames [start, stop)."""
    frame = ModelFrame.from_dict(job.frame)
    directory = Path(job.directory)
    state = np.load(directory / "state.npz")
    scene = Scene.from_dict(json.loads((directory / "scene.json").read_text()))
    surface = np.load(directory / "surface.npy", mmap_mode="r+")
    camera = scene.depth_camera(DepthCamera.from_dict(job.camera_cfg)) if job.camera else None
    clouds = [] if camera is not None else None
    for f in range(job.start, job.stop):
        tube = Tube.from_nodes(state["nodes"][f], state["radii"][f])
        pts, nrm = tube.sample_surface(job.surface_points, frame_rng(job.seed, job.index, f, 0))
        surface[f, :, :3] = frame.to_model(pts)
        surface[f, :, 3:] = nrm
        if camera is not None:
            rng = frame_rng(job.seed, job.index, f, 1)
            cloud = camera.observe(tube, state["gripper_pos"][f], state["gripper_rot"][f], rng)
            if scene.camera is not None:  # a drawn camera: a real cloud's strays and point cap
                cloud = add_strays(cloud, scene, camera, state["nodes"][f], state["radii"][f], rng)
            if job.store_points:
                cloud = cap(cloud, job.store_points, rng)
            clouds.append(np.asarray(cloud, dtype=np.float32))
    surface.flush()
    return job.index, job.start, clouds


def _simulate(args: tuple[int, int, str, dict, dict]) -> int:
    """Worker: draw the episode's scene, simulate it (after its warm-up), move it into the scene."""
    index, frames, directory, sim, ranges_d = args
    seed = sim.pop("_seed")
    ranges = SceneRanges.from_dict(ranges_d)
    sim_cfg = SimConfig(**sim)
    rng = np.random.default_rng([seed, 7])
    scene = draw_scene(ranges, rng)
    actions = ActionConfig(shares=tuple(ranges.action_shares))
    state = simulate_sequence(frames + scene.warmup_frames, seed=seed, sim=sim_cfg, actions=actions)
    state = SequenceState(**{k: getattr(state, k)[scene.warmup_frames :] for k in STATE_FIELDS})
    if scene != Scene():
        nodes, radii, gpos, grot = scene.apply(state.nodes, state.radii, state.gripper_pos, state.gripper_rot)
        pi, pj = non_neighbour_pairs(DEFAULT_BAND.n_nodes, min_index_gap(DEFAULT_BAND, sim_cfg))
        contacts = np.array(
            [count_contacts(n.astype(np.float64), r.astype(np.float64), pi, pj) for n, r in zip(nodes, radii)],
            np.int8,
        )
        state = SequenceState(nodes, radii, gpos, grot, state.gripper_active, state.action, contacts)
    if ranges.camera == "random":
        scene.camera = draw_camera(ranges, state.nodes, state.radii, rng)
    np.savez(Path(directory) / "state.npz", **{k: getattr(state, k) for k in STATE_FIELDS})
    (Path(directory) / "scene.json").write_text(json.dumps(scene.to_dict()))
    return index


def generate(
    out: str | Path,
    cfg: GenerateConfig = GenerateConfig(),
    sim: SimConfig = SimConfig(),
    frame: ModelFrame = DEFAULT_FRAME,
    camera: DepthCamera | None = None,
    progress: bool = True,
) -> dict:
    """Simulate, sample and observe a whole dataset into ``out``; returns its metadata.

    Resumable: a sequence whose ``done.json`` exists is kept, so an interrupted run continues where
    it stopped when called again with the same settings (other settings are refused).
    """
    if cfg.sequences < 2:
        raise ValueError("need at least 2 sequences (the last one is held out)")
    if not 1 <= cfg.val_sequences < cfg.sequences:
        raise ValueError(f"val_sequences must be in [1, sequences - 1], got {cfg.val_sequences}")
    if cfg.camera not in ("held_out", "all", "none"):
        raise ValueError(f"camera must be 'held_out', 'all' or 'none', got {cfg.camera!r}")
    if cfg.scene not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {cfg.scene!r}")
    ranges = SCENES[cfg.scene]
    camera = camera or DepthCamera()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "generate": {k: v for k, v in asdict(cfg).items() if k not in ("workers", "chunk")},
        "sim": asdict(sim),
        "frame": frame.to_dict(),
        "camera": camera.to_dict(),
    }
    stamp = out / "generating.json"
    if stamp.exists() and json.loads(stamp.read_text()) != settings:
        raise ValueError(f"{out} holds a dataset generated with other settings; use another --out")
    stamp.write_text(json.dumps(settings, indent=2))
    t0 = time.perf_counter()
    dirs = [out / f"seq_{i:03d}" for i in range(cfg.sequences)]
    todo = [i for i, d in enumerate(dirs) if not (d / "done.json").exists()]
    for i in todo:
        dirs[i].mkdir(exist_ok=True)
    first_val = cfg.sequences - cfg.val_sequences
    with_camera = [cfg.camera == "all" or (cfg.camera == "held_out" and i >= first_val) for i in range(cfg.sequences)]
    sim_args = [
        (i, cfg.frames, str(dirs[i]), {**asdict(sim), "_seed": sequence_seed(cfg.seed, i)}, ranges.to_dict())
        for i in todo
    ]
    ctx = mp.get_context("spawn")
    # Whole sequences at a time (simulate, then its chunks), so a sequence is finished and marked
    # done as early as possible and an interrupted run loses little.
    per_group = max(1, 4 * max(1, cfg.workers))
    with ctx.Pool(max(1, cfg.workers)) as pool:
        bar = tqdm(total=cfg.frames * len(todo), desc="episodes", unit="frame", disable=not progress)
        for g in range(0, len(sim_args), per_group):
            group = sim_args[g : g + per_group]
            for _ in pool.imap_unordered(_simulate, group):
                pass
            jobs = []
            for i, *_ in group:
                d = dirs[i]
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
                            cfg.store_points,
                        )
                    )
            clouds: dict[int, dict[int, list[np.ndarray]]] = {i: {} for i, *_ in group}
            left = {i: 0 for i, *_ in group}
            for job in jobs:
                left[job.index] += 1
            for index, start, cl in pool.imap_unordered(_surface_and_camera, jobs):
                if cl is not None:
                    clouds[index][start] = cl
                bar.update(min(cfg.chunk, cfg.frames - start))
                left[index] -= 1
                if left[index] == 0:
                    _finish_sequence(dirs[index], clouds.pop(index) if with_camera[index] else None)
        bar.close()
    seconds = time.perf_counter() - t0
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "frame": frame.to_dict(),
        "band": asdict(DEFAULT_BAND),
        "sim": asdict(sim),
        "camera": camera.to_dict(),
        "gripper": asdict(GripperSpec()),
        "scene": ranges.to_dict(),
        "generate": asdict(cfg),
        "generation_seconds": round(seconds, 1),
        "resumed_sequences": cfg.sequences - len(todo),
        "sequences": [
            {
                "name": d.name,
                "index": i,
                "split": "val" if i >= first_val else "train",
                "seed": sequence_seed(cfg.seed, i),
                "frames": cfg.frames,
                "camera": with_camera[i],
            }
            for i, d in enumerate(dirs)
        ],
    }
    (out / "dataset.json").write_text(json.dumps(meta, indent=2))
    return meta


def _finish_sequence(d: Path, clouds: dict[int, list[np.ndarray]] | None) -> None:
    """Write a sequence's camera clouds (chunks in frame order), then mark it done."""
    if clouds is not None:
        per_frame = [c for s in sorted(clouds) for c in clouds[s]]
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in per_frame])]).astype(np.int64)
        np.save(d / "camera_points.npy", np.concatenate(per_frame).astype(np.float32))
        np.save(d / "camera_offsets.npy", offsets)
    (d / "done.json").write_text(json.dumps({"complete": True}))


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

    @cached_property
    def scene(self) -> Scene:
        """The episode's scene (v1 folders: the fixed scene)."""
        path = self.directory / "scene.json"
        return Scene.from_dict(json.loads(path.read_text())) if path.exists() else Scene()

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
        if self.meta.get("format") != FORMAT or self.meta.get("version") not in READABLE_VERSIONS:
            raise ValueError(
                f"{path}: expected {FORMAT} v{'/v'.join(map(str, READABLE_VERSIONS))}, got "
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
