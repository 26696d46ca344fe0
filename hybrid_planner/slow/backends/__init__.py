"""Slow-pathway back ends: a one-method :class:`SlowBackend` protocol and a registry by name.

Built-in names: ``rule_based`` (the default, deterministic, not a VLM), ``openai`` (any
OpenAI-compatible chat-completions endpoint) and ``transformers`` (a local Hugging Face model,
needs torch and transformers). Built-ins are imported on first use, so naming ``rule_based`` never
imports an HTTP or torch stack.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from hybrid_planner.slow.prompts import Prompt
from hybrid_planner.types import Scene


class BackendError(RuntimeError):
    """A back end could not produce a raw answer; the runner counts ``reason_code``.

    Attributes:
        reason_code: e.g. ``timeout``, ``http_error``, ``connection_error``, ``bad_response``.
        message: detail.
    """

    def __init__(self, reason_code: str, message: str) -> None:
        super().__init__(f"{reason_code}: {message}")
        self.reason_code = reason_code
        self.message = message


@runtime_checkable
class SlowBackend(Protocol):
    """Answers a prompt with a raw answer: JSON text or an already decoded dict.

    ``name`` is stored in the answer's ``backend`` field. ``ask`` may block (the runner calls it
    on a worker thread) and may raise; the runner turns every exception into a counted discard.
    """

    name: str

    def ask(self, prompt: Prompt, scene: Scene) -> str | dict[str, Any]:
        """Raw answer to ``prompt`` about the snapshot ``scene``."""
        ...


_BUILTIN: dict[str, tuple[str, str]] = {
    "rule_based": ("hybrid_planner.slow.backends.rule_based", "RuleBasedBackend"),
    "openai": ("hybrid_planner.slow.backends.openai", "OpenAIBackend"),
    "transformers": ("hybrid_planner.slow.backends.transformers", "TransformersBackend"),
}
_REGISTRY: dict[str, Callable[..., SlowBackend]] = {}

#: Name of the default back end.
DEFAULT_BACKEND = "rule_based"


def register_backend(name: str, factory: Callable[..., SlowBackend]) -> None:
    """Register a back-end factory (a class or function taking keyword options) under ``name``."""
    if name in _REGISTRY or name in _BUILTIN:
        raise ValueError(f"slow back end {name!r} is already registered")
    _REGISTRY[name] = factory


def available_backends() -> tuple[str, ...]:
    """Names that :func:`make_backend` accepts."""
    return tuple(sorted(set(_BUILTIN) | set(_REGISTRY)))


def make_backend(name: str = DEFAULT_BACKEND, **options: Any) -> SlowBackend:
    """Build the back end registered under ``name`` with keyword ``options``.

    Raises:
        KeyError: unknown name (the message lists the known ones).
    """
    if name in _REGISTRY:
        return _REGISTRY[name](**options)
    if name not in _BUILTIN:
        raise KeyError(f"unknown slow back end {name!r} (known: {', '.join(available_backends())})")
    module, attr = _BUILTIN[name]
    factory: Callable[..., SlowBackend] = getattr(importlib.import_module(module), attr)
    return factory(**options)


__all__ = [
    "DEFAULT_BACKEND",
    "BackendError",
    "SlowBackend",
    "available_backends",
    "make_backend",
    "register_backend",
]
