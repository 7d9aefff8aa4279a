"""Training-step profile: fp32 against bf16 autocast (AMX or AVX512-BF16 units), side by side in one run.

    python -m parco.bench.train_step --data data/broad --preset broad --steps 6 --rounds 2

Both modes train the same freshly initialised network on the same pre-built batches; rounds
alternate (fp32, bf16, fp32, bf16, ...) so drift in the machine's load hits both alike. Prints the
median step time of each round (the first step of a round is warm-up and left out), their ratio and
the loss after the last step, and writes the same as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from parco.model.config import apply_overrides, get_preset
from parco.model.data.dataset import BandDataset
from parco.model.data.windows import WindowDataset
from parco.model.network import build_model
from parco.model.train import Batches, Objective, window_config


def profile(data: str, preset: str, steps: int, rounds: int, threads: int, overrides: list[str]) -> dict:
    if steps < 2:
        raise ValueError(f"steps must be at least 2 (the first of a round is warm-up), got {steps}")
    torch.set_num_threads(threads)
    cfg = apply_overrides(get_preset(preset), overrides)
    ds = WindowDataset(BandDataset(data), "train", window_config(cfg, cfg.data.observation, augment=True))
    maker = Batches(ds, cfg, start=0, steps=0)  # the training batches, built here (no prefetch)
    batches = [maker.make(i) for i in range(steps)]
    out: dict = {"preset": preset, "threads": threads, "steps": steps, "rounds": []}
    for r in range(2 * rounds):
        mode = "fp32" if r % 2 == 0 else "bf16"
        run_cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision=mode))
        torch.manual_seed(0)
        model = build_model(run_cfg, fit_init=False)
        objective = Objective(model, run_cfg, torch.device("cpu"))  # the training step's forward pass
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr)
        times = []
        for batch in batches:
            t0 = time.perf_counter()
            losses = objective(batch)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        row = {
            "mode": mode,
            "median_step_s": float(np.median(times[1:])),
            "loss": float(losses["total"].detach()),
        }
        out["rounds"].append(row)
        print(f"{mode}: median step {row['median_step_s']:.3f} s, loss after {steps} steps {row['loss']:.2f}")
    med = {
        m: float(np.median([r["median_step_s"] for r in out["rounds"] if r["mode"] == m]))
        for m in ("fp32", "bf16")
    }
    out["median_step_s"] = med
    out["bf16_over_fp32"] = med["bf16"] / med["fp32"]
    print(f"bf16 / fp32 step time: {out['bf16_over_fp32']:.2f}x")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/broad")
    p.add_argument("--preset", default="broad")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    res = profile(a.data, a.preset, a.steps, a.rounds, a.threads, a.set)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
