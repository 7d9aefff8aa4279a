"""Summaries of per-window scores: intervals that respect the episode structure."""

from __future__ import annotations

import numpy as np
import pytest

from parco.model.scoring import episode_interval, summarise


def _rows(matches_per_episode: list[list[bool]], cd: float = 5.0) -> list[dict]:
    return [
        {"sequence": e, "genus_match": m, "cd_mm": cd + e, "fscore": 0.5, "gt_genus": 1, "action": "bend"}
        for e, ms in enumerate(matches_per_episode)
        for m in ms
    ]


def tsr(rows: list[dict]) -> float:
    return float(np.mean([r["genus_match"] for r in rows]))


def test_interval_resamples_episodes_not_windows():
    # 20 episodes of 3 windows, each episode right or wrong as a whole: 60 windows but 20 draws.
    clustered = _rows([[e % 2 == 0] * 3 for e in range(20)])
    as_if_independent = [{**r, "sequence": i} for i, r in enumerate(clustered)]
    lo, hi = episode_interval(clustered, tsr)
    lo_iid, hi_iid = episode_interval(as_if_independent, tsr)
    assert lo < 0.5 < hi and lo_iid < 0.5 < hi_iid
    assert hi - lo > 1.4 * (hi_iid - lo_iid)  # about sqrt(3) wider
    assert episode_interval(clustered, tsr) == [lo, hi]  # seeded


def test_interval_of_a_constant_is_a_point_and_of_nothing_nan():
    assert episode_interval(_rows([[True] * 3] * 5), tsr) == [1.0, 1.0]
    assert all(np.isnan(episode_interval([], tsr)))


def test_summary_reports_intervals_and_episodes():
    rows = _rows([[True, True, False], [True, False, False], [True, True, True], [False, False, False]])
    rows[0]["cd_mm"] = float("inf")  # an empty mesh: left out of the CD, as in the mean
    s = summarise(rows, 0.0)
    assert s["episodes"] == 4 and s["frames"] == 12
    lo, hi = s["tsr_ci95"]
    assert lo <= s["tsr"] <= hi
    lo, hi = s["cd_mm_mean_ci95"]
    assert 5.0 <= lo <= s["cd_mm_mean"] <= hi <= 8.0
    assert s["cd_mm_mean"] == pytest.approx(np.mean([r["cd_mm"] for r in rows[1:]]))


def _ring(radius: float, tube: float):
    from parco.core.tube import Tube

    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    nodes = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=1)
    return Tube.from_nodes(nodes, np.full(len(a), tube))


def test_side_errors_tell_the_seen_side_from_a_thinner_unseen_side():
    from parco.core.mesh import Mesh
    from parco.model.scoring import SIDE_COLUMNS, GroundTruth, side_errors

    rng = np.random.default_rng(0)
    true = _ring(0.5, 0.1)  # model units; 150 mm per unit: a 15 mm tube
    cloud = true.sample_surface(4000, rng)[0]
    truth = GroundTruth(true, cloud, 150.0)
    thin = _ring(0.5, 0.05).sample_surface(4000, rng)[0]
    # The mesh: the true surface where x > 0 (seen), a tube of half the radius where x < 0 (unseen).
    verts = np.concatenate([cloud[cloud[:, 0] > 0], thin[thin[:, 0] < 0]])
    mesh = Mesh(verts, np.array([[0, 1, 2]]))
    observed = cloud[cloud[:, 0] > 0.05]
    e = side_errors(mesh, truth, observed)
    assert set(e) == set(SIDE_COLUMNS)
    assert 0.4 < e["seen_share"] < 0.6
    assert abs(e["seen_signed_mm"]) < 0.5  # on the true surface
    assert e["unseen_signed_mm"] == pytest.approx(-7.5, abs=0.5)  # half the radius inside the band
    assert e["unseen_abs_mm"] == pytest.approx(7.5, abs=0.5)
    assert e["truth_unseen_mm"] == pytest.approx(7.5, abs=1.0)  # the true unseen side is that far off
    # A larger unseen side lies outside the band: positive.
    fat = _ring(0.5, 0.15).sample_surface(4000, rng)[0]
    e = side_errors(
        Mesh(np.concatenate([cloud[cloud[:, 0] > 0], fat[fat[:, 0] < 0]]), [[0, 1, 2]]), truth, observed
    )
    assert e["unseen_signed_mm"] == pytest.approx(7.5, abs=0.5)
    # Nothing to split: NaN.
    assert all(np.isnan(v) for v in side_errors(Mesh.empty(), truth, observed).values())
    assert all(np.isnan(v) for v in side_errors(mesh, truth, np.empty((0, 3))).values())
