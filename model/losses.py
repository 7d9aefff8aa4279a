"""The training objective L = L_surface + lambda_eik L_eik + lambda_z L_z (paper Sec. III-C), our two
optional additions (SIREN's off-surface term, exact-SDF supervision), INR-DOM's skeleton term, and
the off-surface query sampler.

The losses never reach inside a network: they take a *field*, a callable (x (B, Q, 3), z (B, d)) ->
(f (B, Q), grad_x f (B, Q, 3)) -- a model's ``sdf_and_grad``, or ``autograd_field(model.sdf)`` for any
plain SDF -- and evaluate it once on all query sets concatenated (one forward, one gradient pass).

Off-surface queries (``sample_offsurface``): half uniform in the cubic domain [-h, h]^3, half near the
complete surface (a surface point plus N(0, near_std^2) per axis), clamped to the domain. The uniform
half keeps the Eikonal term global; the near half concentrates it where the zero level set must be
shaped. The training code calls it with a seeded generator.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from parco.model.config import LossConfig

Field = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def focal(pred: torch.Tensor, target: torch.Tensor | float, alpha: float) -> torch.Tensor:
    """Regression focal loss (exp(|r|) - 1)^alpha |r| with r = pred - target, elementwise (paper Eq. 5)."""
    r = (pred - target).abs()
    return torch.expm1(r).pow(alpha) * r


def autograd_field(sdf_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> Field:
    """Wrap a plain ``sdf(x, z) -> (B, Q)`` into a field whose gradient comes from autograd
    (``create_graph=True``, so losses on it train the network). Works under ``torch.no_grad`` too."""

    def field(x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            f = sdf_fn(x, z)
            (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
        return f, g

    return field


def _norm(v: torch.Tensor) -> torch.Tensor:
    # The epsilon keeps the backward finite at a zero gradient (possible at init).
    return (v.square().sum(-1) + 1e-12).sqrt()


def sdf_losses(
    field: Field,
    z: torch.Tensor,
    surface_points: torch.Tensor,
    surface_normals: torch.Tensor,
    offsurface_points: torch.Tensor,
    cfg: LossConfig,
    *,
    sdf_gt: torch.Tensor | None = None,
    centerline: torch.Tensor | None = None,
    centerline_radii: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Every loss term (unweighted means, for logging) and their weighted sum ``total``.

    z (B, d); surface_points, surface_normals (B, S, 3) unit normals pointing out; offsurface_points
    (B, O, 3); sdf_gt (B, O) exact SDF at the off-surface queries, NaN where unknown (our addition,
    weight ``lambda_sdf``); centerline (B, M, 3) and centerline_radii (B, M) for INR-DOM's skeleton
    term f(c_i) = -r_i. Keys: surface_sdf, surface_normal, surface (the paper's weighted L_surface),
    eikonal, latent, offsurface, and sdf / skeleton when their inputs are given; plus total.
    """
    S, O = surface_points.shape[1], offsurface_points.shape[1]
    parts = [surface_points, offsurface_points]
    if centerline is not None:
        parts.append(centerline)
    f, g = field(torch.cat(parts, dim=1), z)  # (B, S+O[+M]), (B, S+O[+M], 3)
    f_s, f_o = f[:, :S], f[:, S : S + O]
    g_s, g_o = g[:, :S], g[:, S : S + O]

    cos = (g_s * surface_normals).sum(-1) / _norm(g_s)  # (B, S)
    out = {
        "surface_sdf": focal(f_s.abs(), 0.0, cfg.alpha).mean(),
        "surface_normal": focal(cos, 1.0, cfg.alpha).mean(),
        "eikonal": (_norm(g_o) - 1.0).abs().mean(),
        "latent": z.square().sum(-1).mean(),
        "offsurface": torch.exp(-cfg.off_decay * f_o.abs()).mean(),
    }
    out["surface"] = cfg.lambda_surface * out["surface_sdf"] + cfg.lambda_normal * out["surface_normal"]
    total = (
        out["surface"]
        + cfg.lambda_eik * out["eikonal"]
        + cfg.lambda_z * out["latent"]
        + cfg.lambda_off * out["offsurface"]
    )
    if sdf_gt is not None:
        known = torch.isfinite(sdf_gt)
        out["sdf"] = (f_o - sdf_gt)[known].abs().mean() if bool(known.any()) else f_o.new_zeros(())
        total = total + cfg.lambda_sdf * out["sdf"]
    if centerline is not None:
        if centerline_radii is None:
            raise ValueError("centerline given without centerline_radii")
        out["skeleton"] = skeleton_loss(f[:, S + O :], centerline_radii, cfg.alpha)
        total = total + cfg.lambda_skeleton * out["skeleton"]
    out["total"] = total
    return out


def skeleton_loss(f_centerline: torch.Tensor, radii: torch.Tensor, alpha: float) -> torch.Tensor:
    """INR-DOM's skeleton term: mean Focal(f(c_i), -r_i); inside a circular tube the SDF at the axis
    is exactly minus the tube radius. f_centerline, radii (B, M)."""
    return focal(f_centerline, -radii, alpha).mean()


def sample_offsurface(
    surface_points: torch.Tensor,
    n: int,
    domain_half_extent: float,
    near_std: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """(B, P, 3) complete-surface points -> (B, n, 3) off-surface queries: n//2 uniform in the domain,
    the rest a random surface point plus N(0, near_std^2) noise; all clamped to the domain.

    Sampled on the generator's device (CPU by default), returned on ``surface_points``' device.
    """
    B, P, _ = surface_points.shape
    dev = generator.device if generator is not None else torch.device("cpu")
    n_uni = n // 2
    uni = (torch.rand(B, n_uni, 3, generator=generator, device=dev) * 2.0 - 1.0) * domain_half_extent
    pick = torch.randint(P, (B, n - n_uni), generator=generator, device=dev)
    noise = torch.randn(B, n - n_uni, 3, generator=generator, device=dev) * near_std
    sp = surface_points.to(dev)
    near = torch.gather(sp, 1, pick.unsqueeze(-1).expand(-1, -1, 3)) + noise
    x = torch.cat([uni, near], dim=1).clamp(-domain_half_extent, domain_half_extent)
    return x.to(surface_points.device)


def sample_chords(
    centerline: torch.Tensor, n: int, near_std: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(B, M, 3) dense centerlines -> (B, n, 3) queries where topology is decided: points on chords
    between random pairs of centerline points (plus N(0, near_std^2) noise).

    A chord across the ring crosses its hole; one between two nearly touching strands crosses the gap
    between them. Both are a tiny share of a uniform sample of the domain, yet a hole that closes or
    a gap that fills changes the genus; with the exact SDF supervising these queries the field learns
    where the band is not. Sampled on the generator's device, returned on ``centerline``'s device.
    """
    B, M, _ = centerline.shape
    dev = generator.device if generator is not None else torch.device("cpu")
    c = centerline.to(dev)
    i = torch.randint(M, (B, n), generator=generator, device=dev)
    j = torch.randint(M, (B, n), generator=generator, device=dev)
    return _on_chords(c, i, j, near_std, generator).to(centerline.device)


def _on_chords(
    c: torch.Tensor, i: torch.Tensor, j: torch.Tensor, near_std: float, generator: torch.Generator | None
) -> torch.Tensor:
    """(B, M, 3) centerlines and (B, n) index pairs -> a uniform point on each chord c_i c_j plus
    N(0, near_std^2) noise, drawn on ``c``'s device."""
    t = torch.rand(*i.shape, 1, generator=generator, device=c.device)
    a = torch.gather(c, 1, i.unsqueeze(-1).expand(-1, -1, 3))
    b = torch.gather(c, 1, j.unsqueeze(-1).expand(-1, -1, 3))
    return a + t * (b - a) + torch.randn(*i.shape, 3, generator=generator, device=c.device) * near_std


def sample_gap_chords(
    centerline: torch.Tensor,
    n: int,
    near_std: float,
    generator: torch.Generator | None = None,
    min_separation: float = 1 / 6,
    scale: float = 0.15,
) -> torch.Tensor:
    """(B, M, 3) closed centerlines -> (B, n, 3) queries on chords between pairs of centerline points
    that are close in space but far apart along the band (plus N(0, near_std^2) noise).

    Uniform pairs (``sample_chords``) mostly span the ring's hole; the gap between two strands that
    nearly touch (a twist's crossing, a fold, a pressed contact) is where most genus errors are made,
    and only a few uniform pairs cross it. Here a pair (i, j) whose cyclic index separation is at
    least ``min_separation`` of the loop is drawn with probability proportional to
    exp(-|c_i - c_j| / scale) (``scale`` in model units), so the closest distant strands dominate.
    Sampled on the generator's device, returned on ``centerline``'s device.
    """
    B, M, _ = centerline.shape
    dev = generator.device if generator is not None else torch.device("cpu")
    c = centerline.to(dev)
    k = torch.arange(M, device=dev)
    sep = (k[:, None] - k[None, :]).abs()
    sep = torch.minimum(sep, M - sep)
    allowed = sep >= max(1, round(min_separation * M))
    d = torch.cdist(c, c)  # (B, M, M)
    logits = -(d - d.masked_fill(~allowed, float("inf")).amin(dim=(1, 2), keepdim=True)) / scale
    w = torch.exp(logits.masked_fill(~allowed, float("-inf"))).reshape(B, M * M)
    pair = torch.multinomial(w, n, replacement=True, generator=generator)  # (B, n)
    return _on_chords(c, pair // M, pair % M, near_std, generator).to(centerline.device)
