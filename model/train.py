"""Training: ``parco train --preset cpu --data data/default --out runs/parco``.

One loop for all three methods. Each step draws a batch of training windows (the paper's masked
augmentation, fresh every step), samples off-surface queries, evaluates the losses of
``model/losses.py`` and takes a clipped AdamW step. Everything random is a function of (seed, step),
so ``--resume`` continues the exact run from the last checkpoint. Validation on the held-out sequence
reports the loss terms and, on a few windows, the genus match and Chamfer distance of meshes.

Outputs in ``--out``: ``last.pt`` (resumable), ``best.pt`` (lowest validation Chamfer, a release
checkpoint), ``log.jsonl`` (every logged step and validation), ``curve.png``.

Under ``torchrun --nproc_per_node=N -m parco.cli train ...`` the same loop runs data-parallel
(DistributedDataParallel; gloo on CPU, nccl on CUDA with one GPU per process): each rank draws
``train.batch / N`` windows of its own per step, so the effective batch and the schedule stay the
config's, and rank 0 alone logs, validates and writes the same files a single process writes.
"""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from parco.core.frames import ModelFrame
from parco.core.tube import Tube
from parco.model.checkpoint import checkpoint_facts, read_checkpoint, save_checkpoint
from parco.model.config import ParcoConfig, architecture_differences
from parco.model.data.dataset import BandDataset
from parco.model.data.windows import WindowConfig, WindowDataset
from parco.model.losses import sample_chords, sample_gap_chords, sample_offsurface, sdf_losses
from parco.model.network import build_model, count_parameters

# Settings a resumed run may change: how long it runs, how often it reports, where it runs.
RESUMABLE = ("steps", "val_interval", "ckpt_interval", "log_interval", "device", "num_threads", "precision")


def _resume_key(cfg: ParcoConfig) -> dict[str, Any]:
    d = cfg.to_dict()
    d["train"] = {k: v for k, v in d["train"].items() if k not in RESUMABLE}
    return d


def window_config(
    cfg: ParcoConfig, observation: str = "masking", augment: bool = False, **changes: Any
) -> WindowConfig:
    """The data layout a config trains on (``augment``: with its training-only symmetry augmentation);
    ``changes`` set other ``WindowConfig`` fields (evaluation's stride and target size). The one
    mapping from a ``DataConfig`` to the windows, used by training, evaluation and the benchmarks."""
    d = cfg.data
    layout = WindowConfig(
        window=d.window,
        points_per_frame=d.points_per_frame,
        surface_points=d.surface_points,
        observation=observation,
        rotate=augment and d.augment_rotate,
        mirror=augment and d.augment_mirror,
        camera_share=d.camera_share,
        canonical=d.canonical,
        anchor_jitter=d.anchor_jitter if augment else 0.0,
        rotate_any=augment and d.augment_rotate_any,
        sparse_share=d.sparse_share if augment else 0.0,
        sparse_points=tuple(d.sparse_points),
        scale_reference=d.scale_reference,
        scale_bounds=tuple(d.scale_bounds),
        scale_dead_zone=tuple(d.scale_dead_zone),
        scale_power=d.scale_power,
    )
    return dataclasses.replace(layout, **changes)


def read_init(path: str | Path, cfg: ParcoConfig, frame: ModelFrame) -> dict[str, Any]:
    """The weights a fine-tune starts from, checked against the new run: the same network (the
    ``ARCHITECTURE`` sections) in the same model frame. Returns ``{"model": state, "init": facts}``,
    the facts (file, sha256, step, saved_at) being what the new run's checkpoints record."""
    blob = read_checkpoint(path)
    theirs = ParcoConfig.from_dict(blob["config"])
    differ = architecture_differences(theirs, cfg, fine_tune=True)
    if differ:
        t, o = theirs.to_dict(), cfg.to_dict()
        detail = "; ".join(f"{k}: {t[k]} (checkpoint) vs {o[k]} (run)" for k in differ)
        raise ValueError(f"--init {path} is another network ({detail}); fine-tune with the same sizes")
    if ModelFrame.from_dict(blob["frame"]) != frame:
        raise ValueError(f"--init {path} was trained in another model frame than the data's: {blob['frame']}")
    return {"model": blob["model"], "init": checkpoint_facts(path, blob)}


def lr_at(step: int, cfg: ParcoConfig) -> float:
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    if t.schedule == "constant":
        return t.lr
    progress = min(1.0, (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps))
    return t.min_lr + 0.5 * (t.lr - t.min_lr) * (1.0 + math.cos(math.pi * progress))


def collate(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


@dataclass(frozen=True)
class Ranks:
    """This process's place in a ``torchrun`` job: rank 0 of 1 outside one."""

    rank: int = 0
    local_rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Rank 0: the one process that logs, validates and writes checkpoints."""
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def mean(self, terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Scalar terms averaged over the ranks (one all-reduce); as they are in a single process."""
        if self.world == 1:
            return terms
        flat = torch.stack(list(terms.values()))
        dist.all_reduce(flat)
        return dict(zip(terms, flat / self.world, strict=True))

    def any(self, flag: bool, device: torch.device) -> bool:
        """Whether ``flag`` holds on some rank, so every rank takes the same branch."""
        if self.world == 1:
            return flag
        t = torch.tensor(float(flag), device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())


def start_distributed(device: torch.device) -> tuple[Ranks, torch.device]:
    """Join the process group ``torchrun`` describes in RANK, LOCAL_RANK and WORLD_SIZE (gloo on CPU,
    nccl on CUDA, device cuda:LOCAL_RANK); outside torchrun, or with one process, nothing changes."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world == 1:
        return Ranks(), device
    ranks = Ranks(int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"]), world)
    if device.type == "cuda":
        device = torch.device("cuda", ranks.local_rank)
        torch.cuda.set_device(device)
    cuda = device.type == "cuda"
    dist.init_process_group(backend="nccl" if cuda else "gloo", device_id=device if cuda else None)
    return ranks, device


def cpu_has_bf16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool | None:
    """Whether the CPU lists bf16 matrix units (the ``avx512_bf16`` or ``amx_bf16`` flag) in
    ``/proc/cpuinfo``; None where that file cannot be read (not Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    lines = (line for line in text.splitlines() if line.startswith("flags"))
    flags = {f for line in lines for f in line.split(":", 1)[1].split()}
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def precision_warning(precision: str, device_type: str, cpuinfo: str | Path = "/proc/cpuinfo") -> str | None:
    """What to tell a user who asks for bf16 autocast on a CPU without bf16 units, where torch
    emulates it: a step took 12.1 s against 1.46 s in fp32 on such a host (2 cores, one command
    otherwise the same). None when there is nothing to say."""
    if precision != "bf16" or device_type != "cpu" or cpu_has_bf16(cpuinfo) is not False:
        return None
    return (
        "warning: train.precision=bf16 on a CPU without bf16 units (no avx512_bf16 or amx_bf16 flag "
        "in /proc/cpuinfo): autocast is emulated there and was about 8x slower than fp32; "
        "use train.precision=fp32 on this machine"
    )


def weights_digest(model: torch.nn.Module) -> str:
    """sha256 of a module's state (names and bytes, in order): equal digests, equal weights."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Objective(torch.nn.Module):
    """One batch's loss terms as a module call. DistributedDataParallel averages the gradients of what
    its wrapped ``forward`` computed, and the network is used through ``encode`` and ``sdf_and_grad``,
    so DDP wraps this module rather than the network."""

    def __init__(self, model: torch.nn.Module, cfg: ParcoConfig, device: torch.device):
        super().__init__()
        self.model, self.cfg, self.device = model, cfg, device

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        bf16 = self.cfg.train.precision == "bf16"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            losses = compute_losses(self.model, batch, self.cfg, self.device)
        return {k: v.float() for k, v in losses.items()} if bf16 else losses


class Batches:
    """Training batches as a pure function of (seed, step), prepared one step ahead in a thread.

    ``batch`` windows per step (default: the config's); a distributed run gives each rank its share of
    the batch and its own ``seed``."""

    def __init__(
        self,
        ds: WindowDataset,
        cfg: ParcoConfig,
        start: int,
        steps: int,
        batch: int | None = None,
        seed: int | None = None,
    ):
        self.ds, self.cfg = ds, cfg
        self.batch = cfg.train.batch if batch is None else batch
        self.seed = cfg.train.seed if seed is None else seed
        self.start, self.steps = start, steps
        self.q: queue.Queue = queue.Queue(maxsize=2)
        self.thread = threading.Thread(target=self._work, daemon=True)
        self.thread.start()

    def make(self, step: int) -> dict[str, torch.Tensor]:
        cfg, ds = self.cfg, self.ds
        rng = np.random.default_rng([self.seed, step])
        ds.epoch = step  # fresh augmentations every step, reproducibly
        idx = rng.choice(len(ds), size=self.batch, replace=len(ds) < self.batch)
        batch = collate([ds[int(i)] for i in idx])
        t_win = int(rng.integers(cfg.data.min_window, cfg.data.window + 1))
        batch["observations"] = batch["observations"][:, -t_win:]  # (B, T', N, 3)
        return add_queries(batch, cfg, ds.data.frame, int(rng.integers(2**62)))

    def _work(self) -> None:
        for step in range(self.start, self.steps):
            self.q.put((step, self.make(step)))

    def __iter__(self):
        # Exactly the steps the worker makes: none when a resumed run is already at its last step
        # (an endless get() would wait forever for a batch that never comes).
        for _ in range(self.start, self.steps):
            yield self.q.get()


def add_queries(
    batch: dict[str, torch.Tensor], cfg: ParcoConfig, frame: ModelFrame, seed: int
) -> dict[str, torch.Tensor]:
    """Off-surface queries for a batch in ``frame``'s model domain (and their exact SDF when the loss
    uses it), seeded."""
    gen = torch.Generator().manual_seed(seed)
    d, h = cfg.data, frame.half_extent
    n_chord = round(d.chord_share * d.offsurface_points)
    batch["offsurface"] = sample_offsurface(
        batch["surface_points"], d.offsurface_points - n_chord, h, d.near_std, gen
    )
    if n_chord:
        n_gap = round(d.gap_share * n_chord)
        chords = sample_chords(batch["centerline"], n_chord - n_gap, d.near_std, gen)
        if n_gap:
            gaps = sample_gap_chords(batch["centerline"], n_gap, d.near_std, gen)
            chords = torch.cat([chords, gaps], dim=1)
        chords = chords.clamp(-h, h)
        batch["offsurface"] = torch.cat([batch["offsurface"], chords], dim=1)
    if cfg.loss.lambda_sdf > 0:
        batch["sdf_gt"] = exact_sdf(batch["centerline"], batch["centerline_radii"], batch["offsurface"])
    return batch


def exact_sdf(centerline: torch.Tensor, radii: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Ground-truth SDF (B, Q) of each sample's band at its queries, from the dense tube it carries."""
    out = [
        Tube(c.numpy().astype(np.float64), r.numpy().astype(np.float64)).sdf(q.numpy())
        for c, r, q in zip(centerline, radii, queries, strict=True)
    ]
    return torch.from_numpy(np.stack(out).astype(np.float32))


def compute_losses(
    model: torch.nn.Module, batch: dict[str, torch.Tensor], cfg: ParcoConfig, device: torch.device
) -> dict[str, torch.Tensor]:
    b = {k: v.to(device) for k, v in batch.items() if torch.is_tensor(v)}
    z = model.encode(b["observations"])  # (B, d)
    skeleton = cfg.method == "inr_dom"
    return sdf_losses(
        model.sdf_and_grad,
        z,
        b["surface_points"],
        b["surface_normals"],
        b["offsurface"],
        cfg.loss,
        sdf_gt=b.get("sdf_gt"),
        centerline=b["centerline"] if skeleton else None,
        centerline_radii=b["centerline_radii"] if skeleton else None,
    )


@dataclass
class Validator:
    """Held-out validation: loss terms on fixed windows, and mesh metrics on a few of them."""

    ds: WindowDataset
    cfg: ParcoConfig
    frame: ModelFrame
    n_loss: int = 16
    n_mesh: int = 6
    resolution: int = 64

    def __post_init__(self) -> None:
        self.loss_idx = np.linspace(0, len(self.ds) - 1, self.n_loss).astype(int)
        self.mesh_idx = self.loss_idx[:: max(1, self.n_loss // self.n_mesh)][: self.n_mesh]

    def __call__(self, model: torch.nn.Module, device: torch.device) -> dict[str, float]:
        from parco.model.evaluate import reconstruct_window
        from parco.model.scoring import item_truth, score_mesh

        model.eval()
        self.ds.epoch = 0
        totals: dict[str, float] = {}
        for chunk in np.array_split(self.loss_idx, max(1, len(self.loss_idx) // self.cfg.train.batch)):
            batch = collate([self.ds[int(i)] for i in chunk])
            batch = add_queries(batch, self.cfg, self.frame, int(chunk[0]))
            losses = compute_losses(model, batch, self.cfg, device)
            for k, v in losses.items():
                totals[k] = totals.get(k, 0.0) + float(v.detach()) * len(chunk)
        out = {f"val_{k}": v / len(self.loss_idx) for k, v in totals.items()}
        scores = []
        for i in self.mesh_idx:
            item = self.ds[int(i)]
            seq = self.ds.data.sequences[int(item["sequence"])]
            mesh, _ = reconstruct_window(model, item["observations"], self.frame, self.resolution, device)
            scores.append(score_mesh(mesh, item_truth(seq, item), self.frame, self.resolution))
        out["val_cd_mm"] = float(np.mean([s["cd_mm"] for s in scores]))
        out["val_genus_match"] = float(np.mean([s["genus_match"] for s in scores]))
        model.train()
        return out


def plot_curve(log_path: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    train = [r for r in rows if r["kind"] == "train"]
    val = [r for r in rows if r["kind"] == "val"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=100)
    for key in ("total", "surface", "eikonal", "sdf", "skeleton"):
        pts = [(r["step"], r[key]) for r in train if key in r]
        if pts:
            axes[0].plot(*zip(*pts, strict=True), label=key, lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss terms (weighted total, raw terms)")
    axes[0].legend(fontsize=7)
    if val:
        s = [r["step"] for r in val]
        axes[1].plot(s, [r["val_total"] for r in val], "o-", ms=3)
        axes[1].set_yscale("log")
        axes[1].set_title("held-out loss")
        axes[2].plot(s, [r["val_cd_mm"] for r in val], "o-", ms=3, label="Chamfer (mm)")
        ax2 = axes[2].twinx()
        ax2.plot(s, [r["val_genus_match"] for r in val], "s--", ms=3, color="tab:red", label="genus match")
        ax2.set_ylim(0, 1.05)
        axes[2].set_title("held-out meshes (res 64)")
        axes[2].legend(loc="upper left", fontsize=7)
        ax2.legend(loc="upper right", fontsize=7)
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def train(
    cfg: ParcoConfig,
    data_dir: str | Path,
    out_dir: str | Path,
    resume: bool = False,
    max_minutes: float | None = None,
    progress: bool = True,
    init: str | Path | None = None,
    val_windows: int = 16,
    val_meshes: int = 6,
    val_resolution: int = 64,
) -> dict[str, Any]:
    """Train ``cfg`` on a dataset folder; returns the final validation metrics (rank 0's under
    torchrun: the other ranks return an empty dict).

    Validation uses ``val_windows`` held-out windows for the loss terms and meshes ``val_meshes`` of
    them at ``val_resolution`` for the genus match and Chamfer distance. ``init``: a checkpoint whose
    weights a fresh run starts from (a fine-tune: new optimiser, the config's schedule from step 0);
    ignored when ``resume`` finds ``last.pt``, which already holds the fine-tuned weights.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(cfg.train.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device is cuda but no CUDA device is available; pass --device cpu")
    ranks, device = start_distributed(device)
    if cfg.train.batch % ranks.world:
        raise ValueError(
            f"train.batch={cfg.train.batch} (the effective batch) does not split evenly over "
            f"{ranks.world} processes; use a multiple of {ranks.world}"
        )
    if device.type == "cpu" and cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    if ranks.main and (warning := precision_warning(cfg.train.precision, device.type)):
        tqdm.write(warning)
    torch.manual_seed(cfg.train.seed)
    # Each rank its own windows and augmentations (rank 0 draws what one process draws).
    seed = cfg.train.seed + ranks.rank
    data = BandDataset(data_dir)
    train_ds = WindowDataset(data, "train", window_config(cfg, cfg.data.observation, augment=True), seed=seed)
    # Validation sees what serving sees: camera clouds where the data has them, in the training frame.
    val_kind = "camera" if cfg.data.observation != "masking" else "masking"
    val_ds = WindowDataset(data, "val", window_config(cfg, val_kind), seed=cfg.train.seed + 1)
    resuming = resume and (out / "last.pt").exists()
    start_from = read_init(init, cfg, data.frame) if init is not None and not resuming else None
    # Seeded by the config: the same on every rank. No sphere pre-fit when weights are loaded anyway.
    model = build_model(cfg, fit_init=start_from is None and not resuming, frame=data.frame).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    start, best = 0, math.inf
    lineage = start_from["init"] if start_from is not None else None
    log_path = out / "log.jsonl"
    if resuming:  # every rank loads the same checkpoint
        blob = read_checkpoint(out / "last.pt")
        if _resume_key(ParcoConfig.from_dict(blob["config"])) != _resume_key(cfg):
            raise ValueError(
                f"{out / 'last.pt'} was trained with another config; resume with the same one "
                f"(only {', '.join(RESUMABLE)} may change)"
            )
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optimizer"])
        start, best = blob["step"], blob["extra"].get("best", math.inf)
        lineage = blob.get("init")
    else:
        if start_from is not None:
            model.load_state_dict(start_from["model"])
        if ranks.main and log_path.exists():
            log_path.unlink()
    objective: torch.nn.Module = Objective(model, cfg, device)
    if ranks.world > 1:
        # DDP broadcasts rank 0's weights now and averages the gradients in every backward. `model`
        # stays the bare network: it is what validation runs and the checkpoints save (no "module.").
        objective = DDP(objective, device_ids=[device.index] if device.type == "cuda" else None)
        if ranks.main:
            tqdm.write(
                f"DDP on {ranks.world} processes ({dist.get_backend()}): batch "
                f"{cfg.train.batch // ranks.world} per rank, effective batch {cfg.train.batch}"
            )
    validate = Validator(val_ds, cfg, data.frame, val_windows, val_meshes, val_resolution)
    n_params = count_parameters(model)
    t_start = time.perf_counter()
    log = log_path.open("a") if ranks.main else None  # rank 0 alone writes the run folder
    if log is not None and start_from is not None:
        log.write(json.dumps({"kind": "init", "step": 0, "from": start_from["init"]}) + "\n")
    # A resumed run that has nothing left to train reports the metrics its checkpoint holds.
    last_val: dict[str, float] = dict(blob.get("metrics") or {}) if resuming else {}
    bad_steps = 0

    def checkpoint(step: int) -> None:
        save_checkpoint(
            out / "last.pt",
            model,
            cfg,
            data.frame,
            step,
            metrics=last_val,
            optimizer=opt,
            extra={"best": best, "n_params": n_params},
            init=lineage,
        )

    bar = tqdm(
        total=cfg.train.steps,
        initial=start,
        desc=cfg.method,
        disable=not (progress and ranks.main),
        smoothing=0.05,
    )
    batches = Batches(train_ds, cfg, start, cfg.train.steps, cfg.train.batch // ranks.world, seed)
    step = start
    model.train()
    for step, batch in batches:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        losses = objective(batch)
        opt.zero_grad(set_to_none=True)
        # The terms averaged over the ranks: what rank 0 logs, and what the finiteness check reads, so
        # that every rank takes the same branch (a rank skipping the backward would hang the others).
        terms = ranks.mean({k: v.detach() for k, v in losses.items()})
        if not torch.isfinite(terms["total"]):
            # A non-finite loss skips the step; a run of them means the run diverged.
            bad_steps += 1
            if bad_steps > 20:
                if ranks.main:
                    checkpoint(step)
                ranks.barrier()
                raise FloatingPointError(f"{bad_steps} consecutive non-finite losses at step {step}")
            bar.update(1)
            continue
        bad_steps = 0
        losses["total"].backward()
        # After DDP's all-reduce every rank holds the same gradients, hence the same norm, clip and step.
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip or float("inf"))
        if torch.isfinite(gnorm):
            opt.step()
        done = step + 1
        bar.update(1)
        if log is not None and (done % cfg.train.log_interval == 0 or done == start + 1):
            row = {
                "kind": "train",
                "step": done,
                "lr": lr_at(step, cfg),
                "grad_norm": float(gnorm),
                "elapsed_s": round(time.perf_counter() - t_start, 1),
                **{k: float(v) for k, v in terms.items()},
            }
            log.write(json.dumps(row) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{row['total']:.3g}", eik=f"{row['eikonal']:.3f}")
        out_of_time = max_minutes is not None and ranks.any(
            time.perf_counter() - t_start > 60 * max_minutes, device
        )
        validating = done % cfg.train.val_interval == 0 or done == cfg.train.steps or out_of_time
        saving = done % cfg.train.ckpt_interval == 0 or done == cfg.train.steps or out_of_time
        if validating and log is not None:
            last_val = validate(model, device)
            log.write(json.dumps({"kind": "val", "step": done, **last_val}) + "\n")
            log.flush()
            if last_val["val_cd_mm"] < best:
                best = last_val["val_cd_mm"]
                save_checkpoint(
                    out / "best.pt", model, cfg, data.frame, done, metrics=last_val, strip=True, init=lineage
                )
            plot_curve(log_path, out / "curve.png")
            tqdm.write(f"step {done}: " + ", ".join(f"{k}={v:.4g}" for k, v in last_val.items()))
        if saving and ranks.main:
            checkpoint(done)
        if validating or saving:
            ranks.barrier()  # the other ranks wait while rank 0 validates and saves
        if done >= cfg.train.steps or out_of_time:
            break
    bar.close()
    if log is not None:
        log.close()
    if ranks.world > 1:
        # The replicas must have stayed equal; a difference would be a bug, not noise.
        digests: list[str | None] = [None] * ranks.world
        dist.all_gather_object(digests, weights_digest(model))
        if ranks.main:
            tqdm.write(f"weights sha256 by rank: {', '.join(map(str, digests))}")
        # DDP's reducer holds the process group: drop it first, so that destroying the group stops
        # gloo's threads here rather than whenever the last reference goes. (Once in CI, rank 0 aborted
        # at exit after a finished run, "terminate called without an active exception"; not reproduced
        # in 9 runs since, so this ordering is hygiene, not a proven fix.)
        objective = losses = None  # the last step's losses reach DDP through their graph
        gc.collect()
        dist.destroy_process_group()
        if len(set(digests)) > 1:
            raise RuntimeError(f"the ranks' weights differ after step {step + 1}: {digests}")
    return last_val
