"""INR-DOM (Song et al., 2025), our re-implementation from the ParCo-SDF paper's description: a
single-frame point encoder, a hypernetwork predicting every weight and bias of a small SIREN per
sample, and a skeleton loss tying the SDF to the band's known centerline (``losses.skeleton_loss``).

Not the authors' code: sizes and inits are ours (``InrDomConfig``). It exposes the same
``encode_frames / aggregate / encode / sdf / sdf_and_grad`` interface as ``ParcoSDF``; ``aggregate``
returns the newest frame's code, so training and evaluation treat all methods alike, and it is
``Exportable`` the same way: its hypernetwork is the bundle's modulator.
"""

from __future__ import annotations

import math
from itertools import pairwise

import torch
import torch.nn as nn

from parco.model.config import InrDomConfig, ParcoConfig
from parco.model.decoder import siren_sdf, siren_sdf_and_grad
from parco.model.encoder import FrameEncoder
from parco.model.network import Exportable


class PointNetEncoder(nn.Module):
    """Shared pointwise MLP on raw coordinates + global max pool: (F, N, 3) -> (F, d)."""

    def __init__(self, widths: tuple[int, ...], code_dim: int):
        super().__init__()
        dims = [3, *widths]
        layers: list[nn.Module] = []
        for a, b in pairwise(dims):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Linear(dims[-1], code_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.head(self.mlp(points).amax(dim=1))  # (F, d)


def siren_layer_init(layer: int, n_out: int, n_in: int, omega: float) -> tuple[torch.Tensor, torch.Tensor]:
    """SIREN's (weight, bias) for a layer computing sin(omega W h + b) (layer 0: the first layer),
    or, with omega = 1 and the hidden bound, the final linear layer."""
    if layer == 0:
        return (
            torch.empty(n_out, n_in).uniform_(-1.0 / n_in, 1.0 / n_in),
            torch.empty(n_out).uniform_(-math.pi, math.pi),
        )
    bound = math.sqrt(6.0 / n_in) / omega
    return (
        torch.empty(n_out, n_in).uniform_(-bound, bound),
        torch.empty(n_out).uniform_(-1.0 / math.sqrt(n_in), 1.0 / math.sqrt(n_in)),
    )


class HyperSiren(nn.Module):
    """z (B, d) -> per-sample parameters of a SIREN 3 -> H (x L sine layers) -> 1.

    One linear head per SIREN layer reads a shared ReLU trunk. The heads' biases hold a SIREN init of
    their layer and their weights start small relative to that layer's scale (``hyper_init_scale``), so
    at init every sample gets about the SIREN init and z only nudges it (as hypernetwork SIRENs do).
    The number of predicted parameters grows with H^2: the cost the ParCo-SDF paper contrasts FiLM with.
    """

    def __init__(self, cfg: InrDomConfig, code_dim: int):
        super().__init__()
        H, L = cfg.siren_hidden, cfg.siren_layers
        self.shapes = [(H, 3)] + [(H, H)] * (L - 1) + [(1, H)]  # (out, in) of each layer, output last
        self.omegas = [cfg.first_omega] + [cfg.hidden_omega] * (L - 1)
        dims = [code_dim] + [cfg.hyper_hidden] * cfg.hyper_layers
        trunk: list[nn.Module] = []
        for a, b in pairwise(dims):
            trunk += [nn.Linear(a, b), nn.ReLU()]
        self.trunk = nn.Sequential(*trunk)
        self.heads = nn.ModuleList(nn.Linear(dims[-1], o * i + o) for o, i in self.shapes)
        with torch.no_grad():
            for l, (head, (o, i)) in enumerate(zip(self.heads, self.shapes, strict=True)):
                omega = self.omegas[min(l, L - 1)]  # the output layer takes the last sine layer's bound
                w, b = siren_layer_init(l, o, i, omega)
                head.bias.copy_(torch.cat([w.flatten(), b]))
                # Deviation from that init, relative to the layer's own weight scale (which spans 1/3
                # for the first layer to sqrt(6/H)/omega for the others).
                head.weight.normal_(0.0, cfg.hyper_init_scale * w.abs().max().item() / math.sqrt(dims[-1]))

    @property
    def n_predicted(self) -> int:
        """Parameters predicted per sample."""
        return sum(o * i + o for o, i in self.shapes)

    def forward(self, z: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """[(W (B, out, in), b (B, 1, out))] for every layer, the output layer last."""
        h = self.trunk(z)  # (B, hyper_hidden)
        return self._unflatten([head(h) for head in self.heads])

    def _unflatten(self, flat: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        out = []
        for p, (o, i) in zip(flat, self.shapes, strict=True):  # p (B, o*i + o)
            out.append((p[:, : o * i].reshape(-1, o, i), p[:, o * i :].reshape(-1, 1, o)))
        return out

    def siren(self, params: list[tuple[torch.Tensor, torch.Tensor]]):
        """Per-layer parameters -> the ``siren_sdf`` arguments (weights, biases, out_w, out_b, omegas)."""
        *hidden, (out_w, out_b) = params
        return [w for w, _ in hidden], [b for _, b in hidden], out_w, out_b, self.omegas

    def siren_parameters(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z (B, d) -> [w0 (B, H, 3), b0 (B, H), ..., w_out (B, 1, H), b_out (B, 1)], every weight
        predicted per sample and each layer's omega folded into it (``Exportable.siren_parameters``)."""
        layers = self(z)  # [(W (B, out, in), b (B, 1, out))], output layer last
        params: list[torch.Tensor] = []
        for (w, b), om in zip(layers[:-1], self.omegas, strict=True):
            params += [w if om == 1.0 else om * w, b[:, 0]]
        w_out, b_out = layers[-1]
        return [*params, w_out, b_out[:, 0]]

    def base_sdf(self, x: torch.Tensor) -> torch.Tensor:
        """The SIREN the heads predict for a zero trunk output (their biases): x (1, Q, 3) -> (1, Q)."""
        return siren_sdf(x, *self.siren(self._unflatten([head.bias[None] for head in self.heads])))

    def base_parameters(self) -> list[nn.Parameter]:
        """The heads' biases, which hold that base SIREN (the geometric init fits only these)."""
        return [head.bias for head in self.heads]


class InrDom(nn.Module, Exportable):
    """Single-frame encoder + hypernetwork SIREN, with the ParcoSDF interface."""

    def __init__(self, cfg: ParcoConfig):
        super().__init__()
        self.cfg = cfg
        ic = cfg.inr_dom
        d = cfg.encoder.code_dim
        if ic.encoder == "dgcnn":
            self.frame_encoder: nn.Module = FrameEncoder(cfg.encoder)
        else:
            self.frame_encoder = PointNetEncoder(ic.pointnet_widths, d)
        self.hyper = HyperSiren(ic, d)

    def encode_frames(self, points: torch.Tensor) -> torch.Tensor:
        """(B, T, N, 3) -> (B, T, d)."""
        B, T, N, _ = points.shape
        return self.frame_encoder(points.reshape(B * T, N, 3)).view(B, T, -1)

    def aggregate(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, T', d) -> the newest frame's code (B, d): INR-DOM sees one frame."""
        return codes[:, -1]

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, T', N, 3) -> (B, d), encoding only the newest frame."""
        return self.encode_frames(obs[:, -1:])[:, 0]

    def _siren(self, z: torch.Tensor):
        return self.hyper.siren(self.hyper(z))

    def sdf(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """(B, Q, 3), (B, d) -> (B, Q)."""
        return siren_sdf(x, *self._siren(z))

    def sdf_and_grad(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Q, 3), (B, d) -> f (B, Q), grad_x f (B, Q, 3)."""
        return siren_sdf_and_grad(x, *self._siren(z))

    def siren_parameters(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z (B, d) -> the hypernetwork's SIREN for each code (``Exportable.siren_parameters``)."""
        return self.hyper.siren_parameters(z)

    def forward(self, obs: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.sdf(queries, self.encode(obs))
