"""parco evaluate through the served path: the engine in-process and a live service over HTTP score
the same windows identically, and the scores mean what they say."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from parco.bench.served_eval import EngineBackend, HttpBackend, ServedEvalConfig, evaluate_served, tilt_bin


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    from parco.model.data.dataset import GenerateConfig, generate

    out = tmp_path_factory.mktemp("suite") / "broad"
    cfg = GenerateConfig(
        sequences=3,
        frames=6,
        seed=21,
        surface_points=1024,
        workers=1,
        chunk=6,
        scene="broad",
        camera="all",
        val_sequences=2,
    )
    generate(out, cfg, progress=False)
    return out


@pytest.fixture(scope="module")
def backend(service_bundle):
    b = EngineBackend(service_bundle)
    b.engine.anchor_mode = "observed_median"  # as a canonical bundle declares
    yield b
    b.engine.close()


CFG = ServedEvalConfig(resolution=24, stride=2, observations=("camera", "masking"))


def test_engine_path_scores_every_window(backend, suite, tmp_path):
    import dataclasses

    summary = evaluate_served(backend, suite, tmp_path, dataclasses.replace(CFG, plots=1), progress=False)
    assert len(list((tmp_path / "views").glob("*.png"))) == 2  # one picture per observation kind
    rows = (tmp_path / "frames.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 * 2  # header + kinds x val sequences x window ends (3, 5)
    assert {r["companion"] for r in csv.DictReader(rows)} == {"off"}  # no companion model
    for r in csv.DictReader(rows):  # the seen and unseen sides of every meshed window (side_errors)
        if r["cd_mm"] != "inf":
            assert 0.0 <= float(r["seen_share"]) <= 1.0
            if float(r["seen_share"]) > 0.0:
                assert np.isfinite(float(r["seen_signed_mm"]))
            if float(r["seen_share"]) < 1.0:
                assert float(r["unseen_abs_mm"]) >= 0.0 and np.isfinite(float(r["unseen_signed_mm"]))
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))
    for kind in ("camera", "masking"):
        s = summary["observations"][kind]
        assert s["frames"] == 4 and 0.0 <= s["tsr"] <= 1.0 and 0.0 <= s["fscore_5mm"] <= 1.0
        assert s["rejected"] == 0
        assert s["episodes"] == 2 and s["tsr_ci95"][0] <= s["tsr"] <= s["tsr_ci95"][1]
        assert np.isfinite(s["residual_median_mm"]) and s["residual_median_mm"] >= 0
        assert sum(v["frames"] for v in s["by_tilt"].values()) == 4
        assert sum(v["frames"] for v in s["by_action"].values()) == 4
    assert summary["scene"] == "broad" and summary["window"] == backend.window
    # Clouds that are not a band are sent too, and what the service says of them is recorded.
    assert set(summary["negatives"]) == {
        "gaussian_blob",
        "uniform_box",
        "plane_patch",
        "sphere_cap",
        "straight_rod",
    }
    # Chosen windows only (what a plot of one window needs): the same row as in the full run.
    first = rows[1].split(",")
    one = dataclasses.replace(CFG, windows=((int(first[1]), int(first[2])),), plots=1, negatives=False)
    evaluate_served(backend, suite, tmp_path / "one", one, progress=False)
    again = (tmp_path / "one" / "frames.csv").read_text().splitlines()
    assert len(again) == 1 + 2 and again[1] == rows[1]  # one window per kind, scored the same
    assert len(list((tmp_path / "one" / "views").glob("*.png"))) == 2
    for v in summary["negatives"].values():
        cfg = backend.engine.cfg
        within = (
            v["residual_median_mm"] <= cfg.residual_alarm_mm
            and v["residual_p90_mm"] <= cfg.residual_p90_alarm_mm
        )
        assert v["held_out_median_mm"] is not None  # 2000 points: more than the model's N
        held_out = (
            v["held_out_median_mm"] <= cfg.residual_alarm_mm
            and v["held_out_p90_mm"] <= cfg.residual_p90_alarm_mm
        )
        layer = v["surface_variation"] <= cfg.volume_alarm
        assert v["fits"] == (within and held_out and layer)
    for name in ("gaussian_blob", "uniform_box"):  # volumes of points: flagged whatever surface fits them
        v = summary["negatives"][name]
        assert v["surface_variation"] > backend.engine.cfg.volume_alarm and v["fits"] is False


def test_http_path_matches_the_engine(backend, suite, live_server, tmp_path, band_clouds):
    from parco.service.engine import Quality

    engine_summary = evaluate_served(backend, suite, tmp_path / "engine", CFG, progress=False)
    with live_server(engine=backend.engine, max_resolution=64, default_resolution=24) as srv:
        http = HttpBackend(srv.url)
        assert http.window == backend.window and http.min_points == backend.min_points
        quick = HttpBackend(srv.url, views=1, blend=1)  # each request asks for one view
        served = quick.reconstruct(band_clouds[:3], 24)
        want = backend.engine.reconstruct(band_clouds[:3], resolution=24, quality=Quality(1, 1)).residual
        assert (served.view, served.blend) == (0, 1) and "views 1" in quick.label
        assert served.residual_median_mm == pytest.approx(want.median_mm, abs=1e-3)
        http_summary = evaluate_served(http, suite, tmp_path / "http", CFG, progress=False)
    for name, v in engine_summary["negatives"].items():
        assert http_summary["negatives"][name]["residual_median_mm"] == pytest.approx(v["residual_median_mm"])
    for kind in CFG.observations:
        a, b = engine_summary["observations"][kind], http_summary["observations"][kind]
        for key in ("frames", "tsr", "cd_mm_mean", "fscore_5mm", "residual_median_mm", "rejected"):
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-6), (kind, key)


def test_a_window_the_service_cannot_take_is_a_counted_failure(backend, suite, tmp_path, monkeypatch):
    from parco.bench.served_eval import Refused

    def refuse(clouds, resolution):
        raise Refused("422: too few points")

    monkeypatch.setattr(backend, "reconstruct", refuse)
    s = evaluate_served(
        backend,
        suite,
        tmp_path,
        ServedEvalConfig(resolution=24, stride=2, observations=("camera",)),
        progress=False,
    )["observations"]["camera"]
    assert s["rejected"] == s["frames"] == 4 and s["tsr"] == 0.0 and s["fscore_5mm"] == 0.0


def test_tilt_bins():
    assert [tilt_bin(t) for t in (0.0, 14.9, 15.0, 44.0, 50.0, 89.0)] == [
        "0-15",
        "0-15",
        "15-30",
        "30-45",
        "45-60",
        "75-90",
    ]


def write_frames(path, rows):
    """A ``frames.csv`` as ``evaluate_served`` writes it, with the columns the rows have."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_paired_difference_resamples_episodes_and_keeps_windows_paired(tmp_path):
    from parco.bench.served_eval import paired_difference

    def write(path, match, cd):
        rows = [
            dict(
                observation="camera", sequence=e, frame=t, genus_match=match(e, t), cd_mm=cd(e, t), fscore=0.5
            )
            for e in range(12)
            for t in (3, 7, 11)
        ]
        write_frames(path, rows)

    write(tmp_path / "a.csv", lambda e, t: e % 3 != 0, lambda e, t: 8.0 + e)
    # B fixes one window in every episode A got wrong and is 1 mm better everywhere.
    write(tmp_path / "b.csv", lambda e, t: e % 3 != 0 or t == 3, lambda e, t: 7.0 + e)
    d = paired_difference(tmp_path / "a.csv", tmp_path / "b.csv")["camera"]
    assert d["windows"] == 36 and d["episodes"] == 12
    assert d["tsr"]["b_minus_a"] == pytest.approx(4 / 36)
    lo, hi = d["tsr"]["ci95"]
    assert 0 < lo <= 4 / 36 <= hi  # paired: every resample still shows the gain
    # Unpaired, episode-to-episode spread in CD (8-19 mm) would swamp 1 mm; paired it is exact.
    assert d["cd_mm_mean"]["b_minus_a"] == pytest.approx(-1.0)
    assert d["cd_mm_mean"]["ci95"] == pytest.approx([-1.0, -1.0])


def camera_row(e, t, **fields):
    """One camera window's row of a frames.csv for the breakdown tests: episode e, frame t."""
    return dict(observation="camera", sequence=e, frame=t, fscore=0.5, action="twist", **fields)


def test_breakdown_bins_the_error_by_points_and_size_and_ranks_the_episodes(tmp_path):
    from parco.bench.served_eval import breakdown

    # Episode e: 3 windows, CD 4 + 2e mm; e 0-1 sparse (50 points) and small, 2-3 dense and large.
    rows = [
        camera_row(
            e,
            t,
            genus_match=e != 3,
            cd_mm=4.0 + 2 * e,
            band_scale=0.75 if e < 2 else 1.25,
            tilt_deg=50.0,
            points_newest=50 if e < 2 else 2000,
        )
        for e in range(4)
        for t in (3, 7, 11)
    ]
    write_frames(tmp_path / "frames.csv", rows)
    d = breakdown(tmp_path / "frames.csv", worst=2)["camera"]
    assert d["windows"] == 12 and d["cd_mm_mean"] == pytest.approx(7.0)
    assert list(d["by_points_newest"]) == ["0-100", "1000-5000"]
    assert list(d["by_band_scale"]) == ["0.0-0.8", "1.2-inf"]
    sparse, dense = d["by_points_newest"].values()
    assert sparse["frames"] == dense["frames"] == 6
    assert sparse["cd_mm_mean"] == pytest.approx(5.0) and dense["cd_mm_mean"] == pytest.approx(9.0)
    assert sparse["cd_share"] + dense["cd_share"] == pytest.approx(1.0)
    assert dense["tsr"] == pytest.approx(0.5) and sparse["tsr"] == 1.0
    assert [e["sequence"] for e in d["worst_episodes"]] == [3, 2]
    assert d["worst_episodes"][0]["cd_mm_mean"] == pytest.approx(10.0)
    assert d["worst_episodes"][0]["points_newest"] == 2000
    assert "by_served_scale" not in d  # every window served as sent
    assert "unseen_signed_mm" not in sparse  # a run without side_errors' columns
    # With them: each bin's mean signed error of the unseen side (the small bands' outside the band,
    # the large ones' inside it), NaN rows (a side that was empty) left out.
    for r in rows:
        r.update(unseen_signed_mm=3.0 if r["band_scale"] < 1 else -6.0, unseen_abs_mm=6.0, seen_signed_mm=0.5)
    rows[0]["unseen_signed_mm"] = float("nan")
    write_frames(tmp_path / "frames.csv", rows)
    small, large = breakdown(tmp_path / "frames.csv")["camera"]["by_band_scale"].values()
    assert small["unseen_signed_mm"] == pytest.approx(3.0) and large["unseen_signed_mm"] == pytest.approx(
        -6.0
    )
    assert small["unseen_abs_mm"] == pytest.approx(6.0) and large["seen_signed_mm"] == pytest.approx(0.5)


def test_breakdown_bins_by_the_served_scale_and_measures_it_against_the_truth(tmp_path):
    from parco.bench.served_eval import breakdown

    # Episode e's windows served at s = 0.8 + 0.2 e (e = 1: as sent, an empty cell); the true band
    # scale grows with s, so the correlation is 1.
    rows = [
        camera_row(
            e,
            t,
            genus_match=e != 0,
            cd_mm=4.0 + e,
            band_scale=0.7 + 0.3 * e,
            tilt_deg=10.0,
            points_newest=500,
            scale="" if e == 1 else 0.8 + 0.2 * e,
        )
        for e in range(3)
        for t in (3, 7)
    ]
    write_frames(tmp_path / "frames.csv", rows)
    d = breakdown(tmp_path / "frames.csv")["camera"]
    assert list(d["by_served_scale"]) == ["0.00-0.85", "0.95-1.05", "1.15-inf"]
    low, one, high = d["by_served_scale"].values()
    assert low["frames"] == one["frames"] == high["frames"] == 2
    assert low["tsr"] == 0.0 and high["tsr"] == 1.0
    assert low["cd_mm_mean"] == pytest.approx(4.0) and high["cd_mm_mean"] == pytest.approx(6.0)
    assert d["served_scale_vs_band_scale"] == pytest.approx(1.0)


def test_compare_bundles_times_both_engines_on_the_same_windows(service_bundle, suite):
    from parco.bench.compare_bundles import compare
    from parco.service.engine import EngineConfig

    r = compare(
        str(service_bundle),
        str(service_bundle),
        str(suite),
        windows=1,
        repeats=1,
        old_refine=0,
        resolution=24,
    )
    assert r["windows"] == 1 and r["repeats"] == 1 and r["resolution"] == 24
    # The old bundle as it was served (no refinement), the new one as the engine serves it.
    assert r["old"]["refine_steps"] == 0 and r["new"]["refine_steps"] == EngineConfig.refine.steps > 0
    for side in ("old", "new"):
        assert r[side]["mesh"] > 0 and r[side]["end_to_end"] > 0
    for k in ("mesh", "end_to_end"):
        assert r["ratio_new_over_old"][k] == r["new"][k] / r["old"][k]
    assert (
        r["old"]["window_below"]
        == r["new"]["window_below"]
        == json.loads((service_bundle / "manifest.json").read_text())["points_per_frame"]
    )  # unset: the bundle's own count

    def served(**kw):  # the bundle against itself on one window, both refined, at 24^3
        return compare(str(service_bundle), str(service_bundle), str(suite), 1, 1, 40, 24, **kw)

    r = served(old_window_below=0)
    assert (r["old"]["window_below"], r["old"]["refine_steps"]) == (0, EngineConfig.refine.steps)
    assert r["old"]["companion"] is None and r["new"]["companion"] is None
    r = served(new_companion=str(service_bundle))
    assert r["new"]["companion"] == str(service_bundle) and r["old"]["companion"] is None
    assert r["new"]["companion_views"] == 0
    r = served(new_companion=str(service_bundle), new_companion_views=2)
    assert r["new"]["companion_views"] == 2 and r["old"]["companion_views"] == 0
    assert r["new"]["views"] == r["old"]["views"] == EngineConfig.views
    r = served(new_companion=str(service_bundle), new_companion_views=1, new_views=2)
    assert (r["new"]["views"], r["new"]["companion_views"]) == (2, 1)
    assert r["old"]["views"] == EngineConfig.views


def test_window_points_measures_each_lag_against_the_newest_frame_s_tube(suite, tmp_path):
    from parco.bench.window_points import lag_residuals, main
    from parco.model.data.dataset import BandDataset

    data = BandDataset(suite)
    rows = lag_residuals(data, "val", window=4, stride=2)
    assert [(r["sequence"], r["frame"]) for r in rows] == [
        (s.index, t) for s in data.split("val") for t in (3, 5)
    ]
    for r in rows:
        s = next(q for q in data.split("val") if q.index == r["sequence"])
        assert r["points_newest"] == len(s.camera_points(r["frame"]))
        # The newest frame's points lie on its own tube up to the camera's depth noise (at most 3 mm).
        newest = np.abs(s.tube(r["frame"], model_units=False).sdf(s.camera_points(r["frame"])))
        assert r["lags"][0] == pytest.approx(float(np.median(newest)) * 1e3) and r["lags"][0] < 3.0
        assert len(r["lags"]) == 4 and all(v >= 0 for v in r["lags"])
    out = tmp_path / "lags.json"
    main(["--data", str(suite), "--stride", "2", "--sparse", "1000000", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["all"]["windows"] == len(rows) == written["newest_below_1000000"]["windows"]
    assert written["all"]["lag0_median_mm"] == pytest.approx(
        np.median([r["lags"][0] for r in rows]), abs=1e-3
    )


def test_the_engine_backend_passes_a_refined_scale_on(service_bundle):
    b = EngineBackend(service_bundle, scale_lr=0.005)
    try:
        assert b.engine.cfg.refine.scale_lr == 0.005 and "scale step 0.005" in b.label
    finally:
        b.engine.close()
    plain = EngineBackend(service_bundle)
    try:
        assert plain.engine.cfg.refine.scale_lr == 0.0 and "scale step" not in plain.label
    finally:
        plain.engine.close()
