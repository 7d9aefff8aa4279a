"""Statistics of a generated dataset: what deformations it holds, its topology, and how much of the
surface each observation kind sees. ``parco data stats`` prints them as JSON.

Geometric deformation classes (a frame can be in several):
- elongated: the largest local stretch exceeds 1.10;
- bent: the centerline leaves its best-fit plane by more than one rest tube radius (lift, fold);
- twisted: the centerline, projected onto its best-fit plane, crosses itself (a figure-8).
Genus is that of the marching-cubes mesh of the exact SDF at the given resolution; it is computed on
every ``every``-th frame, as are the visible shares.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parco.core.metrics import principal_size
from parco.model.data.actions import ActionKind
from parco.model.data.dataset import BandDataset
from parco.model.data.observe import MaskingConfig, mask_augment
from parco.model.data.simulator import projected_crossings

STRETCH_ELONGATED = 1.10


def best_fit_plane(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and orthonormal basis (3, 3) whose last row is the plane normal."""
    c = nodes.mean(axis=0)
    _, _, vt = np.linalg.svd(nodes - c)
    return c, vt


def deformation_classes(nodes: np.ndarray, radii: np.ndarray, r0: float) -> dict[str, bool]:
    stretch = (r0 / radii) ** 2
    c, basis = best_fit_plane(nodes)
    out_of_plane = np.abs((nodes - c) @ basis[2]).max()
    return {
        "elongated": bool(stretch.max() > STRETCH_ELONGATED),
        "bent": bool(out_of_plane > r0),
        "twisted": projected_crossings(nodes) > 0,
    }


@dataclass(frozen=True)
class _FrameJob:
    root: str
    sequence: int
    frame: int
    resolution: int


def _frame_facts(job: _FrameJob) -> dict:
    """Worker: meshed genus and visible shares of one frame."""
    ds = BandDataset(job.root)
    seq = ds.sequences[job.sequence]
    f = job.frame
    mesh = seq.gt_mesh(f, job.resolution)
    pts, nrm = seq.surface(f)
    rng = np.random.default_rng([job.sequence, f])
    cfg = MaskingConfig(max_points=len(pts))
    masked = np.mean([len(mask_augment(pts, nrm, rng, cfg).points) / len(pts) for _ in range(8)])
    facts = {
        "sequence": job.sequence,
        "frame": f,
        "genus": mesh.topology.genus,
        "contacts": int(seq.state.contacts[f]),
        "visible_masking": float(masked),
    }
    if seq.has_camera:
        facts["visible_camera"] = camera_visible_share(ds, seq, f, pts)
    return facts


def camera_visible_share(
    ds: BandDataset, seq, f: int, surface_model: np.ndarray, tol: float = 0.004
) -> float:
    """Share of complete-cloud samples the fixed camera sees: a z-buffer test against the noise-free
    depth image of the band with grippers (within ``tol`` meters of the first surface at the pixel)."""
    cam = ds.camera.noiseless()
    st = seq.state
    pixels, depth = cam.trace(seq.tube(f, model_units=False), st.gripper_pos[f], st.gripper_rot[f])
    zbuf = np.full(cam.width * cam.height, np.inf)
    zbuf[pixels] = depth
    u, v, z = cam.project(ds.frame.to_world(surface_model))
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height) & (z > 0)
    seen = np.zeros(len(z), dtype=bool)
    idx = vi[inside] * cam.width + ui[inside]
    seen[inside] = np.abs(zbuf[idx] - z[inside]) < tol
    return float(seen.mean())


def mean_band_size(root: str | Path, split: str | None = "val", every: int = 4) -> float:
    """The mean size (m) of a dataset's bands: ``principal_size`` of each true surface (world metres) of
    every ``every``-th frame (frames every-1, 2 every-1, ...: the ends of the served evaluation's
    windows), over the ``split``'s sequences (None: all). What a bundle records as ``band_size_m``."""
    data = BandDataset(root)
    seqs = data.sequences if split is None else data.split(split)
    sizes = [
        principal_size(data.frame.to_world(s.surface(t)[0])) for s in seqs for t in range(every - 1, len(s), every)
    ]
    if not sizes:
        raise ValueError(f"{root}: no frames to measure in split {split!r}")
    return float(np.mean(sizes))


def observed_size_reference(root: str | Path, split: str = "val", stride: int = 12) -> float:
    """The median in-plane size (model units, ``principal_size``) of the newest camera cloud of every
    ``stride``-th window (4 frames, in the canonical frame, cropped to the domain) of the ``split``'s
    sequences: a scale frame's ``data.scale_reference`` (``core.frames.observation_scale``)."""
    from parco.model.data.windows import WindowConfig, WindowDataset

    layout = WindowConfig(observation="camera", canonical=True, stride=stride)
    ds = WindowDataset(BandDataset(root), split, layout)
    sizes = [principal_size(np.unique(ds[i]["observations"][-1], axis=0)) for i in range(len(ds))]
    sizes = [v for v in sizes if np.isfinite(v)]
    if not sizes:
        raise ValueError(f"{root}: no camera windows to measure in split {split!r}")
    return float(np.median(sizes))


def dataset_stats(root: str | Path, resolution: int = 128, every: int = 20, workers: int = 2) -> dict:
    ds = BandDataset(root)
    r0 = ds.band.tube_radius
    per_seq = []
    jobs = []
    for seq in ds.sequences:
        st = seq.state
        cls = [deformation_classes(st.nodes[f], st.radii[f], r0) for f in range(len(seq))]
        stretch = (r0 / st.radii) ** 2
        per_seq.append(
            {
                "name": seq.directory.name,
                "split": seq.split,
                "frames": len(seq),
                "action_share": {k.name.lower(): float(np.mean(st.action == k)) for k in ActionKind},
                "deformation_share": {k: float(np.mean([c[k] for c in cls])) for k in cls[0]},
                "contact_share": float(np.mean(st.contacts > 0)),
                "max_stretch": {"mean": float(stretch.max(axis=1).mean()), "max": float(stretch.max())},
            }
        )
        jobs += [_FrameJob(str(ds.root), seq.index, f, resolution) for f in range(0, len(seq), every)]
    with mp.get_context("spawn").Pool(max(1, workers)) as pool:
        facts = pool.map(_frame_facts, jobs, chunksize=4)
    genus = np.array([x["genus"] for x in facts])
    contacts = np.array([x["contacts"] for x in facts])
    n_frames = sum(s["frames"] for s in per_seq)

    def weighted(key: str, sub: str) -> float:
        return float(sum(s[key][sub] * s["frames"] for s in per_seq) / n_frames)

    cam = [x["visible_camera"] for x in facts if "visible_camera" in x]
    return {
        "dataset": str(ds.root),
        "sequences": len(per_seq),
        "frames": n_frames,
        "generation_seconds": ds.meta.get("generation_seconds"),
        "action_share": {k.name.lower(): weighted("action_share", k.name.lower()) for k in ActionKind},
        "deformation_share": {k: weighted("deformation_share", k) for k in ("elongated", "bent", "twisted")},
        "contact_share": float(sum(s["contact_share"] * s["frames"] for s in per_seq) / n_frames),
        "meshed": {
            "resolution": resolution,
            "frames": len(facts),
            "genus_counts": {str(g): int(np.sum(genus == g)) for g in np.unique(genus)},
            "genus2_share": float(np.mean(genus == 2)),
            "agrees_with_contacts": float(np.mean(genus == 1 + contacts)),
        },
        "visible_share": {
            "masking": float(np.mean([x["visible_masking"] for x in facts])),
            "camera": float(np.mean(cam)) if cam else None,
            "camera_frames": len(cam),
        },
        "per_sequence": per_seq,
    }
