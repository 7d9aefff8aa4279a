"""The rescaling gate's threshold, chosen from two served runs: one without rescaling, one gated low.

The engine is deterministic, and a window whose measured size ratio (``frames.csv``'s ``size_ratio``,
``Engine.size_ratio``) is at most the gate's high threshold is served exactly as without rescaling. So
a run gated at a low threshold t0 (``parco evaluate --rescale-outside 0 t0``) and a run without it
(``--rescale-outside 0 0``) give, for every threshold T >= t0, what the gate at T serves: the gated
run's row where the ratio exceeds T, the ungated one's elsewhere. This checks that premise (the rows
served at scale 1 match the ungated run's to the last digit, else it refuses) and reports, per T, how
many windows were rescaled, TSR, CD and F-score, and the paired difference against the ungated run
with a 95 % interval over episodes (``served_eval.paired_scores``).

    python -m parco.bench.rescale_gate results/v2/select/stage7_window512/frames.csv \
        results/v2/select/gate110/frames.csv --thresholds 1.1,1.125,1.15,1.2,1.25,1.3 \
        --out results/v2/select/gate_thresholds.json

Camera rows only (the choice's observation kind). Torch-free.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from parco.bench.served_eval import paired_scores, read_rows


def _num(row: dict[str, Any], field: str) -> float:
    try:
        return float(row.get(field) or "nan")
    except ValueError:
        return math.nan


def _camera(path: str | Path) -> dict[tuple[int, int], dict[str, Any]]:
    return {(r["sequence"], r["frame"]): r for r in read_rows(path) if r["observation"] == "camera"}


def thresholds(base_csv: str | Path, gated_csv: str | Path, values: list[float]) -> dict[str, Any]:
    """Per threshold: the windows rescaled and the scores of the gate at it (see the module)."""
    base, gated = _camera(base_csv), _camera(gated_csv)
    if base.keys() != gated.keys():
        raise ValueError("the two runs scored different windows")
    keys = sorted(base)
    as_sent = {k for k in keys if _num(gated[k], "scale") == 1.0}
    for k in as_sent:
        if (gated[k]["cd_mm"], gated[k]["genus_match"]) != (base[k]["cd_mm"], base[k]["genus_match"]):
            raise ValueError(f"window {k} was served at scale 1 but differs from the ungated run")
    out: dict[str, Any] = {"windows": len(keys), "thresholds": {}}
    for t in values:
        above = {k for k in keys if _num(gated[k], "size_ratio") > t}
        if above & as_sent:
            raise ValueError(f"threshold {t:g} is below the gated run's own: it served such windows as sent")
        pairs = [{"sequence": k[0], "a": base[k], "b": gated[k] if k in above else base[k]} for k in keys]
        entry: dict[str, Any] = {"rescaled": len(above)}
        for key, v in paired_scores(pairs).items():
            entry[key] = {"ungated": v["a"], "gated": v["b"], "difference": v["b_minus_a"], "ci95": v["ci95"]}
        out["thresholds"][f"{t:g}"] = entry
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", help="frames.csv of the run without rescaling")
    ap.add_argument("gated", help="frames.csv of the run gated at a low threshold")
    ap.add_argument("--thresholds", default="1.1,1.125,1.15,1.175,1.2,1.25,1.3")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    result = thresholds(a.base, a.gated, [float(v) for v in a.thresholds.split(",")])
    result.update(base=a.base, gated=a.gated)
    text = json.dumps(result, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
