"""The CommonRoad adapter's error type, shared by `commonroad` and its `_commonroad_*` helpers."""

from __future__ import annotations


class ScenarioFileError(ValueError):
    """A scenario file is missing, unreadable or malformed; the message is one line."""


def one_line(exc: BaseException) -> str:
    """``"Type: first line of the message"`` of an exception (its type alone if it has none)."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
