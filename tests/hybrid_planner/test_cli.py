"""CLI: error paths give one line and exit 2; a short CommonRoad run writes its outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hybrid_planner.cli import build_parser, main, parse_seeds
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
    assert sol.is_file() and (tmp_path / "run.png").stat().st_size > 10_000
