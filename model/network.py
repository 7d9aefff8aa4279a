"""ParCo-SDF as one module, and ``build_model(cfg)``, which also builds the ablation and the baseline.

Every method exposes the same interface, so training, evaluation and export treat them alike:
``encode_frames`` (B, T, N, 3) -> (B, T, d), ``aggregate`` (B, T, d) -> z (B, d), ``encode`` (both,
computing only what the method uses), ``sdf(x, z)`` (B, Q, 3) x (B, d) -> (B, Q), ``sdf_and_grad`` and
``forward(obs, queries)``. What export needs besides is the ``Exportable`` interface below.
"""

from __future__ import annotations

import abc

import numpy as np
import torch
import torch.nn as nn

from parco.core.frames import DEFAULT_FRAME, ModelFrame
from parco.core.manifest import SirenLayout
from parco.model.config import ParcoConfig
from parco.model.data.band import rest_tube
from parco.model.decoder import FiLMSiren, fit_sphere_
from parco.model.encoder import FrameEncoder, TemporalAggregator


class Exportable(abc.ABC):
    """What ``parco.export`` reads of a network, and all it reads: the bundle's graphs are cut where
    the data rate changes (one cloud, one window, one query batch), and each network says what goes
    into each cut.

    - ``frame_encoder``: the module run once per incoming cloud, points (F, N, 3) model units ->
      frame codes (F, d);
    - ``aggregate``: a window's codes -> z, once per window;
    - ``siren_parameters``: the modulator, z -> every weight and bias of the window's sine MLP;
    - ``siren_layout``: the names and shapes of those parameters, i.e. the decoder graphs' inputs;
    - ``sdf_and_grad``: the torch field the exported graphs must reproduce (the export self-check).
    """

    cfg: ParcoConfig
    frame_encoder: nn.Module

    @abc.abstractmethod
    def aggregate(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, T', d) codes, oldest first -> z (B, d) at the newest frame."""

    @abc.abstractmethod
    def siren_parameters(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z (B, d) -> the window's sine MLP as plain tensors [w0 (B, H, 3), b0 (B, H), ...,
        w_out (B, 1, H), b_out (B, 1)], every omega folded into its weights: ``siren_sdf`` of these
        with all omegas 1 is ``sdf(x, z)``."""

    @abc.abstractmethod
    def sdf_and_grad(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Q, 3), (B, d) -> f (B, Q), grad_x f (B, Q, 3)."""

    def siren_layout(self) -> SirenLayout:
        """The layout of ``siren_parameters`` (per sample, batch axis dropped), read off a zero code."""
        with torch.no_grad():
            params = self.siren_parameters(torch.zeros(1, self.cfg.encoder.code_dim))
        n = (len(params) - 2) // 2
        return SirenLayout(
            n_layers=n,
            hidden=int(params[1].shape[-1]),
            param_names=[s for i in range(n) for s in (f"w{i}", f"b{i}")] + ["w_out", "b_out"],
            param_shapes=[list(p.shape[1:]) for p in params],
        )


class ParcoSDF(nn.Module, Exportable):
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

    def siren_parameters(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z (B, d) -> the FiLM-shifted SIREN's parameters (``Exportable.siren_parameters``)."""
        return self.decoder.siren_parameters(z)

    def forward(self, obs: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """(B, T', N, 3) window, (B, Q, 3) queries -> (B, Q) signed distances."""
        return self.sdf(queries, self.encode(obs))


def build_model(cfg: ParcoConfig, fit_init: bool = True, frame: ModelFrame = DEFAULT_FRAME) -> nn.Module:
    """The network ``cfg.method`` names, seeded from ``cfg.train.seed``.

    ``fit_init=False`` skips the sphere pre-fit of ``decoder.init == "sphere"``: pass it when the weights
    are about to be loaded from a checkpoint anyway. ``frame``: the fit samples its model domain.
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
            half_extent=frame.half_extent,
            seed=cfg.train.seed,
        )
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ----------------------------------------------------------------------------- step benchmark


def _band_batch(B: int, T: int, N: int, S: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Points of the band at rest (``rest_tube``, model units) in the shapes of a training batch; the
    benchmark only needs realistic sizes, not a dataset."""
    tube = rest_tube()
    obs, _ = tube.sample_surface(B * T * N, rng)
    surf, nrm = tube.sample_surface(B * S, rng)

    def batched(a: np.ndarray, *shape: int) -> torch.Tensor:
        return torch.from_numpy(a.astype(np.float32)).reshape(*shape)

    M = len(tube.points)
    return {
        "observations": batched(obs, B, T, N, 3),
        "surface_points": batched(surf, B, S, 3),
        "surface_normals": batched(nrm, B, S, 3),
        "centerline": batched(tube.points, 1, M, 3).expand(B, M, 3),
        "centerline_radii": batched(tube.radii, 1, M).expand(B, M),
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
    rng = np.random.default_rng(0)
    d, B, h = cfg.data, cfg.train.batch, DEFAULT_FRAME.half_extent
    times = []
    for i in range(warmup + steps):
        batch = _band_batch(B, d.window, d.points_per_frame, d.surface_points, rng)
        t0 = time.perf_counter()
        off = sample_offsurface(batch["surface_points"], d.offsurface_points, h, d.near_std, gen)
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
