"""Contracts of the config: presets, the round trip a checkpoint's config makes, and overrides."""

import json
from pathlib import Path

import pytest
import torch

from parco.model.config import RETIRED, ParcoConfig, apply_overrides, cpu, paper

WEIGHTS = sorted((Path(__file__).resolve().parents[2] / "model" / "weights").glob("*.pt"))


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
    back = ParcoConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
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
        ("train.batch.x=3", "is not a section"),
        ("encoder.edge_widths=16,x", "bad value"),
        ("data.min_window=9", "min_window"),
    ],
)
def test_overrides_reject_unknown_and_mistyped_keys(bad, match):
    with pytest.raises(ValueError, match=match):
        apply_overrides(cpu(), [bad])


def test_from_dict_rejects_unknown_keys():
    d = cpu().to_dict()
    d["train"]["bacth"] = 4
    with pytest.raises(KeyError, match="bacth"):
        ParcoConfig.from_dict(d)


def test_from_dict_rejects_mistyped_values():
    d = cpu().to_dict()
    d["aggregator"]["block"] = "lstm"
    with pytest.raises(ValueError, match=r"aggregator\.block"):
        ParcoConfig.from_dict(d)


def test_from_dict_fills_missing_fields_and_drops_retired_ones():
    """A config saved before a field existed takes its default; one saved with a field since
    retired (the domain, now the ModelFrame's) loads without it."""
    d = cpu().to_dict()
    del d["data"]["canonical"], d["train"]["schedule"]  # both at their defaults in cpu()
    for section, name in RETIRED:
        d[section][name] = 1.6
    cfg = ParcoConfig.from_dict(d)
    assert cfg == cpu()
    assert "domain_half_extent" not in cfg.to_dict()["data"]


@pytest.mark.parametrize("path", WEIGHTS, ids=lambda p: p.name)
def test_committed_checkpoints_configs_load(path):
    saved = torch.load(path, map_location="cpu", weights_only=False)["config"]
    cfg = ParcoConfig.from_dict(saved).validate()
    again = cfg.to_dict()
    for section, values in saved.items():  # every saved value survives, retired keys aside
        if isinstance(values, dict):
            kept = {k: v for k, v in values.items() if (section, k) not in RETIRED}
            assert {k: again[section][k] for k in kept} == kept
        else:
            assert again[section] == values
