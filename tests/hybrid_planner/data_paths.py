"""Where the shared CommonRoad dev scenarios live, and how tests ask for them.

The data sit beside the project in ``../shared/data/commonroad/{highD,exiD,SinD}`` and are never
copied into it. Without them the data tests skip with a reason, except under ``CI=true``, where
missing data is a failure (a CI run that silently skipped every data test would prove nothing).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

DATA_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "commonroad"
DATASETS = ("highD", "exiD", "SinD")


def _missing(reason: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI=true: the shared CommonRoad data must be present)")
    pytest.skip(reason)


def data_dir() -> Path:
    """The CommonRoad data directory; skips (fails under CI=true) when it is absent."""
    if not DATA_DIR.is_dir():
        _missing(f"CommonRoad dev data not found at {DATA_DIR.resolve()}")
    return DATA_DIR


def scenario_files(dataset: str | None = None) -> list[Path]:
    """Sorted ``*.cr.xml`` paths of one dataset (or all); empty when the data are absent."""
    if not DATA_DIR.is_dir():
        return []
    sets = DATASETS if dataset is None else (dataset,)
    return sorted(p for d in sets for p in (DATA_DIR / d).glob("*.cr.xml"))


def scenario_params(dataset: str | None = None, first_only: bool = False) -> list[Any]:
    """``pytest.param`` list of scenario paths for ``parametrize``.

    When the data are absent the list holds one ``None`` parameter; tests pass it to
    :func:`require`, which skips (or fails under CI) with the reason.
    """
    files = scenario_files(dataset)
    if first_only:
        files = files[:1]
    if not files:
        return [pytest.param(None, id="no-data")]
    return [pytest.param(f, id=f.name.removesuffix(".cr.xml")) for f in files]


def require(path: Path | None) -> Path:
    """The scenario path, or skip/fail when the data are absent."""
    if path is None:
        data_dir()
        _missing("no CommonRoad scenarios found in the data directory")
    assert path is not None
    return path
