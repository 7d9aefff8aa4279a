"""The FiLM-conditioned SIREN that maps a query point and the window's latent code to a signed distance.

f(x; z): five sine layers of 256 units, omega_0 only on the first, a linear output, and per-layer
shifts beta_l = G_l(z) added inside each sine (shift-only FiLM, paper Eq. 3). Training needs the
spatial gradient at every query (normals, Eikonal), so ``sdf_and_grad`` computes it in closed form
by a hand-written reverse pass instead of ``autograd.grad(create_graph=True)``: the same FLOPs, but
a plain graph that a single ``backward`` differentiates (about 20% faster on CPU, measured).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import torch
import torch.nn as nn

from parco.core.frames import DEFAULT_FRAME
from parco.model.config import DecoderConfig


def siren_sdf(
    x: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    out_w: torch.Tensor,
    out_b: torch.Tensor,
    omegas: list[float],
) -> torch.Tensor:
    """Sine MLP value. x (B, Q, 3); weights[l] (out, in) shared or (B, out, in) per sample; biases[l]
    broadcastable to (B, 1, out); out_w (1, H) or (B, 1, H); out_b (1,) or (B, 1, 1). Returns (B, Q)."""
    h = x
    for W, b, om in zip(weights, biases, omegas, strict=True):
        W = W if om == 1.0 else om * W  # scale the small matrix, not the (B, Q, out) product
        h = torch.sin(h @ W.transpose(-1, -2) + b)  # (B, Q, out)
    return (h @ out_w.transpose(-1, -2) + out_b).squeeze(-1)


def siren_sdf_and_grad(
    x: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    out_w: torch.Tensor,
    out_b: torch.Tensor,
    omegas: list[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Value (B, Q) and exact spatial gradient (B, Q, 3) of the same sine MLP as ``siren_sdf``.

    Reverse pass: df/dh_L = w_out, df/da_l = cos(a_l) * df/dh_l, df/dh_{l-1} = omega_l W_l^T df/da_l.
    Every op is differentiable, so a loss on the gradient back-propagates with one ``backward``.
    """
    h = x
    scaled, cosines = [], []
    for W, b, om in zip(weights, biases, omegas, strict=True):
        W = W if om == 1.0 else om * W
        a = h @ W.transpose(-1, -2) + b  # (B, Q, out)
        h = torch.sin(a)
        scaled.append(W)
        cosines.append(torch.cos(a))
    f = (h @ out_w.transpose(-1, -2) + out_b).squeeze(-1)  # (B, Q)
    g = out_w  # (1, H) or (B, 1, H): broadcasts against the first cosine
    for W, c in zip(reversed(scaled), reversed(cosines), strict=True):
        g = (g * c) @ W  # (B, Q, in)
    return f, g


class Modulators(nn.Module):
    """All L-1 modulator MLPs G_l(z) -> beta_l as one module: the first layer is one Linear to every
    layer's hidden units, the later ones batched over l with einsum (one kernel instead of L)."""

    def __init__(self, code_dim: int, n_out: int, width: int, hidden: int, n_hidden: int, init_scale: float):
        super().__init__()
        self.n_out, self.hidden = n_out, hidden
        self.inp = nn.Linear(code_dim, n_out * hidden)
        dims = [hidden] * n_hidden + [width]
        self.ws = nn.ParameterList()
        self.bs = nn.ParameterList()
        for i in range(n_hidden):
            fan_in, fan_out = dims[i], dims[i + 1]
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default
            w = torch.empty(n_out, fan_in, fan_out).uniform_(-bound, bound)
            b = torch.empty(n_out, fan_out).uniform_(-bound, bound)
            if i == n_hidden - 1:
                # Near-zero last layer: beta ~ 0 at init, so the decoder starts as an unconditioned SIREN.
                w.mul_(init_scale)
                b.zero_()
            self.ws.append(nn.Parameter(w))
            self.bs.append(nn.Parameter(b))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, d) -> shifts (B, L-1, width)."""
        h = self.inp(z).view(z.shape[0], self.n_out, self.hidden)  # (B, L-1, hidden)
        for w, b in zip(self.ws, self.bs, strict=True):
            h = torch.einsum("blh,lhk->blk", torch.relu(h), w) + b  # (B, L-1, k)
        return h


class FiLMSiren(nn.Module):
    """Shift-only FiLM SIREN decoder with ``sdf(x, z)`` and ``sdf_and_grad(x, z)``."""

    def __init__(self, cfg: DecoderConfig, code_dim: int):
        super().__init__()
        self.cfg = cfg
        H, L = cfg.hidden, cfg.n_hidden
        self.first = nn.Linear(3, H)
        self.hidden = nn.ModuleList(nn.Linear(H, H) for _ in range(L - 1))
        self.out = nn.Linear(H, 1)
        self.modulators = Modulators(code_dim, L, H, cfg.mod_hidden, cfg.mod_layers, cfg.mod_init_scale)
        self.omegas = [cfg.omega_0] + [1.0] * (L - 1)
        self.reset_siren_()

    @torch.no_grad()
    def reset_siren_(self) -> None:
        """SIREN init with omega_0 on the first layer only.

        First layer: W ~ U(-1/3, 1/3) scaled by omega_0 in the forward pass (SIREN's first layer), bias
        U(-pi, pi) so phases cover a full period. Hidden layers carry no omega, so SIREN's
        U(-sqrt(6/n)/omega, sqrt(6/n)/omega) followed by a factor omega becomes U(-sqrt(6/n), sqrt(6/n))
        directly: an arcsine-distributed input (variance 1/2) then gives pre-activations of variance
        n * (2/n) * 1/2 = 1, so every layer sees N(0, 1)-like inputs (tests check the statistics).
        The output layer uses the same bound, giving an initial f of unit scale.
        """
        self.first.weight.uniform_(-1.0 / 3, 1.0 / 3)
        self.first.bias.uniform_(-math.pi, math.pi)
        for lin in [*self.hidden, self.out]:
            bound = math.sqrt(6.0 / lin.in_features)
            lin.weight.uniform_(-bound, bound)
            lin.bias.uniform_(-1.0 / math.sqrt(lin.in_features), 1.0 / math.sqrt(lin.in_features))

    def shifts(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, d) -> beta (B, L-1, H); compute once per code, reuse for every query batch."""
        return self.modulators(z)

    def _layers(self, shifts: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        weights = [self.first.weight] + [lin.weight for lin in self.hidden]
        biases = [
            (lin.bias + shifts[:, i]).unsqueeze(1)  # (B, 1, H)
            for i, lin in enumerate([self.first, *self.hidden])
        ]
        return weights, biases

    def sdf_shifted(self, x: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
        """x (B, Q, 3), beta (B, L-1, H) -> f (B, Q)."""
        w, b = self._layers(shifts)
        return siren_sdf(x, w, b, self.out.weight, self.out.bias, self.omegas)

    def sdf(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """x (B, Q, 3) model units, z (B, d) -> signed distance (B, Q)."""
        return self.sdf_shifted(x, self.shifts(z))

    def base_sdf(self, x: torch.Tensor) -> torch.Tensor:
        """The unconditioned field (beta = 0): x (1, Q, 3) -> (1, Q)."""
        return self.sdf_shifted(x, torch.zeros(1, self.cfg.n_hidden, self.cfg.hidden))

    def base_parameters(self) -> list[nn.Parameter]:
        """The SIREN's own weights (not the modulators): what the geometric init fits."""
        return [p for n, p in self.named_parameters() if not n.startswith("modulators.")]

    def sdf_and_grad(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, Q, 3), z (B, d) -> f (B, Q), grad_x f (B, Q, 3), both differentiable w.r.t. parameters."""
        w, b = self._layers(self.shifts(z))
        return siren_sdf_and_grad(x, w, b, self.out.weight, self.out.bias, self.omegas)

    def siren_parameters(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z (B, d) -> [w0 (B, H, 3), b0 (B, H), ..., w_out (B, 1, H), b_out (B, 1)]: the fixed weights
        (omega_0 folded into the first) and the biases shifted by the FiLM modulators, so that
        ``siren_sdf`` of these with omegas 1 is ``sdf(x, z)``."""
        B = z.shape[0]
        shifts = self.shifts(z)  # (B, L, H)
        params: list[torch.Tensor] = []
        for i, (lin, om) in enumerate(zip([self.first, *self.hidden], self.omegas, strict=True)):
            w = lin.weight if om == 1.0 else om * lin.weight
            params += [w.expand(B, *w.shape), lin.bias + shifts[:, i]]
        return [*params, self.out.weight.expand(B, 1, -1), self.out.bias.expand(B, 1)]

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.sdf(x, z)


def fit_base_(
    net: nn.Module, batches: Iterable[tuple[torch.Tensor, torch.Tensor]], lr: float = 1e-4
) -> float:
    """Fit a SIREN's unconditioned field to target values, in place: one Adam step on
    ``net.base_parameters()`` per batch of points x (1, n, 3) and target SDF values y (1, n), model
    units, minimising the plain L1 mean |base_sdf(x) - y| (no gradients needed).

    ``net`` exposes ``base_sdf(x)`` and ``base_parameters()``: the FiLM-SIREN (modulators untouched)
    and INR-DOM's hypernetwork (the SIREN its heads predict for a zero trunk output) both do.
    Returns the last batch's mean absolute error.
    """
    opt = torch.optim.Adam(net.base_parameters(), lr=lr)
    err = float("nan")
    with torch.enable_grad():
        for x, y in batches:
            loss = (net.base_sdf(x) - y).abs().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            err = loss.item()
    return err


def sphere_batches(
    radius: float, steps: int, half_extent: float, n_points: int, gen: torch.Generator
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """``steps`` batches (x (1, n, 3), |x| - radius): half the points uniform in the domain
    [-half_extent, half_extent]^3, half within about 0.1 of the sphere (model units)."""
    for _ in range(steps):
        uni = (torch.rand(n_points // 2, 3, generator=gen) * 2 - 1) * half_extent
        d = torch.randn(n_points - n_points // 2, 3, generator=gen)
        d = d / d.norm(dim=-1, keepdim=True)
        near = d * (radius + 0.1 * torch.randn(d.shape[0], 1, generator=gen))
        x = torch.cat([uni, near])[None]  # (1, n, 3)
        yield x, x.norm(dim=-1) - radius


def fit_sphere_(
    net: nn.Module,
    radius: float,
    steps: int,
    half_extent: float = DEFAULT_FRAME.half_extent,
    n_points: int = 2048,
    lr: float = 1e-4,
    seed: int = 0,
) -> float:
    """Geometric init (ours): fit a SIREN's unconditioned field to |x| - radius, in place.

    The SIREN init is a random field of unit scale with zero crossings everywhere in the domain; the
    paper's losses (no off-surface term) remove them only slowly. Starting from a sphere SDF -- positive
    far out, unit gradient -- gives the Eikonal term a sane field to keep. ``fit_base_`` on
    ``sphere_batches``, so every method (see ``fit_base_``) starts from the same field. Returns the
    final mean absolute error.
    """
    gen = torch.Generator().manual_seed(seed)
    return fit_base_(net, sphere_batches(radius, steps, half_extent, n_points, gen), lr)
