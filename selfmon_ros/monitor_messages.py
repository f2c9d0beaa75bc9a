"""What the agent publishes about its own reasoning beside its choice, as plain Python values
(no ROS): ``/text_attention``, ``/progress`` and ``/progress_keyed``.

Keys, array fields and :class:`~selfmon_ros.messages.MessageError` are in :mod:`selfmon_ros.messages`;
see msg_docs/text_attention.md, msg_docs/progress.md and msg_docs/progress_keyed.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from selfmon_ros.messages import (
    TOPIC_PROGRESS,
    TOPIC_PROGRESS_KEYED,
    TOPIC_TEXT_ATTENTION,
    ArrayDimension,
    ArrayFields,
    MessageError,
    parse_key,
)

# -- /progress, /text_attention -----------------------------------------------------------

ATTENTION_SUM_TOLERANCE = 1e-3  # float32 softmax weights sum to 1 within this


def text_attention_fields(key: str, weights: Any, topic: str = TOPIC_TEXT_ATTENTION) -> ArrayFields:
    """``/text_attention`` values: the agent's attention over the L instruction tokens at step ``key``.

    One dimension ``(key, L, L)``; ``data`` = the L weights (non-negative, summing to 1).
    """
    parse_key(key, topic, "layout.dim[0].label")
    vector = np.ascontiguousarray(weights, dtype=np.float32).reshape(-1)
    _check_attention(vector, topic, key)
    return ArrayFields((ArrayDimension(key, vector.size, vector.size),), vector)


def check_text_attention(
    dims: Sequence[ArrayDimension], data: Any, topic: str = TOPIC_TEXT_ATTENTION
) -> tuple[str, np.ndarray]:
    """``(key, weights)`` of a received ``/text_attention`` message, validated."""
    if len(dims) != 1:
        raise MessageError(topic, "layout.dim", f"expected 1 dimension (key), got {len(dims)}")
    key = dims[0].label
    parse_key(key, topic, "layout.dim[0].label")
    vector = np.asarray(data, dtype=np.float32).reshape(-1)
    if dims[0].size != vector.size or dims[0].stride != vector.size:
        problem = f"size/stride {dims[0].size}/{dims[0].stride} but {vector.size} values"
        raise MessageError(topic, "layout.dim[0]", problem, key)
    _check_attention(vector, topic, key)
    return key, vector


def _check_attention(vector: np.ndarray, topic: str, key: str) -> None:
    if vector.size == 0:
        raise MessageError(topic, "data", "empty: expected one weight per instruction token", key)
    bad = np.flatnonzero(~np.isfinite(vector) | (vector < 0.0))
    if bad.size:
        raise MessageError(topic, "data", f"entry {bad[0]} is not a finite non-negative weight: {vector[bad[0]]}", key)
    total = float(vector.sum(dtype=np.float64))
    if abs(total - 1.0) > ATTENTION_SUM_TOLERANCE:
        raise MessageError(topic, "data", f"weights sum to {total:.6f}, expected 1", key)


def checked_unit(value: Any, topic: str, field: str, subject: str) -> float:
    """A progress value as published: finite, in [0, 1]; else a MessageError naming ``field``."""
    value = float(value)
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise MessageError(topic, field, f"expected a finite value in [0, 1], got {value}", subject)
    return value


def progress_keyed_fields(key: str, progress_unit: float, topic: str = TOPIC_PROGRESS_KEYED) -> ArrayFields:
    """``/progress_keyed``: the value of ``/progress`` (in [0, 1]) with the key of the step it belongs to.

    One dimension ``(key, 1, 1)``, like ``/text_attention``'s.
    """
    parse_key(key, topic, "layout.dim[0].label")
    value = checked_unit(progress_unit, topic, "data", key)
    return ArrayFields((ArrayDimension(key, 1, 1),), np.asarray([value], dtype=np.float32))


def check_progress_keyed(
    dims: Sequence[ArrayDimension], data: Any, topic: str = TOPIC_PROGRESS_KEYED
) -> tuple[str, float]:
    """``(key, progress in [0, 1])`` of a received ``/progress_keyed`` message."""
    if len(dims) != 1 or dims[0].size != 1 or dims[0].stride != 1:
        raise MessageError(topic, "layout.dim", "expected one dimension (key, 1, 1)")
    key = dims[0].label
    parse_key(key, topic, "layout.dim[0].label")
    vector = np.asarray(data, dtype=np.float32).reshape(-1)
    if vector.size != 1 or not math.isfinite(float(vector[0])) or not 0.0 <= float(vector[0]) <= 1.0:
        raise MessageError(topic, "data", f"expected one finite value in [0, 1], got {vector[:4].tolist()}", key)
    return key, float(vector[0])


def check_progress(value: Any, topic: str = TOPIC_PROGRESS) -> float:
    """The progress monitor's estimate: finite, in [-1, 1] (a tanh output; the target is 1 at the goal)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise MessageError(topic, "data", f"expected a number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number) or not -1.0 <= number <= 1.0:
        raise MessageError(topic, "data", f"expected a finite value in [-1, 1], got {number}")
    return number
