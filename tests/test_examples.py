"""The examples run as short smoke tests."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_plan_one_scene(capsys: pytest.CaptureFixture[str]) -> None:
    runpy.run_path(str(EXAMPLES / "plan_one_scene.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "candidates; chosen pdm/" in out and "switch: ask_slow=" in out


def test_smooth_candidates(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    module = runpy.run_path(str(EXAMPLES / "smooth_candidates.py"))
    module["main"](["--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "smoothed 6 candidates" in out and "collides True" in out
    assert "refined candidate" in out and ": SOLVED in" in out
    assert (tmp_path / "smooth_candidates.png").is_file()
