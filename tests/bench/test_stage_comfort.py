"""The before/after comfort figure reads benchmark runs and counts per scenario."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.stage_comfort import PAIRS, main, paired, summary


def _run(folder: Path, values: dict[str, list[float]]) -> Path:
    """A run folder with the PAIRS' variants: three regular scenarios and one in its goal."""
    folder.mkdir(parents=True)
    for variant, vals in values.items():
        rows = [
            {"scenario": f"s{i}", "initial_in_goal": False, "lat_accel_rms": v, "jerk_rms": 2 * v}
            for i, v in enumerate(vals)
        ]
        rows.append({"scenario": "goal", "initial_in_goal": True, "lat_accel_rms": 9.0})
        (folder / f"commonroad_{variant}.json").write_text(json.dumps({"scenarios": rows}))
    return folder


def test_pairs_and_counts(tmp_path: Path) -> None:
    before, after = PAIRS[0][0], PAIRS[0][1]
    vals = {before: [1.0, 0.5, 0.2], after: [0.8, 0.6, 0.2]}
    run = _run(tmp_path / "r", {**vals, PAIRS[1][0]: [1.0] * 3, PAIRS[1][1]: [0.5] * 3})
    x, y = paired(run, before, after, "lat_accel_rms")
    assert x.tolist() == [1.0, 0.5, 0.2] and y.tolist() == [0.8, 0.6, 0.2]  # (goal left out)
    s = summary(x, y)
    assert (s["lower"], s["higher"], s["n"]) == (1.0, 1.0, 3.0)
    assert s["median_change"] == pytest.approx(0.0) and s["median_after"] == pytest.approx(0.6)
    out = tmp_path / "fig.png"
    assert main(["--runs", str(run), "--labels", "r", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert np.isfinite(summary(*paired(run, *PAIRS[1][:2], "jerk_rms"))["median_change"])


def test_a_missing_run_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="run bench.commonroad_bench first"):
        paired(tmp_path, *PAIRS[0][:2], "jerk_rms")
    with pytest.raises(SystemExit, match="one label per run"):
        main(["--runs", str(tmp_path), "--labels", "a", "b", "--out", str(tmp_path / "f.png")])


def test_make_bench_runs_the_variants_the_figure_needs() -> None:
    """``make bench`` draws the figure from its own CommonRoad run: every variant of PAIRS must
    be in that run, which must come before the figure's step."""
    import importlib

    from bench.run_all import STEPS

    for step in STEPS:
        importlib.import_module(step[0])
    names = [s[0] for s in STEPS]
    cr = STEPS[names.index("bench.commonroad_bench")]
    variants = cr[cr.index("--variants") + 1].split(",")
    assert all(v in variants for pair in PAIRS for v in pair[:2])
    assert names.index("bench.commonroad_bench") < names.index("bench.stage_comfort")
