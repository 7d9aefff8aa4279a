"""A reduced-config end-to-end run: generate tiny data, train a few steps, resume, evaluate."""

import csv
import json

import pytest
import torch

from parco.model.checkpoint import load_model, read_checkpoint
from parco.model.config import apply_overrides, get_preset
from parco.model.data.dataset import GenerateConfig, generate
from parco.model.evaluate import EvalConfig, evaluate
from parco.model.train import train
from tests.support import TINY_TRAIN as TINY


def rows(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


FAST_VAL = {"val_windows": 4, "val_meshes": 1, "val_resolution": 24}


@pytest.mark.parametrize("method", ["parco", "parco_no_temporal", "inr_dom"])
def test_training_lowers_the_loss(tiny_data, tmp_path, method):
    cfg = apply_overrides(get_preset("cpu", method), [*TINY, "train.steps=6"])
    out = tmp_path / method
    metrics = train(cfg, tiny_data, out, progress=False, **FAST_VAL)
    assert {"val_total", "val_cd_mm", "val_genus_match"} <= set(metrics)
    log = [r for r in rows(out / "log.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]
    assert all({"surface", "eikonal", "latent", "total"} <= set(r) for r in log)
    if method == "inr_dom":
        assert all("skeleton" in r for r in log)
    assert log[-1]["total"] < log[0]["total"]
    assert (out / "curve.png").stat().st_size > 1000
    blob = read_checkpoint(out / "last.pt")
    assert blob["step"] == 6 and "optimizer" in blob
    assert read_checkpoint(out / "best.pt").get("optimizer") is None  # release checkpoints are stripped


def test_bf16_autocast_approximates_the_fp32_step_and_keeps_fp32_weights(tiny_data, tmp_path):
    from parco.model.data.dataset import BandDataset
    from parco.model.data.windows import WindowDataset
    from parco.model.network import build_model
    from parco.model.train import Batches, Objective, window_config

    cfg = apply_overrides(get_preset("cpu"), [*TINY, "train.steps=6", "train.precision=bf16"])
    # One batch's loss terms under autocast are the fp32 ones to bfloat16's precision, not others.
    ds = WindowDataset(BandDataset(tiny_data), "train", window_config(cfg, "masking", augment=True))
    batch = Batches(ds, cfg, start=0, steps=0).make(0)
    torch.manual_seed(0)
    model = build_model(cfg, fit_init=False)
    fp32 = Objective(model, apply_overrides(cfg, ["train.precision=fp32"]), torch.device("cpu"))(batch)
    bf16 = Objective(model, cfg, torch.device("cpu"))(batch)
    assert bf16.keys() == fp32.keys() and all(v.dtype == torch.float32 for v in bf16.values())
    for k in ("surface", "eikonal", "latent", "total"):
        assert float(bf16[k].detach()) == pytest.approx(float(fp32[k].detach()), rel=0.05), k
    assert float(bf16["total"].detach()) != float(fp32["total"].detach())  # autocast took effect
    # A bf16 run trains (the loss falls) and saves fp32 weights with the precision in its config.
    metrics = train(cfg, tiny_data, tmp_path / "bf16", progress=False, **FAST_VAL)
    assert torch.isfinite(torch.tensor(metrics["val_total"]))
    log = [r for r in rows(tmp_path / "bf16" / "log.jsonl") if r["kind"] == "train"]
    assert len(log) == 6 and log[-1]["total"] < log[0]["total"]
    blob = read_checkpoint(tmp_path / "bf16" / "last.pt")
    assert blob["config"]["train"]["precision"] == "bf16"
    assert all(v.dtype == torch.float32 for v in blob["model"].values() if v.is_floating_point())


def test_bf16_on_a_cpu_without_bf16_units_is_warned_about(tmp_path):
    from parco.model.train import cpu_has_bf16, precision_warning

    plain, bf16 = tmp_path / "plain", tmp_path / "bf16"
    plain.write_text(
        "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_vnni\n\nprocessor\t: 1\nflags\t\t: fpu avx2\n"
    )
    bf16.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx512_vnni\n")
    assert cpu_has_bf16(plain) is False and cpu_has_bf16(bf16) is True
    assert cpu_has_bf16(tmp_path / "absent") is None
    warning = precision_warning("bf16", "cpu", plain)
    assert warning is not None and "avx512_bf16" in warning and "fp32" in warning
    # Nothing to say with the units, in fp32, on a GPU, or where the CPU cannot be read.
    assert precision_warning("bf16", "cpu", bf16) is None
    assert precision_warning("fp32", "cpu", plain) is None
    assert precision_warning("bf16", "cuda", plain) is None
    assert precision_warning("bf16", "cpu", tmp_path / "absent") is None


def test_resume_is_exact_and_checks_the_config(tiny_data, tmp_path):
    cfg = apply_overrides(
        get_preset("cpu"), [*TINY, "train.steps=6", "train.ckpt_interval=3", "train.val_interval=100"]
    )
    train(cfg, tiny_data, tmp_path / "full", progress=False, **FAST_VAL)
    # Stop after 3 steps (a shorter run of the same schedule), then resume to 6: same weights as one run.
    blob_cfg = cfg.to_dict()
    train(apply_overrides(cfg, ["train.steps=3"]), tiny_data, tmp_path / "split", progress=False, **FAST_VAL)
    blob = read_checkpoint(tmp_path / "split" / "last.pt")
    assert blob["step"] == 3
    with pytest.raises(ValueError, match="another config"):
        train(cfg.with_method("inr_dom"), tiny_data, tmp_path / "split", resume=True, progress=False)
    blob["config"] = blob_cfg
    torch.save(blob, tmp_path / "split" / "last.pt")
    train(cfg, tiny_data, tmp_path / "split", resume=True, progress=False, **FAST_VAL)
    steps = [r["step"] for r in rows(tmp_path / "split" / "log.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4, 5, 6]
    a, _, _ = load_model(tmp_path / "full" / "last.pt")
    b, _, _ = load_model(tmp_path / "split" / "last.pt")
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        torch.testing.assert_close(va, vb, msg=k, atol=1e-5, rtol=1e-4)


@pytest.mark.timeout(240)  # the failure this guards against was a hang, not an error
def test_resuming_a_finished_run_returns_its_metrics_and_changes_nothing(tiny_data, tmp_path):
    cfg = apply_overrides(get_preset("cpu"), [*TINY, "train.steps=2", "train.val_interval=100"])
    out = tmp_path / "done"
    metrics = train(cfg, tiny_data, out, progress=False, **FAST_VAL)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    again = train(cfg, tiny_data, out, resume=True, progress=False, **FAST_VAL)
    assert again == metrics and set(again) >= {"val_total", "val_cd_mm"}
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no step, no log line, no save


def test_init_fine_tunes_from_a_checkpoint_and_records_its_lineage(tiny_data, tmp_path):
    base_cfg = apply_overrides(get_preset("cpu"), [*TINY, "train.steps=3", "train.val_interval=100"])
    train(base_cfg, tiny_data, tmp_path / "base", progress=False, **FAST_VAL)
    base = read_checkpoint(tmp_path / "base" / "last.pt")
    # Other data mix and schedule, same network: a fine-tune from the base weights, counted from step 0.
    cfg = apply_overrides(
        base_cfg, ["data.chord_share=0.25", "loss.lambda_off=1.0", "train.lr=1e-9", "train.steps=2"]
    )
    train(cfg, tiny_data, tmp_path / "ft", init=tmp_path / "base" / "last.pt", progress=False, **FAST_VAL)
    ft = read_checkpoint(tmp_path / "ft" / "last.pt")
    assert ft["step"] == 2
    assert ft["init"]["step"] == 3 and ft["init"]["file"] == "last.pt" and len(ft["init"]["sha256"]) == 64
    log = rows(tmp_path / "ft" / "log.jsonl")
    assert log[0]["kind"] == "init" and log[0]["step"] == 0 and log[0]["from"] == ft["init"]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2]
    # At a learning rate of 1e-9 the weights are the base's: they were loaded, not re-initialised.
    for k, v in base["model"].items():
        torch.testing.assert_close(ft["model"][k], v, msg=k, atol=1e-6, rtol=0)
    # Another network is refused before any step, naming what differs.
    other = apply_overrides(base_cfg, ["decoder.hidden=16", "decoder.mod_hidden=16"])
    with pytest.raises(ValueError, match=r"another network.*decoder"):
        train(other, tiny_data, tmp_path / "bad", init=tmp_path / "base" / "last.pt", progress=False)
    assert not (tmp_path / "bad" / "last.pt").exists()
    # A change that moves no weight's shape (config.SHAPE_FREE) is a fine-tune: the same weights
    # taught to encode repeated points once.
    distinct = apply_overrides(base_cfg, ["encoder.distinct=true", "train.steps=1"])
    train(
        distinct,
        tiny_data,
        tmp_path / "distinct",
        init=tmp_path / "base" / "last.pt",
        progress=False,
        **FAST_VAL,
    )
    assert read_checkpoint(tmp_path / "distinct" / "last.pt")["config"]["encoder"]["distinct"] is True


def test_evaluate_writes_per_frame_rows_and_summary(tiny_data, tmp_path):
    cfg = apply_overrides(get_preset("cpu"), [*TINY, "train.steps=3", "train.val_interval=3"])
    train(cfg, tiny_data, tmp_path / "run", progress=False, **FAST_VAL)
    summary = evaluate(
        [tmp_path / "run" / "last.pt"],
        tiny_data,
        tmp_path / "eval",
        EvalConfig(resolution=32, stride=7),
        progress=False,
    )
    for kind in ("masking", "camera"):
        s = summary["methods"]["parco"][kind]
        assert s["frames"] == 2 and 0.0 <= s["tsr"] <= 1.0
        assert {"cd_mm_mean", "cd_mm_std", "fscore_5mm", "empty_meshes"} <= set(s)
        by_action = s["by_action"]
        assert sum(a["frames"] for a in by_action.values()) == s["frames"]
        assert set(by_action) <= {"settle", "elongate", "bend", "twist"}
    with (tmp_path / "eval" / "frames.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4
    assert {
        "method",
        "observation",
        "frame",
        "action",
        "genus",
        "gt_genus",
        "genus_match",
        "cd_mm",
        "fscore",
    } <= set(table[0])
    assert all(r["gt_genus"] == "1" for r in table)  # tiny sequences start from the rest ring
    assert (tmp_path / "eval" / "comparison.png").exists()
    assert json.loads((tmp_path / "eval" / "summary.json").read_text()) == json.loads(json.dumps(summary))


@pytest.fixture(scope="module")
def tiny_broad(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "broad"
    generate(
        out,
        GenerateConfig(
            sequences=3,
            frames=8,
            seed=4,
            surface_points=512,
            workers=1,
            chunk=8,
            scene="broad",
            camera="all",
            val_sequences=1,
        ),
        progress=False,
    )
    return out


def test_broad_preset_trains_and_evaluates_in_the_canonical_frame(tiny_broad, tmp_path):
    """The broad preset's windows (canonical, any rotation, mixed observations, chord queries) train,
    validate and evaluate end to end; the meshes are scored in each window's own frame."""
    cfg = apply_overrides(get_preset("broad"), [*TINY, "train.steps=4", "train.val_interval=4"])
    assert cfg.data.canonical and cfg.data.augment_rotate_any and cfg.data.chord_share > 0
    metrics = train(cfg, tiny_broad, tmp_path / "run", progress=False, **FAST_VAL)
    assert 0 < metrics["val_cd_mm"] < 1e4 and 0.0 <= metrics["val_genus_match"] <= 1.0
    summary = evaluate(
        [tmp_path / "run" / "last.pt"],
        tiny_broad,
        tmp_path / "eval",
        EvalConfig(resolution=24, stride=4),
        progress=False,
    )
    s = summary["methods"]["parco"]["camera"]
    assert s["frames"] == 2 and 0 < s["cd_mm_mean"] < 1e4
    with (tmp_path / "eval" / "frames.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert {"tilt_deg"} <= set(table[0])
    assert len(list((tmp_path / "eval" / "meshes").glob("*.glb"))) >= 1
