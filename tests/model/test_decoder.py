"""Contracts of the FiLM-conditioned SIREN decoder."""

import dataclasses

import torch

from parco.model.config import DecoderConfig, LossConfig
from parco.model.decoder import FiLMSiren, fit_sphere_
from parco.model.losses import autograd_field, sample_offsurface, sdf_losses


def domain_points(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(2, n, 3, generator=g) * 2 - 1) * 1.6  # (2, n, 3)


def test_shapes_and_shift_layout():
    dec = FiLMSiren(DecoderConfig(), code_dim=16)
    x, z = domain_points(50), torch.randn(2, 16)
    assert dec.sdf(x, z).shape == (2, 50)
    assert dec.shifts(z).shape == (2, 5, 256)
    f, g = dec.sdf_and_grad(x, z)
    assert f.shape == (2, 50) and g.shape == (2, 50, 3)


def test_siren_init_keeps_activations_distributed():
    """omega_0 on the first layer only, the omega factor absorbed into the hidden init: every hidden
    pre-activation stays ~N(0, 1) and every sine output ~ the distribution of sin(N(0, 1))."""
    torch.manual_seed(0)
    dec = FiLMSiren(DecoderConfig(), code_dim=16)
    h = domain_points(4000).reshape(-1, 3)
    with torch.no_grad():
        a = dec.cfg.omega_0 * h @ dec.first.weight.t() + dec.first.bias
        assert a.std() > 1.5  # the first layer spans several periods over the domain
        h = torch.sin(a)
        for lin in dec.hidden:
            a = lin(h)
            assert 0.8 < a.std() < 1.2, a.std()
            h = torch.sin(a)
            assert abs(h.mean()) < 0.05 and 0.55 < h.std() < 0.75, (h.mean(), h.std())
        f = dec.out(h)
        assert 0.3 < f.std() < 3.0


def test_closed_form_gradient_matches_autograd_including_parameter_gradients():
    torch.manual_seed(0)
    dec = FiLMSiren(DecoderConfig(hidden=64, mod_hidden=32, mod_init_scale=1.0), code_dim=8)
    x, z = domain_points(40), torch.randn(2, 8)
    f1, g1 = dec.sdf_and_grad(x, z)
    f2, g2 = autograd_field(dec.sdf)(x, z)
    torch.testing.assert_close(f1, f2)
    torch.testing.assert_close(g1, g2, atol=1e-5, rtol=1e-4)
    grads = []
    for f, g in ((f1, g1), (f2, g2)):
        loss = (g.norm(dim=-1) - 1).abs().mean() + f.square().mean()
        grads.append(torch.autograd.grad(loss, list(dec.parameters())))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_film_modulators_start_near_zero():
    torch.manual_seed(0)
    dec = FiLMSiren(DecoderConfig(), code_dim=32)
    x = domain_points(200)
    z1, z2 = torch.randn(2, 32) * 3, torch.randn(2, 32) * 3
    assert dec.shifts(z1).abs().max() < 0.02
    assert (dec.sdf(x, z1) - dec.sdf(x, z2)).abs().max() < 0.02
    # The conditioning path is wired: once the modulators' last layer is live, z changes the field.
    with torch.no_grad():
        dec.modulators.ws[-1].normal_(0, 0.1)
    assert (dec.sdf(x, z1) - dec.sdf(x, z2)).abs().max() > 0.05


def test_fit_to_sphere_with_surface_normal_and_eikonal_terms_gets_the_sign_right():
    """The paper's loss only (surface, normal, Eikonal): 200 Adam steps on a sphere of radius 0.8."""
    torch.manual_seed(0)
    dec = FiLMSiren(DecoderConfig(), code_dim=4)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(dec.parameters(), lr=3e-4)
    z, R, cfg = torch.zeros(1, 4), 0.8, LossConfig()
    for _ in range(200):
        d = torch.randn(1, 256, 3, generator=gen)
        n = d / d.norm(dim=-1, keepdim=True)
        off = sample_offsurface(n * R, 256, 1.6, 0.05, gen)
        loss = sdf_losses(dec.sdf_and_grad, z, n * R, n, off, cfg)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
    assert loss["surface_sdf"] < 1e-3 and loss["surface_normal"] < 0.1
    with torch.no_grad():
        d = torch.randn(1, 2000, 3, generator=gen)
        u = d / d.norm(dim=-1, keepdim=True)
        assert dec.sdf(torch.zeros(1, 1, 3), z).item() < 0
        assert (dec.sdf(u * (R - 0.1), z) < 0).float().mean() > 0.9
        assert (dec.sdf(u * (R + 0.1), z) > 0).float().mean() > 0.8
        assert dec.sdf(u * (R - 0.2), z).mean() < -0.05 and dec.sdf(u * (R + 0.2), z).mean() > 0.05


def test_sphere_geometric_init_fixes_the_far_field():
    torch.manual_seed(0)
    dec = FiLMSiren(DecoderConfig(), code_dim=8)
    mods = [p.detach().clone() for p in dec.modulators.parameters()]
    x = domain_points(5000, seed=1)
    gt = x.norm(dim=-1) - 0.8
    zero = torch.zeros(2, 8)
    with torch.no_grad():
        before = ((dec.sdf(x, zero) > 0) == (gt > 0)).float().mean()
    err = fit_sphere_(dec, 0.8, steps=100, n_points=1024)
    with torch.no_grad():
        after = ((dec.sdf(x, zero) > 0) == (gt > 0)).float().mean()
    assert err < 0.15 and after > 0.9 and after > before + 0.2
    for a, b in zip(mods, dec.modulators.parameters(), strict=True):
        assert torch.equal(a, b)  # only the SIREN moved


def test_config_sizes_reach_the_layers():
    cfg = dataclasses.replace(DecoderConfig(), hidden=48, n_hidden=3, mod_hidden=20, mod_layers=1)
    dec = FiLMSiren(cfg, code_dim=8)
    assert dec.first.weight.shape == (48, 3) and len(dec.hidden) == 2
    assert dec.shifts(torch.randn(3, 8)).shape == (3, 3, 48)
    assert dec.modulators.inp.out_features == 3 * 20
