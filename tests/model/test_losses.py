"""Loss terms against hand-computed values, the off-surface sampler, and a few-step training run."""

import math

import pytest
import torch

from parco.model.config import LossConfig, apply_overrides, get_preset
from parco.model.losses import autograd_field, focal, sample_offsurface, sdf_losses, skeleton_loss
from parco.model.network import build_model

C, SLOPE = 0.3, 2.0


def linear_sdf(x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """f(x) = SLOPE * (x0 - C): gradient (SLOPE, 0, 0) everywhere."""
    return SLOPE * (x[..., 0] - C)


def linear_field(x, z):
    return linear_sdf(x, z), torch.tensor([SLOPE, 0.0, 0.0]).expand(*x.shape[:-1], 3)


def fe(r: float, alpha: float = 2.0) -> float:
    return (math.exp(abs(r)) - 1) ** alpha * abs(r)


def test_focal_formula():
    y = torch.tensor([0.0, 0.5, -1.0, 2.0])
    out = focal(y, 0.5, 2.0)
    expected = torch.tensor([fe(0.5), 0.0, fe(1.5), fe(1.5)])
    torch.testing.assert_close(out, expected)
    assert focal(torch.tensor(0.3), 0.0, 3.0).item() == pytest.approx(fe(0.3, 3.0))


@pytest.mark.parametrize("field", [linear_field, autograd_field(linear_sdf)], ids=["closed", "autograd"])
def test_terms_on_a_known_linear_sdf(field):
    # Two surface points with f = SLOPE * 0.1 and f = -SLOPE * 0.05; normals at 0 and 60 degrees to +x.
    surf = torch.tensor([[[C + 0.1, 0.0, 0.0], [C - 0.05, 1.0, 0.0]]])
    nrm = torch.tensor([[[1.0, 0.0, 0.0], [0.5, math.sqrt(3) / 2, 0.0]]])
    off = torch.tensor([[[C + 0.5, 0.0, 0.0], [C, 0.2, 0.2], [C - 0.01, 0.0, 0.0]]])
    z = torch.tensor([[1.0, 2.0], [0.0, 3.0]])[:1]
    cfg = LossConfig(lambda_off=7.0, lambda_sdf=5.0)
    gt = torch.tensor([[1.0, float("nan"), 0.0]])
    out = sdf_losses(field, z, surf, nrm, off, cfg, sdf_gt=gt)

    surface_sdf = (fe(SLOPE * 0.1) + fe(SLOPE * 0.05)) / 2
    surface_normal = (fe(0.0) + fe(1.0 - 0.5)) / 2
    eikonal = SLOPE - 1.0
    latent = 5.0
    f_off = [SLOPE * 0.5, 0.0, -SLOPE * 0.01]
    offsurface = sum(math.exp(-100 * abs(v)) for v in f_off) / 3
    sdf = (abs(f_off[0] - 1.0) + abs(f_off[2] - 0.0)) / 2  # the NaN entry is ignored
    expected = {
        "surface_sdf": surface_sdf,
        "surface_normal": surface_normal,
        "eikonal": eikonal,
        "latent": latent,
        "offsurface": offsurface,
        "sdf": sdf,
    }
    for k, v in expected.items():
        assert out[k].item() == pytest.approx(v, rel=1e-5, abs=1e-7), k
    surface = 3000 * surface_sdf + 50 * surface_normal
    assert out["surface"].item() == pytest.approx(surface, rel=1e-5)
    total = surface + 50 * eikonal + 1e-3 * latent + 7.0 * offsurface + 5.0 * sdf
    assert out["total"].item() == pytest.approx(total, rel=1e-5)
    assert "skeleton" not in out


def test_latent_term_is_the_batch_mean_of_squared_norms():
    z = torch.tensor([[3.0, 4.0], [1.0, 0.0]])
    pts = torch.zeros(2, 1, 3)
    out = sdf_losses(linear_field, z, pts, pts + torch.tensor([1.0, 0, 0]), pts, LossConfig())
    assert out["latent"].item() == pytest.approx((25 + 1) / 2)


def test_skeleton_term_on_a_known_case():
    radii = torch.tensor([[0.2, 0.1]])
    assert skeleton_loss(-radii, radii, 2.0).item() == pytest.approx(0.0, abs=1e-12)
    f = torch.tensor([[-0.1, 0.05]])
    assert skeleton_loss(f, radii, 2.0).item() == pytest.approx((fe(0.1) + fe(0.15)) / 2, rel=1e-5)
    # Through sdf_losses: centerline points at x0 = C - 0.1 give f = -0.2 = -r exactly -> zero term.
    cl = torch.tensor([[[C - 0.1, 0.0, 0.0], [C - 0.1, 1.0, 1.0]]])
    pts = torch.zeros(1, 1, 3)
    cfg = LossConfig()
    out = sdf_losses(
        linear_field,
        torch.zeros(1, 2),
        pts,
        pts + torch.tensor([1.0, 0, 0]),
        pts,
        cfg,
        centerline=cl,
        centerline_radii=torch.tensor([[0.2, 0.3]]),
    )
    assert out["skeleton"].item() == pytest.approx(fe(0.1) / 2, rel=1e-5)
    base = sdf_losses(linear_field, torch.zeros(1, 2), pts, pts + torch.tensor([1.0, 0, 0]), pts, cfg)
    assert out["total"].item() == pytest.approx(base["total"].item() + 3000 * fe(0.1) / 2, rel=1e-5)


def test_autograd_field_works_under_no_grad():
    x = torch.rand(1, 4, 3)
    with torch.no_grad():
        _, g = autograd_field(lambda x, z: (x**2).sum(-1))(x, None)
    torch.testing.assert_close(g, 2 * x)


def test_sample_offsurface_layout_and_determinism():
    surf = torch.randn(2, 300, 3) * 0.3
    a = sample_offsurface(surf, 1001, 1.6, 0.02, torch.Generator().manual_seed(3))
    b = sample_offsurface(surf, 1001, 1.6, 0.02, torch.Generator().manual_seed(3))
    assert a.shape == (2, 1001, 3) and torch.equal(a, b)
    assert a.abs().max() <= 1.6
    uni, near = a[:, :500], a[:, 500:]
    assert uni.abs().mean() == pytest.approx(0.8, abs=0.08)  # uniform on [-1.6, 1.6]: E|x| = 0.8
    dist = torch.cdist(near, surf).amin(-1)  # (2, 501)
    assert dist.max() < 0.02 * 6 and dist.mean() < 0.02 * 2


# ----------------------------------------------------------------------------- few-step training


def random_torus(gen: torch.Generator):
    """A random rigidly moved torus (R in [0.4, 0.6], r in [0.12, 0.2] model units): its exact SDF,
    a surface sampler with normals, and a partial view (points facing a random direction)."""
    R = 0.4 + 0.2 * torch.rand((), generator=gen).item()
    r = 0.12 + 0.08 * torch.rand((), generator=gen).item()
    rot, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen))
    shift = (torch.rand(3, generator=gen) - 0.5) * 0.4

    def surface(n):
        u, v = (torch.rand(n, generator=gen) * 2 * math.pi for _ in range(2))
        nrm = torch.stack([torch.cos(u) * torch.cos(v), torch.sin(u) * torch.cos(v), torch.sin(v)], -1)
        c = torch.stack([torch.cos(u), torch.sin(u), torch.zeros_like(u)], -1) * R
        return (c + r * nrm) @ rot.T + shift, nrm @ rot.T

    def partial(n):
        p, nrm = surface(4 * n)
        view = torch.randn(3, generator=gen)
        vis = p[(nrm @ view) < 0]
        return vis[torch.randint(len(vis), (n,), generator=gen)]

    return surface, partial


def make_batch(B, T, N, S, gen):
    obs, surf, nrm = [], [], []
    for _ in range(B):
        surface, partial = random_torus(gen)
        obs.append(torch.stack([partial(N) for _ in range(T)]))
        p, n = surface(S)
        surf.append(p)
        nrm.append(n)
    return torch.stack(obs), torch.stack(surf), torch.stack(nrm)


@pytest.mark.parametrize("method", ["parco", "inr_dom"])
def test_few_training_steps_lower_the_loss(method):
    torch.manual_seed(0)
    cfg = apply_overrides(
        get_preset("cpu", method),
        [
            "train.batch=2",
            "data.window=2",
            "data.min_window=2",
            "data.points_per_frame=64",
            "encoder.k=8",
            "encoder.edge_widths=16,16,32",
            "encoder.emb_dim=64",
            "encoder.head_hidden=64",
            "encoder.code_dim=64",
            "data.surface_points=256",
            "data.offsurface_points=256",
            "decoder.init=siren",
        ],
    )
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    data = [make_batch(2, 2, 64, 256, gen) for _ in range(4)]
    eval_obs, eval_surf, eval_nrm = data[0]
    eval_off = sample_offsurface(eval_surf, 256, 1.6, 0.05, torch.Generator().manual_seed(9))

    def evaluate():
        z = model.encode(eval_obs)
        return sdf_losses(model.sdf_and_grad, z, eval_surf, eval_nrm, eval_off, cfg.loss)["total"].item()

    before = evaluate()
    for step in range(30):
        obs, surf, nrm = data[step % 4]
        off = sample_offsurface(surf, 256, 1.6, 0.05, gen)
        loss = sdf_losses(model.sdf_and_grad, model.encode(obs), surf, nrm, off, cfg.loss)["total"]
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
    after = evaluate()
    assert after < 0.5 * before, (before, after)


def test_chord_queries_cross_the_ring_hole():
    import math

    from parco.model.losses import sample_chords

    # A ring of radius 1 in the xy plane: chords between its points fill the disc (the hole).
    phi = torch.linspace(0, 2 * math.pi, 193)[:-1]
    ring = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], dim=1)[None].repeat(2, 1, 1)
    g = torch.Generator().manual_seed(0)
    q = sample_chords(ring, 4000, 0.0, g)
    assert q.shape == (2, 4000, 3)
    assert torch.all(q[..., 2].abs() < 1e-6)  # on the ring's plane without noise
    r = q[..., :2].norm(dim=-1)
    assert torch.all(r <= 1.0 + 1e-5)
    assert (r < 0.5).float().mean() > 0.1  # deep inside the hole, not only near the tube
    noisy = sample_chords(ring, 4000, 0.05, torch.Generator().manual_seed(0))
    assert 0.03 < (noisy - q).std() < 0.07


def test_training_queries_include_chords_with_exact_sdf():
    from parco.core.frames import DEFAULT_FRAME
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import add_queries

    cfg = apply_overrides(get_preset("broad"), ["data.offsurface_points=64"])
    phi = torch.linspace(0, 2 * 3.14159, 97)[:-1]
    ring = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], dim=1)[None] * 0.5
    batch = {
        "surface_points": ring.clone(),
        "centerline": ring.clone(),
        "centerline_radii": torch.full((1, 96), 0.1),
    }
    out = add_queries(batch, cfg, DEFAULT_FRAME, seed=3)
    assert out["offsurface"].shape == (1, 64, 3) and out["sdf_gt"].shape == (1, 64)
    chords = out["offsurface"][0, -16:]  # the last quarter
    assert (chords[:, :2].norm(dim=-1) < 0.35).any()  # reaches into the hole (tube: 0.4 .. 0.6)
    assert (out["sdf_gt"][0, -16:] > 0).float().mean() > 0.3  # largely outside the band


def _pinched_loop(m: int = 192, gap: float = 0.1) -> torch.Tensor:
    """A closed loop in the xy plane shaped like a figure eight whose two lobes pass within ``gap``
    of each other at the origin (a twist's crossing seen from above, lifted apart in z)."""
    import math

    phi = torch.linspace(0, 2 * math.pi, m + 1)[:-1]
    x = torch.sin(phi)
    y = torch.sin(phi) * torch.cos(phi)
    z = 0.5 * gap * torch.sign(torch.cos(phi)) * (1 - torch.sin(phi).abs()) ** 4  # apart at the crossing
    return torch.stack([x, y, z], dim=1)


def test_gap_chords_concentrate_where_distant_strands_are_closest():
    from parco.model.losses import sample_chords, sample_gap_chords

    loop = _pinched_loop()[None].repeat(2, 1, 1)
    g = torch.Generator().manual_seed(0)
    q = sample_gap_chords(loop, 4000, 0.0, g)
    assert q.shape == (2, 4000, 3)
    near_crossing = lambda p: (p[..., :2].norm(dim=-1) < 0.15).float().mean()  # noqa: E731
    uniform = sample_chords(loop, 4000, 0.0, torch.Generator().manual_seed(0))
    assert near_crossing(q) > 0.35, near_crossing(q)  # a disc of 1 % of the loop's extent
    assert near_crossing(q) > 4 * near_crossing(uniform)
    # Neighbours along the loop are never paired: a chord between them would lie inside the tube.
    d = torch.cdist(q[0, :200], loop[0])
    assert d.min(dim=1).values.max() < 1.0  # still chords of this loop
    # Seeded: the same generator state gives the same queries.
    again = sample_gap_chords(loop, 4000, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(q, again)


def test_gap_share_splits_the_chord_queries():
    from parco.core.frames import DEFAULT_FRAME
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import add_queries

    loop = _pinched_loop(96)[None]
    batch = lambda: {  # noqa: E731
        "surface_points": loop.clone(),
        "centerline": loop.clone(),
        "centerline_radii": torch.full((1, 96), 0.02),
    }
    base = ["data.offsurface_points=256", "data.chord_share=0.5"]
    uniform = add_queries(batch(), apply_overrides(get_preset("broad"), base), DEFAULT_FRAME, seed=3)
    gaps = add_queries(
        batch(), apply_overrides(get_preset("broad"), [*base, "data.gap_share=1.0"]), DEFAULT_FRAME, seed=3
    )
    assert gaps["offsurface"].shape == uniform["offsurface"].shape == (1, 256, 3)
    # The uniform half is the same draw; only the chord half moves to the crossing.
    assert torch.equal(gaps["offsurface"][0, :128], uniform["offsurface"][0, :128])
    at_crossing = lambda o: (o[0, 128:, :2].norm(dim=-1) < 0.15).float().mean()  # noqa: E731
    assert at_crossing(gaps["offsurface"]) > 2 * at_crossing(uniform["offsurface"])
    with pytest.raises(ValueError, match="gap_share"):
        apply_overrides(get_preset("broad"), ["data.gap_share=1.5"])
