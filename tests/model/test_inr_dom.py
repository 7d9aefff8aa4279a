"""Contracts of the INR-DOM re-implementation: hypernetwork shapes, interface, skeleton loss."""

import math

import pytest
import torch

from parco.model.baselines.inr_dom import HyperSiren, InrDom
from parco.model.config import InrDomConfig, LossConfig, apply_overrides, get_preset
from parco.model.losses import autograd_field, sdf_losses
from parco.model.network import build_model


def tiny(encoder: str = "dgcnn"):
    return apply_overrides(
        get_preset("cpu", "inr_dom"),
        [
            f"inr_dom.encoder={encoder}",
            "encoder.k=8",
            "encoder.edge_widths=16,32",
            "encoder.emb_dim=32",
            "encoder.head_hidden=32",
            "encoder.code_dim=24",
            "inr_dom.siren_hidden=32",
            "inr_dom.hyper_hidden=48",
            "data.points_per_frame=64",
        ],
    )


def test_hypernetwork_predicts_every_siren_parameter_per_sample():
    cfg = InrDomConfig(siren_hidden=64, siren_layers=3, first_omega=30.0, hidden_omega=30.0)
    hyper = HyperSiren(cfg, code_dim=16)
    params = hyper(torch.randn(5, 16))
    shapes = [(w.shape, b.shape) for w, b in params]
    assert shapes == [
        ((5, 64, 3), (5, 1, 64)),
        ((5, 64, 64), (5, 1, 64)),
        ((5, 64, 64), (5, 1, 64)),
        ((5, 1, 64), (5, 1, 1)),
    ]
    assert hyper.n_predicted == (3 * 64 + 64) + 2 * (64 * 64 + 64) + (64 + 1)
    assert hyper.omegas == [30.0, 30.0, 30.0]
    # At init the prediction is about the SIREN init held in the heads' biases, for any code.
    other = hyper(torch.randn(5, 16))
    for (w1, _), (w2, _) in zip(params, other, strict=True):
        assert (w1 - w2).abs().mean() < 0.2 * w1.abs().mean()
        assert (w1 - w2).abs().max() > 0  # ... but it does depend on z
    w_first = params[0][0]
    assert w_first.abs().max() <= 1 / 3 + 0.05  # SIREN first layer: U(-1/in, 1/in)
    bound = math.sqrt(6 / 64) / 30
    assert params[1][0].abs().max() <= bound * 1.5


def test_starts_from_the_same_band_limit_and_sphere_field_as_parco():
    cfg = apply_overrides(tiny(), ["inr_dom.siren_hidden=64"])  # 32 wide fits the sphere too slowly
    model = build_model(cfg)
    parco = build_model(apply_overrides(cfg, ["method=parco"]))
    assert model.hyper.omegas == parco.decoder.omegas[: cfg.inr_dom.siren_layers]
    gen = torch.Generator().manual_seed(3)
    x = (torch.rand(1, 4000, 3, generator=gen) * 2 - 1) * 1.6
    gt = x.norm(dim=-1) - cfg.decoder.sphere_radius
    with torch.no_grad():
        base = model.hyper.base_sdf(x)
        field = model.sdf(x.expand(3, -1, -1), torch.randn(3, cfg.encoder.code_dim))
    # The base SIREN (heads' biases) is the sphere, and every code starts near it.
    assert ((base > 0) == (gt > 0)).float().mean() > 0.95
    assert (base - gt).abs().mean() < 0.3
    assert ((field > 0) == (gt > 0)).float().mean() > 0.9
    bare = build_model(apply_overrides(cfg, ["decoder.init=siren"]))
    with torch.no_grad():
        assert ((bare.hyper.base_sdf(x) > 0) == (gt > 0)).float().mean() < 0.9


def test_interface_shapes_and_newest_frame_only():
    torch.manual_seed(0)
    model = build_model(tiny())
    assert isinstance(model, InrDom)
    obs = torch.rand(2, 4, 64, 3) * 2 - 1
    codes = model.encode_frames(obs)
    assert codes.shape == (2, 4, 24)
    torch.testing.assert_close(model.aggregate(codes), codes[:, -1])
    z = model.encode(obs)
    torch.testing.assert_close(z, codes[:, -1])
    older = obs.clone()
    older[:, :-1] = torch.rand(2, 3, 64, 3)
    torch.testing.assert_close(model.encode(older), z)
    q = torch.rand(2, 30, 3) * 2 - 1
    assert model.sdf(q, z).shape == (2, 30) and model(obs, q).shape == (2, 30)


def test_closed_form_gradient_matches_autograd_with_per_sample_weights():
    torch.manual_seed(0)
    cfg = apply_overrides(tiny(), ["inr_dom.hyper_init_scale=3.0"])  # codes really change the weights
    model = build_model(cfg)
    z = torch.randn(3, 24)
    x = torch.rand(3, 20, 3) * 2 - 1
    f1, g1 = model.sdf_and_grad(x, z)
    f2, g2 = autograd_field(model.sdf)(x, z)
    torch.testing.assert_close(f1, f2)
    torch.testing.assert_close(g1, g2, atol=1e-4, rtol=1e-4)
    assert (f1[0] - model.sdf(x[:1], z[1:2])[0]).abs().max() > 1e-4  # per-sample networks differ


def test_pointnet_encoder_option():
    model = build_model(tiny("pointnet"))
    obs = torch.rand(2, 3, 64, 3)
    assert model.encode(obs).shape == (2, 24)
    perm = torch.randperm(64)
    torch.testing.assert_close(model.encode(obs[:, :, perm]), model.encode(obs), atol=1e-5, rtol=0)


def test_skeleton_loss_zero_on_the_exact_tube_sdf_and_weighted_into_total():
    """A straight tube of radius r along x: SDF sqrt(y^2 + z^2) - r, so f(c_i) = -r exactly."""
    r = 0.2

    def tube_sdf(x, z):
        return x[..., 1:].norm(dim=-1) - r

    field = autograd_field(tube_sdf)
    cl = torch.stack([torch.linspace(-1, 1, 7), torch.zeros(7), torch.zeros(7)], -1)[None]  # (1, 7, 3)
    radii = torch.full((1, 7), r)
    surf = torch.tensor([[[0.0, r, 0.0], [0.5, 0.0, -r]]])
    nrm = torch.tensor([[[0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]])
    off = torch.tensor([[[0.0, 0.7, 0.0]]])
    cfg = LossConfig(lambda_skeleton=10.0)
    out = sdf_losses(field, torch.zeros(1, 2), surf, nrm, off, cfg, centerline=cl, centerline_radii=radii)
    assert out["skeleton"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["surface_sdf"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["total"].item() == pytest.approx(0.0, abs=1e-5)
    # Radii off by 0.1: the term is Focal(0.1) and enters the total with its weight.
    out = sdf_losses(
        field, torch.zeros(1, 2), surf, nrm, off, cfg, centerline=cl, centerline_radii=radii + 0.1
    )
    expected = (math.exp(0.1) - 1) ** 2 * 0.1
    assert out["skeleton"].item() == pytest.approx(expected, rel=1e-4)
    assert out["total"].item() == pytest.approx(10.0 * expected, rel=1e-3)
