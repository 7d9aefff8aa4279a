"""Contracts of the temporal geometry encoder, the assembled network and the config presets."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from parco.model.config import (
    AggregatorConfig,
    EncoderConfig,
    ParcoConfig,
    apply_overrides,
    cpu,
    from_dict,
    get_preset,
    paper,
    to_dict,
)
from parco.model.encoder import FourierFeatures, FrameEncoder, TemporalAggregator, gather_max, knn
from parco.model.network import ParcoSDF, build_model, count_parameters

SMALL_ENC = EncoderConfig(k=8, edge_widths=(16, 16, 32), emb_dim=64, head_hidden=64, code_dim=32)


def tiny_cfg(method: str = "parco") -> ParcoConfig:
    cfg = apply_overrides(
        get_preset("cpu", method),
        [
            "encoder.k=8",
            "encoder.edge_widths=16,16,32",
            "encoder.emb_dim=64",
            "encoder.head_hidden=64",
            "encoder.code_dim=32",
            "data.points_per_frame=64",
            "decoder.hidden=32",
            "decoder.mod_hidden=32",
            "decoder.init=siren",
        ],
    )
    return cfg


def test_fourier_features_formula():
    ff = FourierFeatures(32, 1.0)
    p = torch.randn(5, 7, 3)
    out = ff(p)
    assert out.shape == (5, 7, 64)
    proj = 2 * np.pi * p.numpy() @ ff.B.detach().numpy().T
    expected = np.concatenate([np.cos(proj), np.sin(proj)], -1)
    np.testing.assert_allclose(out.detach().numpy(), expected, atol=1e-5)
    assert ff.B.requires_grad  # learnable, unlike Tancik et al.


def test_knn_matches_brute_force():
    x = torch.randn(2, 40, 5)
    idx = knn(x, 6)
    d = torch.cdist(x, x)
    ref = d.topk(6, largest=False).indices
    for f in range(2):
        for i in range(40):
            assert set(idx[f, i].tolist()) == set(ref[f, i].tolist())
    assert (idx == torch.arange(40).view(1, 40, 1)).any(-1).all()  # a point is its own neighbour


def test_gather_max_value_and_gradient_match_amax():
    t = torch.randn(3, 30, 8, requires_grad=True)
    idx = knn(torch.randn(3, 30, 3), 5)
    ref = torch.stack([t[f, idx[f]].amax(1) for f in range(3)])  # (3, 30, 8)
    out = gather_max(t, idx)
    torch.testing.assert_close(out, ref)
    w = torch.randn_like(ref)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), t)
    (g_out,) = torch.autograd.grad((out * w).sum(), t)
    torch.testing.assert_close(g_out, g_ref)


@pytest.mark.parametrize("first_graph", ["xyz", "features"])
def test_frame_encoder_shape_and_permutation_invariance(first_graph):
    torch.manual_seed(0)
    enc = FrameEncoder(dataclasses.replace(SMALL_ENC, first_graph=first_graph)).eval()
    pts = torch.rand(3, 100, 3) * 2 - 1
    code = enc(pts)
    assert code.shape == (3, 32)
    perm = torch.randperm(100)
    torch.testing.assert_close(enc(pts[:, perm]), code, atol=1e-5, rtol=0)
    # A frame's code does not depend on the other frames of the batch (no batch statistics).
    torch.testing.assert_close(enc(pts[1:2]), code[1:2], atol=1e-5, rtol=0)
    # ... and it does depend on the geometry.
    assert (enc(pts * 0.5) - code).abs().max() > 1e-3


def test_frame_encoder_exports_to_onnx_with_dynamic_point_count(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    enc = FrameEncoder(SMALL_ENC)

    class PerFrame(torch.nn.Module):  # points (N, 3) -> code (d), the exported signature
        def __init__(self):
            super().__init__()
            self.enc = enc

        def forward(self, p):
            return self.enc(p[None])[0]

    wrap = PerFrame().eval()
    path = tmp_path / "enc.onnx"
    # The TorchScript exporter, as export/onnx_export.py uses (the dynamo one needs onnxscript).
    torch.onnx.export(
        wrap,
        (torch.rand(50, 3),),
        str(path),
        input_names=["p"],
        output_names=["code"],
        dynamic_axes={"p": {0: "N"}},
        opset_version=17,
        dynamo=False,
    )
    sess = ort.InferenceSession(str(path))
    for count in (37, 211):
        p = torch.rand(count, 3) * 3 - 1.5
        out = sess.run(None, {sess.get_inputs()[0].name: p.numpy()})[0]
        np.testing.assert_allclose(out, wrap(p).detach().numpy(), atol=1e-4)


def test_aggregator_windows_of_every_length_and_end_indexed_positions():
    torch.manual_seed(0)
    agg = TemporalAggregator(32, AggregatorConfig(max_window=6, n_layers=2))
    codes = torch.randn(2, 6, 32)
    for t in range(1, 7):
        assert agg(codes[:, -t:]).shape == (2, 32)
    # Without blocks the output is the newest code plus position row 0, whatever the window length.
    bare = TemporalAggregator(32, AggregatorConfig(max_window=6, n_layers=0))
    for t in (1, 3, 6):
        torch.testing.assert_close(bare(codes[:, -t:]), codes[:, -1] + bare.pos[0])
    # With attention, the older frames matter.
    other = codes.clone()
    other[:, 0] = torch.randn(2, 32)  # not a constant shift: pre-LN would remove that
    assert (agg(other) - agg(codes)).abs().max() > 1e-4


@pytest.mark.parametrize("block,causal,heads", [("plain", False, 1), ("transformer", True, 4)])
def test_aggregator_variants(block, causal, heads):
    agg = TemporalAggregator(32, AggregatorConfig(block=block, causal=causal, n_heads=heads, max_window=4))
    codes = torch.randn(3, 4, 32)
    z = agg(codes)
    assert z.shape == (3, 32) and torch.isfinite(z).all()
    perturbed = codes.clone()
    perturbed[:, 0] = torch.randn(3, 32)  # the newest frame attends to every older one, causal or not
    assert (agg(perturbed) - z).abs().max() > 1e-5


def test_network_windows_1_to_T_and_ablation_ignores_older_frames():
    torch.manual_seed(0)
    full = build_model(tiny_cfg("parco"))
    abl = build_model(tiny_cfg("parco_no_temporal"))
    assert count_parameters(full) == count_parameters(abl)  # the ablation only sees fewer frames
    T = full.cfg.data.window
    obs = torch.rand(2, T, 64, 3) * 2 - 1
    q = torch.rand(2, 10, 3) * 2 - 1
    for t in range(1, T + 1):
        assert full.encode(obs[:, -t:]).shape == (2, 32)
        assert full(obs[:, -t:], q).shape == (2, 10)
    older = obs.clone()
    older[:, :-1] = torch.rand(2, T - 1, 64, 3) * 2 - 1
    torch.testing.assert_close(abl.encode(older), abl.encode(obs))
    assert (full.encode(older) - full.encode(obs)).abs().max() > 1e-4
    # encode == aggregate(encode_frames): the interface training and evaluation rely on.
    torch.testing.assert_close(full.aggregate(full.encode_frames(obs)), full.encode(obs))
    torch.testing.assert_close(abl.aggregate(abl.encode_frames(obs)), abl.encode(obs))


def test_build_model_builds_every_method_deterministically():
    a, b = build_model(tiny_cfg()), build_model(tiny_cfg())
    for (na, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters(), strict=True):
        assert torch.equal(pa, pb), na
    assert isinstance(a, ParcoSDF)
    inr = build_model(tiny_cfg("inr_dom"))
    assert type(inr).__name__ == "InrDom"


def test_build_model_runs_the_sphere_init_unless_told_not_to():
    cfg = apply_overrides(
        tiny_cfg(), ["decoder.init=sphere", "decoder.sphere_fit_steps=60", "decoder.hidden=256"]
    )
    x = (torch.rand(1, 3000, 3) * 2 - 1) * 1.6
    inside = x.norm(dim=-1) < cfg.decoder.sphere_radius
    z = torch.zeros(1, cfg.encoder.code_dim)
    with torch.no_grad():
        fitted = build_model(cfg).sdf(x, z)
        bare = build_model(cfg, fit_init=False).sdf(x, z)
    assert ((fitted < 0) == inside).float().mean() > 0.85
    assert ((fitted < 0) == inside).float().mean() > ((bare < 0) == inside).float().mean() + 0.2


# ----------------------------------------------------------------------------- config


def test_presets_keep_the_paper_decoder_and_loss_weights():
    for cfg in (paper(), cpu()):
        d, lo = cfg.decoder, cfg.loss
        assert (d.hidden, d.n_hidden, d.omega_0, d.mod_hidden, d.mod_layers) == (256, 5, 8.0, 256, 2)
        weights = (lo.lambda_surface, lo.lambda_normal, lo.lambda_eik, lo.lambda_z, lo.alpha)
        assert weights == (3000, 50, 50, 1e-3, 2)
        assert cfg.encoder.n_fourier == 32
    assert paper().loss.lambda_off == 0 and paper().loss.lambda_sdf == 0


def test_config_round_trip_through_json():
    cfg = apply_overrides(cpu(), ["method=inr_dom", "encoder.edge_widths=8,8", "loss.lambda_off=10"])
    back = from_dict(ParcoConfig, json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg
    assert back.encoder.edge_widths == (8, 8) and isinstance(back.encoder.edge_widths, tuple)


def test_overrides_parse_types():
    cfg = apply_overrides(
        cpu(),
        [
            "train.batch=3",
            "train.lr=3e-4",
            "aggregator.causal=true",
            "aggregator.block=plain",
            "train.device=cpu",
        ],
    )
    assert cfg.train.batch == 3 and cfg.train.lr == 3e-4 and cfg.aggregator.causal is True
    assert cfg.aggregator.block == "plain"
    assert cpu().train.batch != 3  # the preset itself is untouched


@pytest.mark.parametrize(
    "bad,match",
    [
        ("train.bach=4", "did you mean 'batch'"),
        ("trian.batch=4", "no field 'trian'"),
        ("train.batch=four", "bad value"),
        ("train.batch", "key=value"),
        ("aggregator.block=lstm", "expected one of"),
        ("aggregator.causal=maybe", "boolean"),
        ("method=pointnet", "expected one of"),
        ("encoder=3", "is a section"),
        ("data.min_window=9", "min_window"),
    ],
)
def test_overrides_reject_unknown_and_mistyped_keys(bad, match):
    with pytest.raises(ValueError, match=match):
        apply_overrides(cpu(), [bad])


def test_from_dict_rejects_unknown_keys():
    d = to_dict(cpu())
    d["train"]["bacth"] = 4
    with pytest.raises(KeyError, match="bacth"):
        from_dict(ParcoConfig, d)
