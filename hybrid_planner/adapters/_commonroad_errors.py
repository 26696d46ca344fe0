"""The CommonRoad adapter's error type, shared by `commonroad` and its `_commonroad_*` helpers."""

from __future__ import annotations


class ScenarioFileError(ValueError):
    """A scenario file is missing, unreadable or malformed; the message is one line."""


def one_line(exc: BaseException, whole: bool = False) -> str:
    """``"Type: first line of the message"`` of an exception (its type alone if it has none);
    ``whole``: every line of the message, joined into one."""
    text = [" ".join(str(exc).split())] if whole else str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text and text[0] else type(exc).__name__
