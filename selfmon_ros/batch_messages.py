"""Step batches, as plain Python values (no ROS): every step the sim has due, in one keyed pair.

Per-step messages cost the three processes of an evaluation about a millisecond each, ten per
step; a batch carries the due steps of every concurrent episode in four messages. A batch
holds the same values as the steps' ``/navigable`` + ``/observation`` pairs, row for row:

* ``/navigable_batch`` (``diagnostic_msgs/DiagnosticStatus``): ``name`` = the batch key,
  ``values`` = one ``KeyValue(step key, name)`` per candidate row, each step's rows together,
  STOP first;
* ``/observation_batch`` (``sensor_msgs/PointCloud2``): ``header.frame_id`` = the batch key,
  one point per row: heading, elevation, distance (float64) and the F features (float32);
* ``/chosen_batch`` (``DiagnosticStatus``): ``name`` = the batch key answered, ``values`` =
  one ``KeyValue(step key, viewpoint or STOP)`` per step answered;
* ``/progress_batch`` (``sensor_msgs/JointState``): ``header.frame_id`` = the batch key,
  ``name`` = the step keys answered, ``position`` = each one's ``/progress`` value.

Each step is checked as its own ``/navigable`` + ``/observation`` would be; a bad step is
refused alone and the others are answered. msg_docs/step_batches.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_sim.panorama import ActionSet
from selfmon_ros.messages import (
    MAX_BATCHED_EPISODES,
    MAX_KEY_LENGTH,
    TOPIC_CHOSEN_BATCH,
    TOPIC_NAVIGABLE_BATCH,
    TOPIC_OBSERVATION_BATCH,
    TOPIC_PROGRESS_BATCH,
    Choice,
    Limits,
    MessageError,
    check_feature_matrix,
    check_navigable,
    parse_choice,
    parse_key,
    quote,
)
from selfmon_ros.monitor_messages import checked_unit

GEOMETRY_FIELDS = ("heading", "elevation", "distance")  # float64, as /navigable's position, velocity, effort
FEATURES_FIELD = "features"  # float32 x F, as /observation's row
MAX_BATCH_STEPS = MAX_BATCHED_EPISODES  # steps per batch: one per concurrent episode
POINT_FLOAT32, POINT_FLOAT64 = 7, 8  # sensor_msgs/PointField datatypes


def row_dtype(feature_dim: int) -> np.dtype:
    """One ``/observation_batch`` point: a candidate row's geometry and features, little-endian."""
    return np.dtype([*((name, "<f8") for name in GEOMETRY_FIELDS), (FEATURES_FIELD, "<f4", (feature_dim,))])


def check_batch_key(key: Any, topic: str, field: str) -> str:
    if not isinstance(key, str) or not key or key != key.strip() or len(key) > MAX_KEY_LENGTH:
        raise MessageError(topic, field, f"expected a batch key (non-empty, no surrounding blanks), got {quote(key)}")
    return key


@dataclass(frozen=True)
class StepBatch:
    """What one batch carries: its key and each step's key and action set (features included)."""

    key: str
    steps: tuple[tuple[str, ActionSet], ...]

    def rows(self) -> tuple[list[tuple[str, str]], np.ndarray]:
        """``(step key, name)`` per row, and the rows' geometry and features as one table."""
        if not self.steps:
            raise ValueError("a step batch needs at least one step")
        feature_dim = self.steps[0][1].features.shape[1]
        labels: list[tuple[str, str]] = []
        table = np.zeros(sum(len(actions.names) for _, actions in self.steps), row_dtype(feature_dim))
        start = 0
        for key, actions in self.steps:
            end = start + len(actions.names)
            labels.extend((key, name) for name in actions.names)
            table["heading"][start:end] = actions.rel_headings
            table["elevation"][start:end] = actions.rel_elevations
            table["distance"][start:end] = actions.distances
            table[FEATURES_FIELD][start:end] = actions.features
            start = end
        return labels, table


def split_batch(
    batch_key: str, labels: Sequence[tuple[str, str]], table: np.ndarray, limits: Limits
) -> list[tuple[str, ActionSet | MessageError]]:
    """Each step of a received batch, checked as a ``/navigable`` + ``/observation`` pair would be.

    The structure (row counts, step count, a step's rows together) is checked for the whole
    batch, which is refused as one; a step whose values break the contract comes back as its
    :class:`MessageError`, the others as their action sets.
    """
    if len(labels) != len(table):
        problem = f"{len(table)} points, but {TOPIC_NAVIGABLE_BATCH} names {len(labels)} rows"
        raise MessageError(TOPIC_OBSERVATION_BATCH, "width", problem, batch_key)
    spans: dict[str, list[int]] = {}  # step key -> [first row, one past its last], in the batch's order
    for index, (key, _) in enumerate(labels):
        span = spans.setdefault(key, [index, index])
        if span[1] != index:
            problem = f"the rows of step {quote(key)} are not together (row {index})"
            raise MessageError(TOPIC_NAVIGABLE_BATCH, "values", problem, batch_key)
        span[1] = index + 1
    if len(spans) > MAX_BATCH_STEPS:
        problem = f"{len(spans)} steps, more than {MAX_BATCH_STEPS}"
        raise MessageError(TOPIC_NAVIGABLE_BATCH, "values", problem, batch_key)
    steps: list[tuple[str, ActionSet | MessageError]] = []
    for key, (first, last) in spans.items():
        try:
            parse_key(key, TOPIC_NAVIGABLE_BATCH, "values[].key")
            limits.check_navigable_size(key, last - first, TOPIC_NAVIGABLE_BATCH)
            part = table[first:last]
            names = [name for _, name in labels[first:last]]
            fields = check_navigable(
                key, names, part["heading"], part["elevation"], part["distance"], TOPIC_NAVIGABLE_BATCH
            )
            features = np.ascontiguousarray(part[FEATURES_FIELD], dtype=np.float32)
            check_feature_matrix(features, TOPIC_OBSERVATION_BATCH, key)
            steps.append((key, fields.actions.with_features(features)))
        except MessageError as error:
            steps.append((key, error))
    return steps


def check_cloud_layout(
    batch_key: str, fields: Sequence[tuple[str, int, int, int]], point_step: int, width: int, size: int, limits: Limits
) -> int:
    """The feature width F of an ``/observation_batch`` whose layout is :func:`row_dtype`'s, checked
    (``fields``: name, offset, datatype, count per PointField) before its data is read."""
    topic = TOPIC_OBSERVATION_BATCH
    names = tuple(field[0] for field in fields)
    if names != (*GEOMETRY_FIELDS, FEATURES_FIELD):
        raise MessageError(topic, "fields", f"expected {(*GEOMETRY_FIELDS, FEATURES_FIELD)}, got {names}", batch_key)
    feature_dim = int(fields[-1][3])
    if not 1 <= feature_dim <= limits.max_feature_values:
        problem = f"{feature_dim} features per point, expected 1..max_feature_values = {limits.max_feature_values}"
        raise MessageError(topic, "fields[3].count", problem, batch_key)
    dtype = row_dtype(feature_dim)
    kinds = (POINT_FLOAT64,) * len(GEOMETRY_FIELDS) + (POINT_FLOAT32,)
    expected = tuple((name, dtype.fields[name][1], kind) for name, kind in zip(names, kinds, strict=True))
    got = tuple((name, int(offset), int(datatype)) for name, offset, datatype, _ in fields)
    if got != expected or any(int(count) != 1 for *_, count in fields[:-1]):
        raise MessageError(topic, "fields", f"expected (name, offset, datatype) {expected}, got {got}", batch_key)
    if point_step != dtype.itemsize:
        raise MessageError(topic, "point_step", f"expected {dtype.itemsize}, got {point_step}", batch_key)
    if width > MAX_BATCH_STEPS * (limits.max_candidates + 1) or size != width * point_step:
        problem = f"{size} bytes for {width} points of {point_step} (at most {MAX_BATCH_STEPS} steps)"
        raise MessageError(topic, "data", problem, batch_key)
    return feature_dim


def parse_answers(batch_key: Any, pairs: Sequence[tuple[Any, Any]]) -> tuple[str, list[Choice | MessageError]]:
    """A received ``/chosen_batch``: its batch key, and each entry as a :class:`Choice` or why it is refused."""
    key = check_batch_key(batch_key, TOPIC_CHOSEN_BATCH, "name")
    if len(pairs) > MAX_BATCH_STEPS:
        raise MessageError(TOPIC_CHOSEN_BATCH, "values", f"{len(pairs)} answers, more than {MAX_BATCH_STEPS}", key)
    answers: list[Choice | MessageError] = []
    for step_key, value in pairs:
        try:
            answers.append(parse_choice(step_key, value, TOPIC_CHOSEN_BATCH))
        except MessageError as error:
            answers.append(error)
    return key, answers


def check_progress_batch(batch_key: Any, names: Sequence[Any], values: Any) -> list[tuple[str, float]]:
    """A received ``/progress_batch``: ``(step key, progress in [0, 1])`` per entry."""
    topic = TOPIC_PROGRESS_BATCH
    key = check_batch_key(batch_key, topic, "header.frame_id")
    values = list(values)
    if len(values) != len(names):
        raise MessageError(topic, "position", f"{len(values)} values for {len(names)} names", key)
    checked = []
    for name, value in zip(names, values, strict=True):
        parse_key(name, topic, "name[]")
        checked.append((name, checked_unit(value, topic, "position", name)))
    return checked
