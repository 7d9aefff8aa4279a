"""``parco train`` under torchrun: two CPU processes (gloo) train in lock-step, resume, and leave the
run folder a single process leaves."""

import json
import os
import re
import subprocess
import sys

import pytest

from parco.model.checkpoint import load_model, read_checkpoint
from parco.model.config import apply_overrides, get_preset
from parco.model.train import train, weights_digest
from tests.support import SMALL_MODEL

TINY_RUN = [
    *SMALL_MODEL,
    "decoder.init=siren",  # no sphere pre-fit: start-up in seconds
    "data.window=3",
    "data.min_window=2",
    "data.surface_points=128",
    "data.offsurface_points=128",
    "train.batch=2",  # one window per rank
    "train.warmup_steps=2",
    "train.log_interval=1",
    "train.num_threads=1",
]


def torchrun(data, out, *args: str) -> str:
    """``parco train`` on 2 CPU processes; returns its stdout (rank 0 reports)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "parco.cli", "train", "--data", str(data), "--out", str(out), "--device", "cpu",
           "--quiet", *(f"--set={s}" for s in TINY_RUN), *args]  # fmt: skip
    # faulthandler: should a rank ever abort, its Python threads' stacks are in the failure message.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    return run.stdout


def rank_digests(stdout: str) -> list[str]:
    (line,) = re.findall(r"^weights sha256 by rank: (.*)$", stdout, re.MULTILINE)
    return line.split(", ")


@pytest.mark.slow
def test_two_processes_train_resume_and_save_the_single_process_format(tiny_data, tmp_path):
    out = tmp_path / "ddp"
    first = torchrun(tiny_data, out, "--steps", "2")
    assert "DDP on 2 processes (gloo): batch 1 per rank, effective batch 2" in first
    d0, d1 = rank_digests(first)
    assert d0 == d1
    # Resume to step 4: every rank loads last.pt, and the ranks still agree at the end.
    second = torchrun(tiny_data, out, "--steps", "4", "--resume")
    d0, d1 = rank_digests(second)
    assert d0 == d1
    assert json.loads(second[second.index("{") :])["out"] == str(out)  # one report, from rank 0

    model, _, blob = load_model(out / "last.pt")
    assert blob["step"] == 4
    assert weights_digest(model) == d0  # the checkpoint holds what both ranks held
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4]  # one writer, resumed
    assert [r["step"] for r in rows if r["kind"] == "val"] == [2, 4]

    # The same files, checkpoint fields and weight names as a single-process run of the config.
    cfg = apply_overrides(get_preset("cpu"), [*TINY_RUN, "train.steps=1", "train.device=cpu"])
    single = tmp_path / "single"
    train(cfg, tiny_data, single, progress=False, val_windows=4, val_meshes=1, val_resolution=24)
    one = read_checkpoint(single / "last.pt")
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in single.iterdir())
    assert set(blob) == set(one) and set(blob["extra"]) == set(one["extra"])
    assert list(blob["model"]) == list(one["model"])  # no "module." prefixes
    assert read_checkpoint(out / "best.pt").get("optimizer") is None
