"""The size-measure bench: its circle fit, its summary, and a run over a generated dataset."""

import numpy as np
import pytest

from parco.bench.size_measures import MEASURES, POWERS, circle_radius, measure, shown_spread, summarize


def test_circle_radius_reads_a_rings_radius_off_an_arc_in_any_pose():
    rng = np.random.default_rng(0)
    t = rng.uniform(0.0, 1.2, 200)  # about 70 degrees of a ring
    arc = np.column_stack([2.0 * np.cos(t), 2.0 * np.sin(t), 0.01 * rng.standard_normal(200)])
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    assert circle_radius(arc @ q.T + [0.3, -1.0, 5.0]) == pytest.approx(2.0, rel=0.02)
    assert np.isnan(circle_radius(arc[:5]))


def test_summary_finds_an_exact_measure_and_a_noisy_one():
    rng = np.random.default_rng(1)
    scales = rng.uniform(0.8, 1.2, 50)
    noise = np.exp(0.2 * rng.standard_normal(50))
    rows = [
        dict(newest=0.3 * s, window=0.3 * s * n, circle=float("nan"), surface=0.5 * s, band_scale=s)
        for s, n in zip(scales, noise, strict=True)
    ]
    d = summarize(rows)
    assert d["windows"] == 50 and d["band_scale_log_std"] == pytest.approx(np.std(np.log(scales)))
    assert d["newest"]["log_ratio_std"] == pytest.approx(0.0, abs=1e-12)
    assert d["newest"]["corr_log"] == pytest.approx(1.0)
    assert d["surface"]["median"] == pytest.approx(0.5 * np.median(scales))
    assert d["window"]["log_ratio_std"] == pytest.approx(np.std(np.log(noise)))
    assert d["window"]["corr_log"] < 0.9
    assert d["circle"] == {"windows": 0}


def test_a_partial_frame_spread_is_lowest_between_no_frame_and_the_full_one_for_a_noisy_measure():
    """log measure = log scale + noise of the same spread: shrinking by p leaves
    std((1 - p) log scale - p noise), lowest at p = 1/2 with 1/sqrt(2) of either end's spread."""
    rng = np.random.default_rng(2)
    log_scale = 0.15 * rng.standard_normal(4000)
    noise = 0.15 * rng.standard_normal(4000)
    rows = [
        dict(newest=float(np.exp(a + b)), band_scale=float(np.exp(a)), window=1.0, circle=1.0, surface=1.0)
        for a, b in zip(log_scale, noise, strict=True)
    ]
    d = shown_spread(rows, "newest")
    assert set(d["spread"]) == {f"{p:g}" for p in POWERS}
    assert d["spread"]["0"] == pytest.approx(np.std(log_scale))  # no frame: the bands' own spread
    assert d["spread"]["1"] == pytest.approx(np.std(noise), rel=1e-6)  # the full frame: the noise's
    assert d["best"]["power"] == pytest.approx(0.5, abs=0.03)
    assert d["best"]["spread"] == pytest.approx(0.15 / np.sqrt(2), rel=0.05)
    assert d["best"]["spread"] <= min(d["spread"].values()) + 1e-12
    assert summarize(rows)["powers"] == d
    assert shown_spread(rows[:2], "newest") == {"measure": "newest", "windows": 2}


def test_measure_runs_over_a_datasets_camera_windows(tiny_data):
    d = measure(tiny_data, split="val", stride=4)
    assert d["windows"] > 0
    for m in MEASURES:
        assert d[m]["windows"] > 0
    assert d["surface"]["windows"] == d["windows"]
    assert 0.05 < d["surface"]["median"] < 1.0  # model units: a band inside the unit domain
    assert np.isnan(d["surface"]["corr_log"])  # one band size: nothing to correlate with
