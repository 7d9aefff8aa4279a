"""The temporal geometry encoder E: each partial observation becomes a frame code, the window's codes
are fused by self-attention into z^t (paper Sec. III-A).

Three stages: learnable Fourier features gamma(p) = [cos 2 pi B p, sin 2 pi B p]; a DGCNN over the
lifted points (k-NN graph rebuilt from the current features before each EdgeConv, max aggregation,
pointwise MLP, global max + mean pooling) giving one code per frame; attention over the stacked codes.

The frame encoder is exported to ONNX as points (N, 3) -> code (d) with a dynamic N, so it uses only
matmul, topk, gather and reductions, and no data-dependent Python control flow. It needs N >= k.
"""

from __future__ import annotations

import math
from itertools import pairwise

import torch
import torch.nn as nn
import torch.nn.functional as F

from parco.model.config import AggregatorConfig, EncoderConfig


class FourierFeatures(nn.Module):
    """gamma(p) = [cos(2 pi B p), sin(2 pi B p)] with a learnable B (m, 3), initialised N(0, std^2)."""

    def __init__(self, n_bases: int, std: float):
        super().__init__()
        self.B = nn.Parameter(torch.randn(n_bases, 3) * std)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        proj = 2.0 * math.pi * (p @ self.B.t())  # (..., m)
        return torch.cat([torch.cos(proj), torch.sin(proj)], dim=-1)  # (..., 2m)


REPEAT_TOLERANCE = 1e-6
"""Points closer than this in every coordinate (model units: 0.15 micrometres for the default frame)
are one point repeated: a copy turned by a test-time view may differ from its original in the last bit."""


@torch.no_grad()
def repeats(points: torch.Tensor) -> torch.Tensor:
    """(F, N) float, 1 where a point repeats an earlier point of its frame (points (F, N, 3), within
    ``REPEAT_TOLERANCE``): a cloud of M < N points brought up to N (``core.sampling.fixed_count``) has
    N - M of them."""
    p = points.float()

    def near(c: int) -> torch.Tensor:
        return (p[..., :, None, c] - p[..., None, :, c]).abs() <= REPEAT_TOLERANCE

    same = near(0) & near(1) & near(2)  # (F, N, N): [i, j]
    n = torch.arange(p.shape[-2], device=p.device)
    earlier = (n[:, None] < n[None, :]).to(p.dtype)  # i < j
    return (same.to(p.dtype) * earlier).amax(dim=-2)


@torch.no_grad()
def knn(x: torch.Tensor, k: int, repeated: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (F, N, k) of each point's k nearest neighbours (itself included) under the Euclidean
    distance of the features x (F, N, C). The graph carries no gradient, as in DGCNN. ``repeated``
    (F, N; ``repeats``): those points rank after every other, nearest first (a repeat has its
    original's features, so it stands in for it only where the frame has fewer than k distinct points)."""
    sq = (x * x).sum(-1)  # (F, N)
    d2 = sq.unsqueeze(-1) + sq.unsqueeze(-2) - 2.0 * (x @ x.transpose(-1, -2))  # (F, N, N)
    if repeated is not None:
        beyond = d2.amax(dim=-1, keepdim=True).clamp_min(0.0) + 1.0  # past every distance in the row
        d2 = d2 + repeated.to(d2.dtype).unsqueeze(-2) * beyond
    return d2.topk(k, dim=-1, largest=False, sorted=False).indices


def gather_max(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """max over j in N(i) of t_j, per channel: t (F, N, C), idx (F, N, k) -> (F, N, C).

    The winning neighbour of each (point, channel) is found without autograd and only it is gathered
    with autograd, so the backward is one (F, N, C) scatter instead of amax's (F, N, k, C) mask
    arithmetic and index_add (3x faster fwd+bwd on CPU, measured). Same value; on exact ties
    (duplicated points) the gradient goes to one tied neighbour instead of being split among them.
    """
    Fr, N, C = t.shape
    k = idx.shape[-1]
    with torch.no_grad():
        flat = (idx + torch.arange(Fr, device=idx.device).view(Fr, 1, 1) * N).reshape(Fr * N * k)
        nb = t.reshape(Fr * N, C).index_select(0, flat).view(Fr, N, k, C)
        src = torch.gather(idx, 2, nb.max(dim=2).indices)  # (F, N, C): the winning neighbour
    return torch.gather(t, 1, src)


class EdgeConv(nn.Module):
    """x_i' = max_j LeakyReLU(Theta (x_j - x_i) + Phi x_i), then an optional per-point LayerNorm.

    With a single linear edge function and a monotone activation the max commutes inward:
    max_j act(Phi x_i - Theta x_i + Theta x_j) = act(Phi x_i - Theta x_i + max_j Theta x_j), so no
    (F, N, k, C) matmul is ever formed, only one gather of Theta x. This is DGCNN's EdgeConv (one
    1x1 conv per layer) with the normalisation moved after the aggregation, where it cannot break the
    identity (BatchNorm also depended on the batch; LayerNorm does not).
    """

    def __init__(self, c_in: int, c_out: int, norm: str):
        super().__init__()
        self.c_out = c_out
        self.lin = nn.Linear(c_in, 2 * c_out)  # [Theta; Phi] in one matmul
        self.norm = nn.LayerNorm(c_out) if norm == "layer" else nn.Identity()

    def forward(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        theta, phi = self.lin(x).split(self.c_out, dim=-1)  # (F, N, C') each
        return self.norm(F.leaky_relu(phi - theta + gather_max(theta, idx), 0.2))


class FrameEncoder(nn.Module):
    """One partial observation (F, N, 3) in model units -> frame codes (F, d); permutation-invariant."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.fourier = FourierFeatures(cfg.n_fourier, cfg.fourier_std)
        widths = [2 * cfg.n_fourier, *cfg.edge_widths]
        self.convs = nn.ModuleList(EdgeConv(a, b, cfg.norm) for a, b in pairwise(widths))
        self.point_mlp = nn.Linear(sum(cfg.edge_widths), cfg.emb_dim)
        self.point_norm = nn.LayerNorm(cfg.emb_dim) if cfg.norm == "layer" else nn.Identity()
        pooled = cfg.emb_dim * (2 if cfg.pooling == "max_mean" else 1)
        self.head = nn.Sequential(
            nn.Linear(pooled, cfg.head_hidden), nn.LeakyReLU(0.2), nn.Linear(cfg.head_hidden, cfg.code_dim)
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        rep = repeats(points) if self.cfg.distinct else None  # (F, N)
        h = self.fourier(points)  # (F, N, 2m)
        graph_on = points if self.cfg.first_graph == "xyz" else h
        outs = []
        for conv in self.convs:
            h = conv(h, knn(graph_on, self.cfg.k, rep))  # (F, N, C_l)
            outs.append(h)
            graph_on = h  # dynamic graph: the next layer's neighbours come from these features
        h = self.point_norm(F.leaky_relu(self.point_mlp(torch.cat(outs, dim=-1)), 0.2))  # (F, N, E)
        pooled = h.amax(dim=1)  # a repeat has its original's features: the max is the distinct points'
        if self.cfg.pooling == "max_mean":
            if rep is None:
                mean = h.mean(dim=1)
            else:  # each distinct point once
                w = (1.0 - rep).to(h.dtype).unsqueeze(-1)  # (F, N, 1)
                mean = (h * w).sum(dim=1) / w.sum(dim=1)
            pooled = torch.cat([pooled, mean], dim=-1)  # (F, 2E)
        return self.head(pooled)  # (F, d)


class SelfAttention(nn.Module):
    """softmax(Q K^T / sqrt(d_head)) V with Q, K, V = Z W_Q, Z W_K, Z W_V (no biases, as the paper)."""

    def __init__(self, d: int, n_heads: int, out_proj: bool):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d, 3 * d, bias=False)
        self.proj = nn.Linear(d, d) if out_proj else nn.Identity()

    def forward(self, z: torch.Tensor, causal: bool) -> torch.Tensor:
        B, T, d = z.shape
        q, k, v = (
            t.view(B, T, self.n_heads, d // self.n_heads).transpose(1, 2)
            for t in self.qkv(z).split(d, dim=-1)
        )  # (B, h, T, d_h) each
        att = (q @ k.transpose(-1, -2)) / math.sqrt(d // self.n_heads)  # (B, h, T, T)
        if causal:
            future = torch.ones(T, T, dtype=torch.bool, device=z.device).triu(1)
            att = att.masked_fill(future, float("-inf"))
        y = att.softmax(dim=-1) @ v  # (B, h, T, d_h)
        return self.proj(y.transpose(1, 2).reshape(B, T, d))


class AttentionBlock(nn.Module):
    """ "transformer": pre-LN residual attention + FFN; "plain": the paper's bare Z <- Attn(Z)."""

    def __init__(self, d: int, cfg: AggregatorConfig):
        super().__init__()
        self.transformer = cfg.block == "transformer"
        self.causal = cfg.causal
        self.attn = SelfAttention(d, cfg.n_heads, out_proj=self.transformer)
        if self.transformer:
            self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
            hidden = cfg.ffn_mult * d
            self.ffn = nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, d))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if not self.transformer:
            return self.attn(z, self.causal)
        z = z + self.attn(self.ln1(z), self.causal)
        return z + self.ffn(self.ln2(z))


class TemporalAggregator(nn.Module):
    """Stacked frame codes Z (B, T', d), oldest first, 1 <= T' <= max_window -> z^t (B, d) at the newest."""

    def __init__(self, d: int, cfg: AggregatorConfig):
        super().__init__()
        self.cfg = cfg
        learned = cfg.positional == "learned"
        self.pos = nn.Parameter(torch.randn(cfg.max_window, d) * 0.02) if learned else None
        self.blocks = nn.ModuleList(AttentionBlock(d, cfg) for _ in range(cfg.n_layers))

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        z = codes
        if self.pos is not None:
            # Indexed from the window's end (row 0 = newest frame) so shorter windows reuse the same rows.
            z = z + self.pos[: codes.shape[1]].flip(0)  # (B, T', d)
        for block in self.blocks:
            z = block(z)
        return z[:, -1]
