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

    scale_lr: float = 0.0
    """Adam step size on the log of a scale s of the whole surface about the window's anchor, refined
    with the biases: f(x) = s g(x / s), exact for a signed distance and folded into the parameters
    (the first layer's weights over s, the output's times s). The reference points keep g's values,
    not f's, so s moves the unseen side with the seen one (a band larger than the network's guess is
    grown whole, not bent where it was seen). 0: no scale, the biases alone."""
    scale_bounds: tuple[float, float] = (0.8, 1.3)
    """The range s is kept in."""

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.scale_bounds)
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError(f"scale_bounds must be 0 < low <= 1 <= high, got {self.scale_bounds}")
        if self.scale_lr < 0:
            raise ValueError(f"scale_lr must be >= 0, got {self.scale_lr}")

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
    return _reverse(p, cos, coef)[0]


def _reverse(p: SirenParams, cos: list[np.ndarray], coef: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """``_bias_grads`` and the per-row gradient (N, H) of coef_i f(x_i) with respect to the first sine
    layer's pre-activation."""
    g = (coef[:, None] * p.w_out[None, :]) * cos[-1]  # (N, H): d/d a_L
    grads: list[np.ndarray] = [np.empty(0)] * len(p.weights)
    for layer in range(len(p.weights) - 1, -1, -1):
        grads[layer] = g.sum(axis=0, dtype=np.float64)
        if layer:
            g = g @ p.weights[layer].T
            g *= cos[layer - 1]
    return grads, g


def scaled(p: SirenParams, s: float) -> SirenParams:
    """The parameters of x -> s f(x / s), f the sine MLP of ``p``: exact for a signed distance (the
    surface scaled by s about the origin), and the same MLP with other first and output weights."""
    if s == 1.0:
        return p
    s32 = np.float32(s)
    return replace(
        p,
        weights=(np.ascontiguousarray(p.weights[0] / s32), *p.weights[1:]),
        w_out=np.ascontiguousarray(p.w_out * s32),
        b_out=np.float32(p.b_out * s32),
    )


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
    n = len(x)
    with_scale = cfg.scale_lr > 0
    xy = None if with_scale else np.concatenate([x, y])  # one batch through the MLP per step
    fy0 = _forward(p, y)[0]
    params = [*(b.astype(np.float64) for b in p.biases), np.array([float(p.b_out)])]
    if with_scale:
        params.append(np.zeros(1))  # log s
    lrs = [cfg.lr] * (len(params) - with_scale) + [cfg.scale_lr] * with_scale
    log_lo, log_hi = (float(np.log(v)) for v in cfg.scale_bounds)
    m = [np.zeros_like(q) for q in params]
    v = [np.zeros_like(q) for q in params]
    b1, b2, eps = 0.9, 0.999, 1e-12
    inner = cur = p
    out = [p] if at and at[0] == 0 else []
    for t in range(1, at[-1] + 1 if at else 1):
        if with_scale:  # the points see f = s g(. / s); the reference points keep g
            grads, sgrad = _scaled_grads(inner, float(np.exp(params[-1][0])), cur, x, y, fy0, cfg)
            grads.append(np.array([sgrad]))
        else:
            f, cos = _forward(cur, xy)
            coef = np.empty(len(xy), np.float32)
            coef[:n] = np.clip(f[:n] / cfg.delta, -1.0, 1.0) / n  # d/df of the mean Huber term (/ delta)
            coef[n:] = 2.0 * cfg.keep / len(y) * (f[n:] - fy0)
            grads = [*_bias_grads(cur, cos, coef), np.array([float(coef.sum(dtype=np.float64))])]
        for k, g in enumerate(grads):
            m[k] = b1 * m[k] + (1 - b1) * g
            v[k] = b2 * v[k] + (1 - b2) * g * g
            params[k] = params[k] - lrs[k] * (m[k] / (1 - b1**t)) / (np.sqrt(v[k] / (1 - b2**t)) + eps)
        if with_scale:
            params[-1] = np.clip(params[-1], log_lo, log_hi)
        inner = replace(
            p,
            biases=tuple(np.ascontiguousarray(q, np.float32) for q in params[: len(p.biases)]),
            b_out=np.float32(params[len(p.biases)][0]),
        )
        cur = scaled(inner, float(np.exp(params[-1][0]))) if with_scale else inner
        if t in at:
            out.append(cur)
    return out


def _scaled_grads(
    inner: SirenParams,
    s: float,
    cur: SirenParams,
    x: np.ndarray,
    y: np.ndarray,
    fy0: np.ndarray,
    cfg: RefineConfig,
) -> tuple[list[np.ndarray], float]:
    """The gradients of one step of the refinement with a scale (``RefineConfig.scale_lr``): of the
    sine layers' biases, of g's output bias, and of log s. The points x see f = s g(x / s) (``cur``,
    ``scaled(inner, s)``), the reference points y keep g's feed-forward values (``inner``: s = 1)."""
    n = len(x)
    f, cos_x = _forward(cur, x)
    cx = (np.clip(f / cfg.delta, -1.0, 1.0) / n).astype(np.float32)
    gx, g0 = _reverse(cur, cos_x, cx)
    fy, cos_y = _forward(inner, y)
    cy = (2.0 * cfg.keep / len(y) * (fy - fy0)).astype(np.float32)
    gy = _reverse(inner, cos_y, cy)[0]
    grads = [a + b for a, b in zip(gx, gy, strict=True)]
    grads.append(np.array([s * float(cx.sum(dtype=np.float64)) + float(cy.sum(dtype=np.float64))]))
    # d f / d log s = f - (d f / d a_0) . (x W_0 / s): the output's scale and the input's
    sgrad = float(np.dot(cx, f)) - float(np.einsum("ij,ij->", g0, x @ cur.weights[0], dtype=np.float64))
    return grads, sgrad
