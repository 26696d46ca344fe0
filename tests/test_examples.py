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
