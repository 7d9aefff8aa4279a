"""Self-describing checkpoints: weights plus the config that built them, the world->model frame,
the training step and metrics. Export and evaluation rebuild a model from the file alone.

Two kinds share one format: a *training* checkpoint also holds the optimizer state and RNG states
(for ``--resume``); a *release* checkpoint (``strip=True``) holds only what inference needs, which is
what the repository commits as the trained default.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from parco.core.frames import ModelFrame
from parco.model.config import ParcoConfig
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
) -> Path:
    """Write atomically (temp file + rename), so an interrupted save never leaves a broken file.

    ``init``: for a fine-tune, the checkpoint its run started from (``train.read_init``'s facts: file,
    sha256, step, and that one's own ``init``); both kinds keep it, so a release names its lineage and
    ``step`` stays the fine-tune's own count."""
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
