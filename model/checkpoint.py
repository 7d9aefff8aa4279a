"""Self-describing checkpoints: weights plus the config that built them, the world->model frame,
the training step and metrics. Export and evaluation rebuild a model from the file alone.

Two kinds share one format: a *training* checkpoint also holds the optimizer state and RNG states
(for ``--resume``); a *release* checkpoint (``strip=True``) holds only what inference needs, which is
what the repository commits as the trained default. ``average_checkpoints`` writes a release
checkpoint whose weights are the mean of several (runs of one network, e.g. two fine-tunes from the
same start: a "model soup").
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from parco.core.frames import ModelFrame
from parco.core.manifest import sha256_file
from parco.model.config import ParcoConfig, architecture_differences
from parco.model.network import build_model

FORMAT = "parco-checkpoint"
VERSION = 1


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    cfg: ParcoConfig,
    frame: ModelFrame,
    step: int,
    metrics: dict[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    extra: dict[str, Any] | None = None,
    strip: bool = False,
    init: dict[str, Any] | None = None,
    averaged: list[dict[str, Any]] | None = None,
) -> Path:
    """Write atomically (temp file + rename), so an interrupted save never leaves a broken file.

    ``init``: for a fine-tune, the checkpoint its run started from (``train.read_init``'s facts: file,
    sha256, step, and that one's own ``init``); both kinds keep it, so a release names its lineage and
    ``step`` stays the fine-tune's own count. ``averaged``: for an average of checkpoints
    (``average_checkpoints``), each source's ``checkpoint_facts``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "config": cfg.to_dict(),
        "frame": frame.to_dict(),
        "step": int(step),
        "metrics": metrics or {},
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    if init is not None:
        blob["init"] = init
    if averaged is not None:
        blob["averaged"] = averaged
    if not strip:
        if optimizer is not None:
            blob["optimizer"] = optimizer.state_dict()
        blob["extra"] = extra or {}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, format-checked."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} file")
    if blob.get("version") != VERSION:
        raise ValueError(f"{path}: unsupported checkpoint version {blob.get('version')} (expected {VERSION})")
    return blob


def load_model(path: str | Path, device: str = "cpu") -> tuple[nn.Module, ParcoConfig, dict[str, Any]]:
    """Rebuild the network from a checkpoint: (model in eval mode, its config, the raw dict)."""
    blob = read_checkpoint(path)
    cfg = ParcoConfig.from_dict(blob["config"])
    model = build_model(cfg, fit_init=False)
    model.load_state_dict(blob["model"])
    return model.to(device).eval(), cfg, blob


def checkpoint_facts(path: str | Path, blob: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint made from ``path`` records of it: file name, sha256, step, saved_at and its
    own ``init`` (the chain, when that run was itself a fine-tune)."""
    return {
        "file": Path(path).name,
        "sha256": sha256_file(path),
        "step": int(blob["step"]),
        "saved_at": blob.get("saved_at"),
        "init": blob.get("init"),
    }


def average_checkpoints(paths: list[str | Path], out: str | Path) -> Path:
    """Write a release checkpoint at ``out`` whose floating-point weights are the element-wise mean
    of the checkpoints at ``paths`` (at least two; integer buffers must be equal). All must be the
    same network (``architecture_differences``) in the same model frame. The config, frame and step
    are the last one's; ``averaged`` records each source's ``checkpoint_facts`` and ``init`` is the
    last one's lineage, so the export names where the weights came from."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two checkpoints, got {len(paths)}")
    blobs = [read_checkpoint(p) for p in paths]
    base = blobs[-1]
    cfg, frame = ParcoConfig.from_dict(base["config"]), ModelFrame.from_dict(base["frame"])
    for p, b in zip(paths, blobs, strict=True):
        differ = architecture_differences(ParcoConfig.from_dict(b["config"]), cfg)
        if differ:
            raise ValueError(f"{p} is another network than {paths[-1]} ({', '.join(differ)} differ)")
        if ModelFrame.from_dict(b["frame"]) != frame:
            raise ValueError(f"{p} was trained in another model frame than {paths[-1]}")
        if b["model"].keys() != base["model"].keys():
            raise ValueError(f"{p} holds other tensors than {paths[-1]}")
    state: dict[str, torch.Tensor] = {}
    for k, v in base["model"].items():
        if v.is_floating_point():
            state[k] = sum(b["model"][k] for b in blobs) / len(blobs)  # in the weights' own dtype
        elif all(torch.equal(b["model"][k], v) for b in blobs):
            state[k] = v
        else:
            raise ValueError(f"integer tensor {k!r} differs between the checkpoints: it cannot be averaged")
    model = build_model(cfg, fit_init=False)
    model.load_state_dict(state)
    return save_checkpoint(
        out,
        model,
        cfg,
        frame,
        step=int(base["step"]),
        strip=True,
        init=base.get("init"),
        averaged=[checkpoint_facts(p, b) for p, b in zip(paths, blobs, strict=True)],
    )
