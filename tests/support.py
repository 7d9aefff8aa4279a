"""Helpers shared by the test suite: the small model config the export, engine, bench and service tests
build, the tiny one the training tests train, and a runner for code that must work with torch absent."""

from __future__ import annotations

import subprocess
import sys
import textwrap

# A small ParCo-SDF (T = 4, d = 64, 64-wide decoder): exports and runs in seconds.
SMALL_MODEL = (
    "encoder.edge_widths=16,16,32",
    "encoder.emb_dim=64",
    "encoder.head_hidden=64",
    "encoder.code_dim=64",
    "encoder.k=8",
    "decoder.hidden=64",
    "decoder.mod_hidden=64",
    "aggregator.max_window=4",
    "data.points_per_frame=128",
)

# A tiny ParCo-SDF and training schedule (T = 3, 64 points): trains a few steps in seconds.
SCALE_BOUNDS = (0.7, 1.5)
"""The scale frame's bounds of the service tests' scaled bundle (``tests/service/conftest.py``)."""

TINY_TRAIN = (
    "encoder.edge_widths=16,16",
    "encoder.emb_dim=32",
    "encoder.head_hidden=32",
    "encoder.code_dim=32",
    "encoder.k=6",
    "decoder.hidden=32",
    "decoder.mod_hidden=32",
    "decoder.init=siren",
    "data.window=3",
    "data.min_window=2",
    "data.points_per_frame=64",
    "data.surface_points=128",
    "data.offsurface_points=128",
    "train.batch=2",
    "train.warmup_steps=2",
    "train.val_interval=6",
    "train.ckpt_interval=3",
    "train.log_interval=1",
    "train.device=cpu",
    "train.lr=3e-4",
)

BLOCK_TORCH = """
import sys

class _BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
        return None

sys.meta_path.insert(0, _BlockTorch())
"""


def run_without_torch(code: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter where importing torch fails; asserts it exited 0."""
    out = subprocess.run(
        [sys.executable, "-c", BLOCK_TORCH + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr
    return out
