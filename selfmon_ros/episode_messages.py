"""The episode-level topic contract, as plain Python values (no ROS): ``/instruction``,
``/episode_instruction``, ``/sim_identity``, the ``/episode_result`` JSON and its scoring, and the
``/sim_status`` vocabulary.

Per-step topics, keys and :class:`~selfmon_ros.messages.MessageError` are in
:mod:`selfmon_ros.messages`; see msg_docs/episode_result.md and msg_docs/sim_status.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from graph_sim import metrics
from graph_sim.formats import TRAJECTORY_STEP_SIZE
from selfmon_ros.messages import (
    MAX_VIEWPOINT_ID_LENGTH,
    TOPIC_EPISODE_INSTRUCTION,
    TOPIC_EPISODE_RESULT,
    TOPIC_INSTRUCTION,
    TOPIC_SIM_IDENTITY,
    Limits,
    MessageError,
    quote,
)

# -- /episode_result status, /sim_status events ----------------------------------------

STATUS_STOPPED = "stopped"
STATUS_MAX_STEPS = "max_steps"
STATUS_TIMEOUT = "timeout"
STATUS_ERROR = "error"
STATUS_CANCELLED = "cancelled"  # ended by a call of the sim's ~/cancel service
EPISODE_STATUSES = (STATUS_STOPPED, STATUS_MAX_STEPS, STATUS_TIMEOUT, STATUS_ERROR, STATUS_CANCELLED)
# The agent did not end these episodes: they count as failed wherever it stood.
FAILED_STATUSES = (STATUS_TIMEOUT, STATUS_ERROR, STATUS_CANCELLED)

# First word of every /sim_status line, so a script can filter them.
EVENT_WAITING = "waiting"  # no agent connected yet
EVENT_STARTED = "started"  # an episode was reset and its first step published
EVENT_REJECTED = "rejected"  # a /chosen_viewpoint or /instruction message was refused
EVENT_TIMEOUT = "timeout"  # a step got no valid choice within step_timeout
EVENT_INTERRUPTED = "interrupted"  # a human instruction replaced the running episode
EVENT_FINISHED = "finished"  # an episode ended; its result is on /episode_result
EVENT_ERROR = "error"  # the data of the running episode is broken (e.g. a corrupt feature line)
EVENT_SUMMARY = "summary"  # every selected dataset episode is done
EVENT_CLASH = "clash"  # another sim announced itself on this ROS domain
EVENT_CANCELLED = "cancelled"  # ~/cancel ended the running episode
STATUS_EVENTS = (
    EVENT_WAITING,
    EVENT_STARTED,
    EVENT_REJECTED,
    EVENT_TIMEOUT,
    EVENT_INTERRUPTED,
    EVENT_FINISHED,
    EVENT_ERROR,
    EVENT_SUMMARY,
    EVENT_CLASH,
    EVENT_CANCELLED,
)

RESULT_KEYS = ("instr_id", "scan", "trajectory", "status")  # plus "metrics" for dataset episodes


# -- /instruction, /episode_instruction -------------------------------------------------


@dataclass(frozen=True)
class EpisodeAnnouncement:
    """``/episode_instruction`` (``diagnostic_msgs/KeyValue``): the episode whose steps follow."""

    instr_id: str  # key: the instr_id of every step key of the episode
    instruction: str  # value: the text the agent follows


def check_announcement(
    key: Any, value: Any, max_characters: int, topic: str = TOPIC_EPISODE_INSTRUCTION
) -> EpisodeAnnouncement:
    """A received announcement: an id that makes valid keys and a non-empty instruction of bounded size."""
    if not isinstance(key, str) or not key or key != key.strip() or len(key) > MAX_VIEWPOINT_ID_LENGTH:
        expected = f"an instr_id (non-empty, no surrounding blanks, at most {MAX_VIEWPOINT_ID_LENGTH} characters)"
        raise MessageError(topic, "key", f"expected {expected}, got {quote(key)}")
    check_instruction(value, max_characters, topic, "value")
    return EpisodeAnnouncement(key, value)


def announcement_or_reject(
    key: Any, value: Any, limits: Limits, reject: Callable[[str], object]
) -> EpisodeAnnouncement | None:
    """A node's reading of an announcement: a malformed one is handed to ``reject`` with why, and None
    returned, so the episode under way goes on."""
    try:
        return check_announcement(key, value, limits.max_instruction_characters)
    except MessageError as error:
        reject(f"dropped: {error} (the current episode goes on)")
        return None


def check_instruction(text: Any, max_characters: int, topic: str = TOPIC_INSTRUCTION, field: str = "data") -> str:
    """An instruction text: a non-empty string of at most ``max_characters``."""
    if not isinstance(text, str):
        raise MessageError(topic, field, f"expected a string, got {type(text).__name__}")
    if not text.strip():
        raise MessageError(topic, field, "empty instruction")
    if len(text) > max_characters:
        problem = f"{len(text)} characters, more than the limit of {max_characters}: {quote(text)}"
        raise MessageError(topic, field, problem)
    return text


# -- /sim_identity -------------------------------------------------------------------------


def identity_json(identity: str, host: str, pid: int, episodes: str) -> str:
    """What a sim announces on ``/sim_identity``, so that a second sim on the domain is named."""
    return json.dumps({"id": identity, "host": host, "pid": pid, "episodes": episodes}, ensure_ascii=False)


def parse_identity(text: str, topic: str = TOPIC_SIM_IDENTITY) -> dict[str, Any]:
    try:
        identity = json.loads(text)
    except (json.JSONDecodeError, TypeError) as error:
        raise MessageError(topic, "data", f"invalid JSON: {error}") from None
    if not isinstance(identity, dict) or not isinstance(identity.get("id"), str) or not identity["id"]:
        raise MessageError(topic, "data", f"expected an object with a non-empty 'id', got {quote(text)}")
    return identity


# -- /episode_result ----------------------------------------------------------------------


def episode_result_json(
    instr_id: str,
    scan: str,
    trajectory: Sequence[Sequence[Any]],
    status: str,
    metrics: Mapping[str, float] | None = None,
) -> str:
    """The ``/episode_result`` JSON text; ``metrics`` is left out for episodes without a reference path."""
    result: dict[str, Any] = {
        "instr_id": instr_id,
        "scan": scan,
        "trajectory": [[str(vp), float(heading), float(elevation)] for vp, heading, elevation in trajectory],
        "status": status,
    }
    if metrics is not None:
        result["metrics"] = {name: float(value) for name, value in metrics.items()}
    check_episode_result(result)
    try:
        return json.dumps(result, allow_nan=False, ensure_ascii=False)
    except ValueError as error:
        raise MessageError(TOPIC_EPISODE_RESULT, "metrics", f"not standard JSON: {error}") from error


def parse_episode_result(text: str) -> dict[str, Any]:
    """Decode and validate an ``/episode_result`` JSON text."""
    try:
        result = json.loads(text)
    except json.JSONDecodeError as error:
        problem = f"invalid JSON at character {error.pos}: {error.msg}"
        raise MessageError(TOPIC_EPISODE_RESULT, "data", problem) from error
    check_episode_result(result)
    return result


def check_episode_result(result: Any) -> None:
    topic = TOPIC_EPISODE_RESULT
    if not isinstance(result, dict):
        raise MessageError(topic, "data", f"expected a JSON object, got {type(result).__name__}")
    for name in RESULT_KEYS:
        if name not in result:
            raise MessageError(topic, name, "missing")
    for name in ("instr_id", "scan"):
        if not isinstance(result[name], str) or not result[name]:
            raise MessageError(topic, name, f"expected a non-empty string, got {result[name]!r}")
    if result["status"] not in EPISODE_STATUSES:
        raise MessageError(topic, "status", f"expected one of {EPISODE_STATUSES}, got {result['status']!r}")
    trajectory = result["trajectory"]
    if not isinstance(trajectory, list) or not trajectory:
        raise MessageError(topic, "trajectory", "expected a non-empty list of [viewpoint, heading, elevation]")
    for index, step in enumerate(trajectory):
        valid = (
            isinstance(step, (list, tuple))
            and len(step) == TRAJECTORY_STEP_SIZE
            and isinstance(step[0], str)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in step[1:])
        )
        if not valid:
            raise MessageError(topic, "trajectory", f"entry {index} is not [viewpoint, heading, elevation]: {step!r}")
    metrics = result.get("metrics")
    if metrics is not None:
        if not isinstance(metrics, dict):
            raise MessageError(topic, "metrics", f"expected an object of numbers, got {type(metrics).__name__}")
        for name, value in metrics.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MessageError(topic, f"metrics.{name}", f"expected a finite number, got {value!r}")


def score_episode(
    viewpoints: Sequence[str], reference: Sequence[str], distance: Any, status: str
) -> metrics.EpisodeMetrics:
    """graph_sim's metrics of a walk; an episode of a failed status (``FAILED_STATUSES``) fails.

    The one rule by which the sim scores an ``/episode_result`` and ``evaluate`` rescores a bag.
    """
    scores = metrics.episode_metrics(list(viewpoints), list(reference), distance)
    if status in FAILED_STATUSES:
        scores = dataclasses.replace(scores, success=False, spl=0.0, sdtw=0.0)
    return scores


# -- /sim_status ---------------------------------------------------------------------------


def status_line(event: str, subject: str, reason: str) -> str:
    """``"<event> <subject>: <reason>"``, e.g. ``"rejected 17_0/2: viewpoint 'x' is not navigable ..."``."""
    if event not in STATUS_EVENTS:
        raise ValueError(f"unknown status event {event!r}; known: {STATUS_EVENTS}")
    return f"{event} {subject}: {reason}"
