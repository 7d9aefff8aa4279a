"""Contracts of the temporal geometry encoder and the assembled networks (the config's are in
test_config.py)."""

import dataclasses

import numpy as np
import pytest
import torch

from parco.core.frames import ModelFrame
from parco.model.config import AggregatorConfig, EncoderConfig, ParcoConfig, apply_overrides, get_preset
from parco.model.decoder import siren_sdf, siren_sdf_and_grad
from parco.model.encoder import FourierFeatures, FrameEncoder, TemporalAggregator, gather_max, knn, repeats
from parco.model.network import Exportable, ParcoSDF, build_model, count_parameters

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


def test_repeats_marks_every_copy_but_the_first():
    p = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 1e-5], [1, 0, 0], [0, 1e-7, 0]]])
    assert repeats(p).tolist() == [[0, 0, 1, 0, 1, 1]]  # 1e-7 apart (a rotation's last bit) repeats, 1e-5 not


@pytest.mark.parametrize("first_graph", ["xyz", "features"])
def test_a_distinct_encoder_encodes_a_repeated_cloud_as_its_own_points(first_graph):
    """``EncoderConfig.distinct``: M points repeated up to N (any pattern of repeats) get the code of
    the M points alone; a cloud without repeats gets the plain encoder's code, with the same weights.
    The plain encoder's code depends on how the cloud was repeated."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(SMALL_ENC, first_graph=first_graph)
    plain = FrameEncoder(cfg).eval()
    distinct = FrameEncoder(dataclasses.replace(cfg, distinct=True)).eval()
    distinct.load_state_dict(plain.state_dict())
    own = torch.rand(1, 30, 3) * 2 - 1
    rng = np.random.default_rng(0)
    filled = [torch.cat([own, own[:, rng.choice(30, 70)]], dim=1) for _ in range(2)]
    with torch.no_grad():
        want = distinct(own)
        for x in filled:
            torch.testing.assert_close(distinct(x), want, atol=1e-5, rtol=0)
        torch.testing.assert_close(distinct(own), plain(own), atol=1e-6, rtol=0)
        dense = torch.rand(2, 100, 3) * 2 - 1
        torch.testing.assert_close(distinct(dense), plain(dense), atol=1e-6, rtol=0)
        assert (plain(filled[0]) - plain(filled[1])).abs().max() > 1e-4
    # Fewer distinct points than k: the repeats fill the neighbourhoods, and the code is still the
    # points' own.
    few = own[:, :5]
    with torch.no_grad():
        torch.testing.assert_close(
            distinct(torch.cat([few, few[:, rng.choice(5, 20)]], dim=1)),
            distinct(torch.cat([few, few[:, rng.choice(5, 30)]], dim=1)),
            atol=1e-5,
            rtol=0,
        )


def test_frame_encoder_exports_to_onnx_with_dynamic_point_count(tmp_path):
    """The encoder graph the bundle ships (``parco.export``'s own export path), run on other point
    counts than it was traced with."""
    ort = pytest.importorskip("onnxruntime")
    from parco.export.onnx_export import export_model

    for distinct in (False, True):
        cfg = apply_overrides(tiny_cfg(), [f"encoder.distinct={str(distinct).lower()}"])
        model = build_model(cfg, fit_init=False).eval()
        out_dir = tmp_path / str(distinct)
        manifest = export_model(model, model.cfg, ModelFrame(), out_dir, check=False)
        sess = ort.InferenceSession(str(out_dir / manifest.files["encoder"].path))
        for count in (37, 211):
            p = torch.rand(count, 3) * 3 - 1.5
            p[count // 2 :] = p[torch.randint(0, count // 2, (count - count // 2,))]  # half repeats
            out = sess.run(None, {sess.get_inputs()[0].name: p.numpy()})[0]
            with torch.no_grad():
                expected = model.frame_encoder(p[None])[0]
            np.testing.assert_allclose(out, expected.numpy(), atol=1e-4)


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


@pytest.mark.parametrize("method", ["parco", "parco_no_temporal", "inr_dom"])
def test_every_network_is_exportable_and_its_siren_parameters_are_its_field(method):
    """``Exportable.siren_parameters`` (omegas folded in) through the plain sine MLP is the
    network's own field, and ``siren_layout`` describes those parameters."""
    torch.manual_seed(0)
    model = build_model(tiny_cfg(method), fit_init=False)
    assert isinstance(model, Exportable)
    z = torch.randn(2, model.cfg.encoder.code_dim)
    x = torch.rand(2, 50, 3) * 3.2 - 1.6
    params = model.siren_parameters(z)
    layout = model.siren_layout()
    assert len(params) == len(layout.param_names) == 2 * layout.n_layers + 2
    assert [list(p.shape) for p in params] == [[2, *s] for s in layout.param_shapes]
    n = layout.n_layers
    plain = (list(params[0 : 2 * n : 2]), [b[:, None] for b in params[1 : 2 * n : 2]])
    args = (*plain, params[-2], params[-1][:, None], [1.0] * n)
    with torch.no_grad():
        torch.testing.assert_close(siren_sdf(x, *args), model.sdf(x, z), atol=1e-5, rtol=1e-4)
        f, g = siren_sdf_and_grad(x, *args)
        f_ref, g_ref = model.sdf_and_grad(x, z)
    torch.testing.assert_close(f, f_ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(g, g_ref, atol=1e-4, rtol=1e-4)
