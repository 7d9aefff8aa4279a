"""Averaging checkpoints: the mean of the weights of one network, its sources recorded, other networks
and frames refused."""

import pytest
import torch

from parco.cli import main
from parco.core.frames import ModelFrame
from parco.export.onnx_export import export_checkpoint
from parco.model.checkpoint import average_checkpoints, load_model, read_checkpoint, save_checkpoint
from parco.model.config import apply_overrides, get_preset
from parco.model.network import build_model
from tests.support import TINY_TRAIN


def _checkpoint(path, seed, extra=(), frame=ModelFrame(), step=10):
    cfg = apply_overrides(get_preset("cpu"), [*TINY_TRAIN, *extra])
    model = build_model(cfg, fit_init=False)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # two "runs" of one network: the same start moved apart
        for w in model.parameters():
            w.add_(0.01 * torch.randn(w.shape, generator=g))
    return save_checkpoint(path, model, cfg, frame, step=step, strip=True)


def test_the_average_is_the_mean_of_the_weights_and_names_its_sources(tmp_path):
    a = _checkpoint(tmp_path / "a.pt", seed=0, step=10)
    b = _checkpoint(tmp_path / "b.pt", seed=1, extra=["train.lr=1e-5"], step=20)  # optimisation may differ
    out = average_checkpoints([a, b], tmp_path / "avg.pt")
    wa, wb, avg = (read_checkpoint(p)["model"] for p in (a, b, out))
    for k, v in avg.items():
        assert v.dtype == wa[k].dtype
        assert torch.allclose(v, (wa[k] + wb[k]) / 2) if v.is_floating_point() else torch.equal(v, wa[k])
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)  # two different networks were averaged
    blob = read_checkpoint(out)
    assert [(s["file"], s["step"]) for s in blob["averaged"]] == [("a.pt", 10), ("b.pt", 20)]
    assert blob["step"] == 20 and blob["config"] == read_checkpoint(b)["config"] and "optimizer" not in blob
    model, _, _ = load_model(out)  # a checkpoint like any other: it loads and exports
    assert sum(p.numel() for p in model.parameters()) > 0
    manifest = export_checkpoint(out, tmp_path / "bundle", check=False)
    assert [s["file"] for s in manifest.checkpoint["averaged"]] == ["a.pt", "b.pt"]


def test_only_runs_of_one_network_in_one_frame_are_averaged(tmp_path):
    a = _checkpoint(tmp_path / "a.pt", seed=0)
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints([a], tmp_path / "avg.pt")
    wide = _checkpoint(tmp_path / "wide.pt", seed=0, extra=["decoder.hidden=48"])
    with pytest.raises(ValueError, match=r"another network.*decoder"):
        average_checkpoints([a, wide], tmp_path / "avg.pt")
    moved = _checkpoint(tmp_path / "moved.pt", seed=0, frame=ModelFrame(scale=0.2))
    with pytest.raises(ValueError, match="another model frame"):
        average_checkpoints([a, moved], tmp_path / "avg.pt")
    assert not (tmp_path / "avg.pt").exists()


def test_parco_average_command(tmp_path, capsys):
    a, b = _checkpoint(tmp_path / "a.pt", seed=0), _checkpoint(tmp_path / "b.pt", seed=1)
    main(["average", str(a), str(b), "--out", str(tmp_path / "avg.pt")])
    assert "mean of 2 checkpoints" in capsys.readouterr().out
    assert len(read_checkpoint(tmp_path / "avg.pt")["averaged"]) == 2
    with pytest.raises(SystemExit, match="parco average: error: averaging needs at least two"):
        main(["average", str(a), "--out", str(tmp_path / "one.pt")])
