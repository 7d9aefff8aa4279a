"""The training-step profile times fp32 and bf16 autocast on the same batches, alternating."""

import math

import pytest

from parco.bench.train_step import profile
from tests.support import TINY_TRAIN


def test_profile_alternates_the_precisions_and_reports_their_ratio(tiny_data):
    r = profile(str(tiny_data), "cpu", steps=3, rounds=2, threads=1, overrides=list(TINY_TRAIN))
    assert [x["mode"] for x in r["rounds"]] == ["fp32", "bf16", "fp32", "bf16"]
    assert all(x["median_step_s"] > 0 and math.isfinite(x["loss"]) for x in r["rounds"])
    # Each mode starts from the same weights and batches: its rounds end at the same loss, and the
    # two modes end close to each other (bfloat16 rounding, not another computation).
    fp32, bf16 = ([x["loss"] for x in r["rounds"] if x["mode"] == m] for m in ("fp32", "bf16"))
    assert fp32[0] == fp32[1] and bf16[0] == bf16[1]
    assert bf16[0] == pytest.approx(fp32[0], rel=0.05)
    med = r["median_step_s"]
    assert r["bf16_over_fp32"] == med["bf16"] / med["fp32"]
