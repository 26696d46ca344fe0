"""Slow pathway: scene QA with a VLM or the rule-based reasoner (docs/slow_pathway.md).

``schema`` (one answer schema), ``prompts`` (BEV and visual prompts), ``backends`` (registry:
``rule_based`` default, ``openai``), ``parsing`` (tolerant JSON), ``consistency`` (hallucination
checks and discard counts) and ``runner`` (async runner, record/replay cache).
"""

from hybrid_planner.slow.consistency import DiscardCounter, check_consistency
from hybrid_planner.slow.parsing import parse_answer
from hybrid_planner.slow.prompts import Camera, Prompt, build_prompt, save_prompt_images
from hybrid_planner.slow.runner import AsyncSlowRunner, ReplayCache
from hybrid_planner.slow.schema import (
    ANSWER_JSON_SCHEMA,
    AnswerError,
    KeyObject,
    SlowAnswer,
    to_feedback,
    validate_answer,
)

__all__ = [
    "ANSWER_JSON_SCHEMA",
    "AnswerError",
    "AsyncSlowRunner",
    "Camera",
    "DiscardCounter",
    "KeyObject",
    "Prompt",
    "ReplayCache",
    "SlowAnswer",
    "build_prompt",
    "check_consistency",
    "parse_answer",
    "save_prompt_images",
    "to_feedback",
    "validate_answer",
]
