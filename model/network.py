"""ParCo-SDF as one module, and ``build_model(cfg)``, which also builds the ablation and the baseline.

Every method exposes the same interface, so training, evaluation and export treat them alike:
``encode_frames`` (B, T, N, 3) -> (B, T, d), ``aggregate`` (B, T, d) -> z (B, d), ``encode`` (both,
computing only what the method uses), ``sdf(x, z)`` (B, Q, 3) x (B, d) -> (B, Q), ``sdf_and_grad`` and
``forward(obs, queries)``. ``frame_encoder`` is the per-frame module that export turns into ONNX.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from parco.model.config import ParcoConfig
from parco.model.decoder import FiLMSiren, fit_sphere_
from parco.model.encoder import FrameEncoder, TemporalAggregator


class ParcoSDF(nn.Module):
    """Frame encoder + temporal self-attention + FiLM-SIREN.

    With ``method == "parco_no_temporal"`` (ParCo-SDF^-T) only the newest frame's code enters the same
    attention blocks: attention over one token reduces to its value/FFN path, so the ablation keeps the
    parameter count and the depth of the full model and differs only in seeing one frame.
    """

    def __init__(self, cfg: ParcoConfig):
        super().__init__()
        if cfg.method not in ("parco", "parco_no_temporal"):
            raise ValueError(f"ParcoSDF builds the parco methods, not {cfg.method!r}")
        self.cfg = cfg
        self.temporal = cfg.method == "parco"
        d = cfg.encoder.code_dim
        self.frame_encoder = FrameEncoder(cfg.encoder)
        self.aggregator = TemporalAggregator(d, cfg.aggregator)
        self.decoder = FiLMSiren(cfg.decoder, d)

    def encode_frames(self, points: torch.Tensor) -> torch.Tensor:
        """(B, T, N, 3) -> frame codes (B, T, d); frames are encoded independently."""
        B, T, N, _ = points.shape
        return self.frame_encoder(points.reshape(B * T, N, 3)).view(B, T, -1)

    def aggregate(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, T', d), oldest first -> z^t (B, d)."""
        return self.aggregator(codes if self.temporal else codes[:, -1:])

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, T', N, 3) window -> z^t (B, d); the ablation encodes only the newest frame."""
        return self.aggregate(self.encode_frames(obs if self.temporal else obs[:, -1:]))

    def sdf(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """(B, Q, 3), (B, d) -> (B, Q)."""
        return self.decoder.sdf(x, z)

    def sdf_and_grad(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Q, 3), (B, d) -> f (B, Q), grad_x f (B, Q, 3), differentiable for the losses."""
        return self.decoder.sdf_and_grad(x, z)

    def forward(self, obs: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """(B, T', N, 3) window, (B, Q, 3) queries -> (B, Q) signed distances."""
        return self.sdf(queries, self.encode(obs))


def build_model(cfg: ParcoConfig, fit_init: bool = True) -> nn.Module:
    """The network ``cfg.method`` names, seeded from ``cfg.train.seed``.

    ``fit_init=False`` skips the sphere pre-fit of ``decoder.init == "sphere"``: pass it when the weights
    are about to be loaded from a checkpoint anyway.
    """
    cfg.validate()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        if cfg.method == "inr_dom":
            from parco.model.baselines.inr_dom import InrDom

            model: nn.Module = InrDom(cfg)
            field: nn.Module = model.hyper
        else:
            model = ParcoSDF(cfg)
            field = model.decoder
    if fit_init and cfg.decoder.init == "sphere":
        fit_sphere_(
            field,
            cfg.decoder.sphere_radius,
            cfg.decoder.sphere_fit_steps,
            half_extent=cfg.data.domain_half_extent,
            seed=cfg.train.seed,
        )
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ----------------------------------------------------------------------------- step benchmark


def _torus_batch(B: int, T: int, N: int, S: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Random points of a flat torus (R = 0.5, r = 0.167 model units, the rest band) in the shapes of a
    training batch; the benchmark only needs realistic sizes, not a dataset."""

    def torus(*shape: int) -> tuple[torch.Tensor, torch.Tensor]:
        u, v = (torch.rand(*shape, generator=gen) * 2 * torch.pi for _ in range(2))
        n = torch.stack([torch.cos(u) * torch.cos(v), torch.sin(u) * torch.cos(v), torch.sin(v)], -1)
        c = torch.stack([torch.cos(u), torch.sin(u), torch.zeros_like(u)], -1) * 0.5
        return c + n * 0.167, n

    obs, _ = torus(B, T, N)
    surf, nrm = torus(B, S)
    return {
        "observations": obs,
        "surface_points": surf,
        "surface_normals": nrm,
        "centerline": torch.stack(
            [torch.cos(torch.linspace(0, 6.28, 48)), torch.sin(torch.linspace(0, 6.28, 48)), torch.zeros(48)],
            -1,
        ).expand(B, 48, 3)
        * 0.5,
        "centerline_radii": torch.full((B, 48), 0.167),
    }


def benchmark_step(cfg: ParcoConfig, steps: int = 10, warmup: int = 2) -> dict[str, float]:
    """Seconds per full training step (encode + losses with the gradient pass + backward + AdamW) on
    synthetic batches of ``cfg``'s sizes, on the current device setting of torch (CPU here)."""
    import time

    from parco.model.losses import sample_offsurface, sdf_losses

    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    model = build_model(cfg, fit_init=False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    gen = torch.Generator().manual_seed(0)
    d, B = cfg.data, cfg.train.batch
    times = []
    for i in range(warmup + steps):
        batch = _torus_batch(B, d.window, d.points_per_frame, d.surface_points, gen)
        t0 = time.perf_counter()
        off = sample_offsurface(
            batch["surface_points"], d.offsurface_points, d.domain_half_extent, d.near_std, gen
        )
        z = model.encode(batch["observations"])
        skel = cfg.method == "inr_dom"
        losses = sdf_losses(
            model.sdf_and_grad,
            z,
            batch["surface_points"],
            batch["surface_normals"],
            off,
            cfg.loss,
            centerline=batch["centerline"] if skel else None,
            centerline_radii=batch["centerline_radii"] if skel else None,
        )
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        if cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    s = sorted(times)[len(times) // 2]
    # The minimum estimates the uncontended time when other processes share the cores.
    return {
        "s_per_step": s,
        "min_s_per_step": min(times),
        "samples_per_s": B / s,
        "params": float(count_parameters(model)),
    }


if __name__ == "__main__":
    import argparse

    from parco.model.config import apply_overrides, get_preset

    ap = argparse.ArgumentParser(description="Time a full training step on synthetic data.")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--method", default="parco")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("overrides", nargs="*", help="section.field=value")
    args = ap.parse_args()
    config = apply_overrides(get_preset(args.preset, args.method), args.overrides)
    r = benchmark_step(config, args.steps)
    print(
        f"{args.preset}/{args.method} {' '.join(args.overrides)}: {r['s_per_step']:.3f} s/step median "
        f"({r['min_s_per_step']:.3f} min), {r['samples_per_s']:.2f} samples/s, "
        f"{r['params'] / 1e6:.2f} M params, threads={torch.get_num_threads()}"
    )
