"""CLI: error paths give one line and exit 2; a short CommonRoad run writes its outputs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hybrid_planner.cli import COST_FUNCTIONS, build_parser, main, parse_seeds, to_json
from tests.hybrid_planner.data_paths import data_dir


def _err_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, f"expected one line on stderr, got {err}"
    assert err[0].startswith("hybrid-planner: error: ")
    return err[0]


def test_missing_scenario_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["commonroad", str(tmp_path / "nope.xml")]) == 2
    assert "no such file" in _err_line(capsys)


def test_malformed_scenario_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.cr.xml"
    bad.write_text("<commonRoad><not closed")
    assert main(["commonroad", str(bad)]) == 2
    assert str(bad) in _err_line(capsys)


def test_bad_config_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("fast:\n  horizn_s: 3\n")
    scen = tmp_path / "s.cr.xml"
    scen.write_text("x")
    assert main(["commonroad", str(scen), "--config", str(cfg)]) == 2
    assert "fast.horizn_s: unknown key" in _err_line(capsys)


def test_bad_seeds_and_env(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["highway", "--env", "highway-fast-v0", "--seeds", "5-1"]) == 2
    assert "--seeds" in _err_line(capsys)
    assert main(["highway", "--env", "moon-v0"]) == 2
    assert "--env" in _err_line(capsys)
    assert main(["benchmark", "/definitely/not/here"]) == 2
    assert "no such directory" in _err_line(capsys)


def test_parse_seeds() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("1,4-5") == [1, 4, 5]


def test_every_option_has_help() -> None:
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sp in subs.choices.items():  # type: ignore[attr-defined]
        for action in sp._actions:
            if action.dest != "help":
                assert action.help, f"{name} {action.dest} has no help"


def test_console_script_help() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hybrid_planner.cli", "commonroad", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--prediction" in out.stdout and "--json" in out.stdout


def test_commonroad_run_writes_solution_and_metrics(tmp_path: Path) -> None:
    scen = data_dir() / "SinD" / "CHN_SIND-831_1_T-75.cr.xml"
    sol, metrics = tmp_path / "sol.xml", tmp_path / "m.json"
    code = main(
        [
            "commonroad",
            str(scen),
            "--out",
            str(sol),
            "--json",
            str(metrics),
            "--plot",
            str(tmp_path / "run.png"),
        ]
    )
    assert code == 0
    m = json.loads(metrics.read_text())
    for key in (
        "goal_reached",
        "collision",
        "offroad",
        "steps",
        "cycle_ms_p50",
        "cycle_ms_p95",
        "cycle_ms_max",
        "cycle_cpu_ms_p50",
        "cycle_cpu_ms_p95",
        "distance_m",
        "mean_speed",
    ):
        assert key in m
    assert m["goal_reached"] and not m["collision"] and m["feasible"]
    # the chosen plans and every candidate a solver returned meet the vehicle bounds
    assert m["plan_bound_violation_max"] < 1e-4
    assert m["smoothed_beyond_bounds"] == 0 and m["smoothed_bound_violation_max"] < 1e-4
    # the solver stage is part of every cycle's time
    assert 0.0 < m["solver_stage_ms_p50"] <= m["cycle_ms_max"]
    assert m["solver_stage_ms_p50"] <= m["solver_stage_ms_p95"]
    # the executed 0.5 s steps end near, not on, the chosen plans (one input pair per step),
    # with the plans' heading (the ego never drops below HEADING_MIN_SPEED here)
    assert 0.0 < m["execution_lat_error_mean"] <= m["execution_lat_error_max"] < 0.1
    assert m["execution_yaw_error_max"] < 1e-6
    assert sol.is_file() and (tmp_path / "run.png").stat().st_size > 10_000


# --------------------------------------------------------------------------------------------
# outputs: checked before the run, written whatever fails at its end


def _closed_window(tmp_path: Path, dt: str | None = None) -> Path:
    """A highD copy whose goal time window closes at the initial step: a run of zero steps."""
    src = data_dir() / "highD" / "DEU_LocationALower43-1_431805_T-1880.cr.xml"
    text = src.read_text().replace(
        "<intervalEnd>1880</intervalEnd>", "<intervalEnd>0</intervalEnd>"
    )
    if dt is not None:
        text = text.replace('timeStepSize="0.2"', f'timeStepSize="{dt}"', 1)
    out = tmp_path / "closed" / "closed.cr.xml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return out


def _strict_json(path: Path) -> dict[str, object]:
    def no_constant(name: str) -> None:
        raise AssertionError(f"{path.name}: non-standard JSON constant {name}")

    data = json.loads(path.read_text(), parse_constant=no_constant)
    assert isinstance(data, dict)
    return data


def test_cost_function_is_a_choice(capsys: pytest.CaptureFixture[str]) -> None:
    from commonroad.common.solution import CostFunction

    assert set(COST_FUNCTIONS) == {c.name for c in CostFunction}
    with pytest.raises(SystemExit) as exc:
        main(["commonroad", "x.cr.xml", "--cost-function", "NOPE"])
    assert exc.value.code == 2 and "--cost-function" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["highway", "--env", "highway-fast-v0", "--max-steps", "0"],
        ["highway", "--env", "highway-fast-v0", "--max-steps", "-5"],
        ["highway", "--env", "highway-fast-v0", "--policy-frequency", "0"],
        ["demo", "--steps", "0"],
        ["benchmark", ".", "--workers", "0"],
    ],
    ids=["max-steps-0", "max-steps-neg", "policy-frequency-0", "demo-steps-0", "workers-0"],
)
def test_counts_must_be_positive(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "must be >= 1" in capsys.readouterr().err


def test_unwritable_outputs_fail_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = _closed_window(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("")
    for option in ("--out", "--json", "--log", "--plot"):
        assert main(["commonroad", str(scen), option, str(afile / "x")]) == 2
        line = _err_line(capsys)
        assert option in line and "afile" in line
    assert main(["commonroad", str(scen), "--json", str(tmp_path)]) == 2
    assert "is a directory" in _err_line(capsys)
    hw = ["highway", "--env", "highway-fast-v0", "--seeds", "0", "--max-steps", "1"]
    assert main([*hw, "--json", str(afile / "h.json")]) == 2
    assert "--json" in _err_line(capsys)
    for option in ("--json", "--out-dir"):
        assert main(["benchmark", str(scen.parent), option, str(afile / "x")]) == 2
        assert option in _err_line(capsys)


def test_zero_step_run_reports_missing_solution_and_writes_strict_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = _closed_window(tmp_path)
    sol, mj, log = tmp_path / "sol.xml", tmp_path / "m.json", tmp_path / "new" / "dir" / "l.jsonl"
    argv = ["commonroad", str(scen), "--out", str(sol), "--json", str(mj), "--log", str(log)]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert "termination" in out and "time_window_closed" in out  # the summary is printed
    assert "--out" in err and "not written" in err and len(err.strip().splitlines()) == 1
    m = _strict_json(mj)  # NaN cycle times are null
    assert m["steps"] == 0 and m["cycle_ms_p50"] is None
    assert "no step executed" in str(m["solution_error"])
    assert not sol.exists() and log.is_file()  # --log's folder is created
    # without --out nothing was asked that could not be done
    assert main(["commonroad", str(scen), "--json", str(mj)]) == 0


def test_json_write_failure_after_the_run_keeps_the_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hybrid_planner.cli as cli

    # the folder check passes, then the file cannot be written (e.g. the disk is full)
    monkeypatch.setattr(cli, "check_output", lambda path, option: None)
    afile = tmp_path / "afile"
    afile.write_text("")
    scen = _closed_window(tmp_path)
    assert main(["commonroad", str(scen), "--json", str(afile / "m.json")]) == 2
    out = capsys.readouterr()
    assert "termination" in out.out and "--json: cannot write" in out.err


def test_to_json_is_strict() -> None:
    import numpy as np

    data = {"a": float("nan"), "b": [np.float32(1.5), np.inf, np.int64(3)], "c": np.zeros(2)}
    assert to_json(data) == {"a": None, "b": [1.5, None, 3], "c": [0.0, 0.0]}
    json.dumps(to_json(data), allow_nan=False)


def test_commonroad_solution_write_failure_keeps_metrics(tmp_path: Path) -> None:
    from hybrid_planner.runners.commonroad import run_scenario

    scen = data_dir() / "SinD" / "CHN_SIND-831_1_T-75.cr.xml"
    afile = tmp_path / "afile"
    afile.write_text("")
    m = run_scenario(scen, solution_path=afile / "sol.xml", max_steps=2).metrics
    assert m["steps"] == 2 and "cannot write" in m["solution_error"]
    assert m["feasible"] is True  # the solution is still made and checked


# --------------------------------------------------------------------------------------------
# benchmark


def test_benchmark_solution_paths_keep_subfolders(tmp_path: Path) -> None:
    from hybrid_planner.runners.benchmark import solution_paths

    files = [tmp_path / "v1" / "s.cr.xml", tmp_path / "v2" / "s.cr.xml"]
    paths = solution_paths(files, tmp_path / "out", root=tmp_path)
    assert paths == [
        tmp_path / "out" / "v1" / "s.solution.xml",
        tmp_path / "out" / "v2" / "s.solution.xml",
    ]
    with pytest.raises(ValueError, match="would both write"):
        solution_paths(files, tmp_path / "out")


def test_benchmark_keeps_rows_when_solutions_cannot_be_written(tmp_path: Path) -> None:
    from hybrid_planner.config import PlannerConfig
    from hybrid_planner.runners.benchmark import run_benchmark

    afile = tmp_path / "afile"
    afile.write_text("")
    scen = data_dir() / "SinD" / "CHN_SIND-831_1_T-75.cr.xml"
    table = run_benchmark([scen], PlannerConfig(), out_dir=afile / "sols")
    (row,) = table["scenarios"]
    assert "error" not in row and row["steps"] > 0 and "cannot write" in row["solution_error"]
    assert table["summary"]["errors"] == 0 and table["summary"]["solution_errors"] == 1
    with pytest.raises(ValueError, match="workers"):
        run_benchmark([scen], PlannerConfig(), workers=0)


def test_benchmark_records_dt_warnings(tmp_path: Path) -> None:
    scen = _closed_window(tmp_path, dt="0.1")
    table_path = tmp_path / "t.json"
    with pytest.warns(UserWarning, match="disagrees"):
        assert (
            main(["benchmark", str(scen.parent), "--workers", "1", "--json", str(table_path)]) == 0
        )
    table = _strict_json(table_path)
    (row,) = table["scenarios"]  # type: ignore[misc]
    assert "0.200 s per step" in row["dt_warnings"][0]
    assert table["summary"]["dt_warnings"] == 1  # type: ignore[index]
    assert "dt warning" in str(table["summary_text"])


def test_benchmark_summary_ignores_non_finite_values() -> None:
    from hybrid_planner.runners.benchmark import summarize

    base = {"goal_reached": True, "collision": False, "offroad": False, "steps": 5}
    a = {**base, "scenario": "a", "cycle_cpu_ms_p50": 20.0, "cycle_cpu_ms_p95": 250.0}
    nan = {**base, "scenario": "b", "cycle_cpu_ms_p50": math.nan, "cycle_cpu_ms_p95": math.nan}
    null = {**base, "scenario": "c", "cycle_cpu_ms_p50": None, "cycle_cpu_ms_p95": None}
    for rows in ([a, nan, null], [nan, null, a]):
        s = summarize(rows, "kalman")["summary"]
        assert s["cycle_cpu_ms_p95_max"] == 250.0 and s["cycle_cpu_ms_p50_median"] == 20.0
