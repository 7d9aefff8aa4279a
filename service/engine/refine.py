"""Test-time refinement: nudge a window's FiLM shifts so the surface passes through what was seen.

The feed-forward network predicts the window's sine-MLP parameters once (``modulator.onnx``); its
surface can miss the observed points by millimetres to centimetres. Refinement keeps every weight
and moves only the sine layers' biases (where the FiLM shifts live) and the output bias, a few Adam
steps on

    L(b) = mean_i huber_delta(f(x_i; b))  +  lambda * mean_j (f(y_j; b) - f(y_j; b_0))^2

over the newest frame's points x_i (a sparse frame's with the window's: ``window_below``; those the
feed-forward field already puts within ``trim`` of its surface: strays and outliers do not pull) and
reference points y_j spread over the domain, whose feed-forward values it must keep (so the field
away from the observations, and the parts of the band nobody saw, stay the network's prediction).
The gradient is the closed-form reverse pass of the sine MLP with respect to its biases, in numpy.
Everything is deterministic given the window.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from parco.service.engine.siren import SirenParams


@dataclass(frozen=True)
class RefineConfig:
    """How many steps, how fast, and what holds the rest of the field in place (model units)."""

    steps: int = 0
    """Adam steps (0: no refinement)."""
    lr: float = 0.01
    """Adam step size on the biases."""
    delta: float = 0.01
    """Huber threshold of the observation term (0.01 units = 1.5 mm): beyond it the pull is constant."""
    trim: float = 0.2
    """Points whose feed-forward |f| exceeds this (3 cm) are treated as strays and ignored."""
    reference_points: int = 1024
    """Reference points y_j, uniform in the domain."""
    keep: float = 1.0
    """lambda: weight of keeping the feed-forward values at the reference points."""
    seed: int = 0
    """Seed of the reference points."""
    guard_resolution: int = 0
    """Topology guard (``SDFField.refine_to``): mesh the feed-forward and the refined field at this
    resolution and keep the refinement only if both surfaces have the same genus and components
    (refinement is meant to move the surface onto the points, not to open or close a hole); 0: off."""
    fallback_steps: tuple[int, ...] = ()
    """When the guard undoes the full refinement: shorter stretches of the same refinement (step
    counts below ``steps``), tried longest first; the first whose surface passes the guard is kept."""
    open_ratio: float = 0.0
    """The guard also passes a refinement that gives a feed-forward surface without a hole (genus 0,
    which no band has) the ring's one hole (genus 1, one connected surface), when the refined field
    fits the newest frame within the engine's residual alarms and its median residual is at most this
    share of the feed-forward one: the points ask for the hole. 0: any change of topology is undone."""

    window_below: int | None = 0
    """When the newest frame holds fewer than this many points inside the domain (a far or grazing
    camera), the refinement fits the window's older frames' points too (``Engine.fit_points``): the
    band moved since they were taken, but by less than the Huber threshold in a window, while a few
    dozen points leave most of the surface free. 0: the newest frame's points alone; None: the
    bundle's points per frame, below which its prepared points repeat (``Engine.window_below``)."""

    @property
    def shorter_steps(self) -> tuple[int, ...]:
        """The ``fallback_steps`` the guard tries, longest first: distinct, and between 0 and ``steps``."""
        return tuple(sorted({s for s in self.fallback_steps if 0 < s < self.steps}, reverse=True))


def _forward(p: SirenParams, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """f(x) (N,) and the cosines of every sine layer's pre-activation (for the reverse pass)."""
    cos, inp = [], x
    for w, b in zip(p.weights, p.biases, strict=True):
        a = inp @ w
        a += b
        cos.append(np.cos(a))
        np.sin(a, out=a)
        inp = a
    return inp @ p.w_out + p.b_out, cos


def _bias_grads(p: SirenParams, cos: list[np.ndarray], coef: np.ndarray) -> list[np.ndarray]:
    """Gradients of sum_i coef_i f(x_i) with respect to each sine layer's bias (the output bias's is
    sum_i coef_i)."""
    g = (coef[:, None] * p.w_out[None, :]) * cos[-1]  # (N, H): d/d a_L
    grads: list[np.ndarray] = [np.empty(0)] * len(p.weights)
    for layer in range(len(p.weights) - 1, -1, -1):
        grads[layer] = g.sum(axis=0, dtype=np.float64)
        if layer:
            g = g @ p.weights[layer].T
            g *= cos[layer - 1]
    return grads


def refine(p: SirenParams, observed: np.ndarray, half_extent: float, cfg: RefineConfig) -> SirenParams:
    """The window's parameters with refined biases (``cfg.steps`` Adam steps), or ``p`` unchanged."""
    return refine_path(p, observed, half_extent, cfg, (cfg.steps,))[-1]


def refine_path(
    p: SirenParams, observed: np.ndarray, half_extent: float, cfg: RefineConfig, at: tuple[int, ...]
) -> list[SirenParams]:
    """The parameters after each step count in ``at`` (ascending, at most ``cfg.steps``) of one
    refinement: points along the same path, so a shorter stretch costs nothing extra. Every entry is
    ``p`` itself when there is nothing to refine."""
    if any(b <= a for a, b in itertools.pairwise(at)) or (at and (at[0] < 0 or at[-1] > cfg.steps)):
        raise ValueError(f"step counts {at} must ascend within 0..{cfg.steps}")
    if cfg.steps <= 0 or not len(observed):
        return [p] * len(at)
    x = np.ascontiguousarray(observed, np.float32)
    f0, _ = _forward(p, x)
    x = x[np.abs(f0) <= cfg.trim]
    if len(x) < 8:
        return [p] * len(at)  # nothing the field is near: leave it (the residual reports the miss)
    rng = np.random.default_rng(cfg.seed)
    y = rng.uniform(-half_extent, half_extent, (cfg.reference_points, 3)).astype(np.float32)
    xy = np.concatenate([x, y])  # one batch through the MLP per step
    n = len(x)
    fy0 = _forward(p, y)[0]
    params = [*(b.astype(np.float64) for b in p.biases), np.array([float(p.b_out)])]
    m = [np.zeros_like(q) for q in params]
    v = [np.zeros_like(q) for q in params]
    b1, b2, eps = 0.9, 0.999, 1e-12
    cur = p
    out = [p] if at and at[0] == 0 else []
    for t in range(1, at[-1] + 1 if at else 1):
        f, cos = _forward(cur, xy)
        coef = np.empty(len(xy), np.float32)
        coef[:n] = np.clip(f[:n] / cfg.delta, -1.0, 1.0) / n  # d/df of the mean Huber term (/ delta)
        coef[n:] = 2.0 * cfg.keep / len(y) * (f[n:] - fy0)
        grads = [*_bias_grads(cur, cos, coef), np.array([float(coef.sum(dtype=np.float64))])]
        for k, g in enumerate(grads):
            m[k] = b1 * m[k] + (1 - b1) * g
            v[k] = b2 * v[k] + (1 - b2) * g * g
            params[k] = params[k] - cfg.lr * (m[k] / (1 - b1**t)) / (np.sqrt(v[k] / (1 - b2**t)) + eps)
        cur = replace(
            p,
            biases=tuple(np.ascontiguousarray(q, np.float32) for q in params[:-1]),
            b_out=np.float32(params[-1][0]),
        )
        if t in at:
            out.append(cur)
    return out
