"""The per-step topic contract between the sim and an agent, as plain Python values (no ROS).

Topic names and QoS, the step key ``"<instr_id>/<step>"``, size limits, and the fields of ``/navigable``,
``/observation`` and ``/chosen_viewpoint``. Episode-level topics: :mod:`selfmon_ros.episode_messages`; the
agent's attention and progress: :mod:`selfmon_ros.monitor_messages`; ROS messages: :mod:`selfmon_ros.ros_messages`.
Every check raises :class:`MessageError`, naming topic, field and key, so a malformed message is traced to its
sender at once. Topics: msg_docs/topics.md.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_sim.panorama import STOP_NAME, ActionSet, Candidate

# -- topics --------------------------------------------------------------------------

TOPIC_INSTRUCTION = "/instruction"
TOPIC_EPISODE_INSTRUCTION = "/episode_instruction"
TOPIC_SIM_IDENTITY = "/sim_identity"
TOPIC_NAVIGABLE = "/navigable"
TOPIC_OBSERVATION = "/observation"
TOPIC_CHOSEN_VIEWPOINT = "/chosen_viewpoint"
TOPIC_PROGRESS = "/progress"
TOPIC_PROGRESS_KEYED = "/progress_keyed"
TOPIC_TEXT_ATTENTION = "/text_attention"
TOPIC_EPISODE_RESULT = "/episode_result"
TOPIC_SIM_STATUS = "/sim_status"
# Drawing a run (frame map, msg_docs/conventions.md): the sim's house and agent, the agent's choice.
TOPIC_HOUSE_MARKERS = "/house_markers"
TOPIC_AGENT_POSE = "/agent_pose"
TOPIC_AGENT_PATH = "/agent_path"
TOPIC_CANDIDATE_MARKERS = "/candidate_markers"
TOPIC_GOAL_POSE = "/goal_pose"  # the topic RViz's and Nav2's pose goals use
TOPIC_ODOM = "/odom"  # the sim's simulated base in drive mode, 20 Hz
TOPIC_DIAGNOSTICS = "/diagnostics"  # every node, once a second (the standard diagnostics topic)
TOPIC_PANORAMA_VIEWS = "/panorama_views"  # a camera's 36 views of a step, for the features node
# Step batches (the sim's step_batches): every step due at once in one keyed pair, answered at once.
TOPIC_NAVIGABLE_BATCH = "/navigable_batch"
TOPIC_OBSERVATION_BATCH = "/observation_batch"
TOPIC_CHOSEN_BATCH = "/chosen_batch"
TOPIC_PROGRESS_BATCH = "/progress_batch"
BATCH_TOPICS = (TOPIC_NAVIGABLE_BATCH, TOPIC_OBSERVATION_BATCH, TOPIC_CHOSEN_BATCH, TOPIC_PROGRESS_BATCH)

RELIABLE = "reliable"
VOLATILE = "volatile"
TRANSIENT_LOCAL = "transient_local"


@dataclass(frozen=True)
class TopicQoS:
    """QoS of one topic in ROS-free terms (``ros_messages.qos_profile`` builds the profile)."""

    reliability: str
    durability: str
    depth: int


# A late agent must still get the current episode, a late sim the identity of another, and a
# late recorder every result, hence transient-local there; per-step traffic is volatile (a
# stale step is worthless). /instruction is a person's input: volatile, like `ros2 topic pub`.
# A sim serves at most this many episodes at once; the per-step topics' history holds two
# steps of each (a burst of answers and the steps they trigger are never overwritten), and
# the agent's reader of /episode_instruction holds every running episode's announcement.
MAX_CONCURRENT_EPISODES = 16
MAX_BATCHED_EPISODES = 256  # with step batches, which carry any number of steps in one message (bench_ros)
STEP_DEPTH = 2 * MAX_CONCURRENT_EPISODES
BATCH_DEPTH = 4
TOPIC_QOS: dict[str, TopicQoS] = {
    TOPIC_INSTRUCTION: TopicQoS(RELIABLE, VOLATILE, 10),
    # The sim's writer keeps its concurrent_episodes announcements (1 by default).
    TOPIC_EPISODE_INSTRUCTION: TopicQoS(RELIABLE, TRANSIENT_LOCAL, MAX_BATCHED_EPISODES),
    TOPIC_SIM_IDENTITY: TopicQoS(RELIABLE, TRANSIENT_LOCAL, 1),
    TOPIC_NAVIGABLE: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_OBSERVATION: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_CHOSEN_VIEWPOINT: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_PROGRESS: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_PROGRESS_KEYED: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_TEXT_ATTENTION: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    # Up to MAX_BATCHED_EPISODES episodes can end at once (a step timeout of every one): room for two rounds.
    TOPIC_EPISODE_RESULT: TopicQoS(RELIABLE, TRANSIENT_LOCAL, 2 * MAX_BATCHED_EPISODES),
    TOPIC_SIM_STATUS: TopicQoS(RELIABLE, VOLATILE, 10),
    # The house, where the agent stands and its walk are state a late viewer needs at once.
    TOPIC_HOUSE_MARKERS: TopicQoS(RELIABLE, TRANSIENT_LOCAL, 1),
    TOPIC_AGENT_POSE: TopicQoS(RELIABLE, TRANSIENT_LOCAL, STEP_DEPTH),  # every step of every concurrent episode
    TOPIC_AGENT_PATH: TopicQoS(RELIABLE, TRANSIENT_LOCAL, 1),
    TOPIC_CANDIDATE_MARKERS: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_GOAL_POSE: TopicQoS(RELIABLE, VOLATILE, STEP_DEPTH),
    TOPIC_DIAGNOSTICS: TopicQoS(RELIABLE, VOLATILE, 10),
    TOPIC_ODOM: TopicQoS(RELIABLE, VOLATILE, 10),
    # A step's 36 views come in one burst: the history holds two panoramas.
    TOPIC_PANORAMA_VIEWS: TopicQoS(RELIABLE, VOLATILE, 72),
    # The sim sends a batch once the one before is answered: one or two are in flight.
    TOPIC_NAVIGABLE_BATCH: TopicQoS(RELIABLE, VOLATILE, BATCH_DEPTH),
    TOPIC_OBSERVATION_BATCH: TopicQoS(RELIABLE, VOLATILE, BATCH_DEPTH),
    TOPIC_CHOSEN_BATCH: TopicQoS(RELIABLE, VOLATILE, BATCH_DEPTH),
    TOPIC_PROGRESS_BATCH: TopicQoS(RELIABLE, VOLATILE, BATCH_DEPTH),
}

# Topics for viewers and monitoring only (RViz, Foxglove, a Nav2 base, rqt): no score,
# --from-bag figure or report is made from them, so a recording may leave them out.
UNSCORED_TOPICS = (
    TOPIC_HOUSE_MARKERS,
    TOPIC_AGENT_POSE,
    TOPIC_AGENT_PATH,
    TOPIC_CANDIDATE_MARKERS,
    TOPIC_GOAL_POSE,
    TOPIC_ODOM,
    TOPIC_DIAGNOSTICS,
)


def most_concurrent_episodes(step_batches: bool) -> int:
    """How many episodes a sim may serve at once: the per-step topics' history bounds it, batches do not."""
    return MAX_BATCHED_EPISODES if step_batches else MAX_CONCURRENT_EPISODES


def check_unrecorded(topics: Sequence[str], what: str) -> tuple[str, ...]:
    """``topics`` a recorder leaves out, checked: each must be one of :data:`UNSCORED_TOPICS`."""
    for topic in topics:
        if topic not in UNSCORED_TOPICS:
            raise ValueError(
                f"{what}: {topic!r} cannot be left out of a recording; only topics nothing is scored "
                f"from can: {', '.join(UNSCORED_TOPICS)}"
            )
    return tuple(topics)


# -- fields ----------------------------------------------------------------------------

KEY_SEPARATOR = "/"
FEATURE_DIM_LABEL = "feature"  # label of the second /observation layout dimension
OBSERVATION_DIMS = 2
# A viewpoint id is one token of printable characters; R2R ids are 32 hex digits.
MAX_VIEWPOINT_ID_LENGTH = 256
MAX_KEY_LENGTH = MAX_VIEWPOINT_ID_LENGTH + 1 + 20  # "<instr_id>/<step>", a step of up to 20 digits

# Text that came in from outside is quoted in logs and /sim_status up to this many characters.
MAX_QUOTED_CHARACTERS = 200


class MessageError(ValueError):
    """A message (or a value about to become one) breaks the topic contract."""

    def __init__(self, topic: str, field: str | None, problem: str, key: str | None = None):
        self.topic, self.field, self.problem, self.key = topic, field, problem, key
        where = f"topic {topic}"
        if key is not None:
            where += f", key {quote(key)}"
        if field is not None:
            where += f", field '{field}'"
        super().__init__(f"{where}: {problem}")


def quote(text: Any, limit: int = MAX_QUOTED_CHARACTERS) -> str:
    """``repr`` of outside text, cut to ``limit`` characters with the full length said."""
    value = text if isinstance(text, str) else str(text)
    if len(value) <= limit:
        return repr(value)
    return f"{value[:limit]!r}... ({len(value)} characters)"


def check_minimums(parameters: Any, **minimums: float) -> None:
    """Refuse the first attribute of ``parameters`` (a node's parameters) below its minimum."""
    for name, minimum in minimums.items():
        if getattr(parameters, name) < minimum:
            raise ValueError(f"parameter '{name}' must be >= {minimum}, got {getattr(parameters, name)}")


@dataclass(frozen=True)
class Limits:
    """Sizes past which a message is refused before any work is done on it (node parameters)."""

    max_candidates: int = 64  # navigable viewpoints per step, STOP not counted (R2R: at most 17 per viewpoint)
    max_feature_values: int = 4096  # values per candidate feature row F (the paper's: 2176)
    max_instruction_characters: int = 5000  # R2R's longest instruction has under 2,000

    def __post_init__(self) -> None:
        check_minimums(self, max_candidates=1, max_feature_values=1, max_instruction_characters=1)

    def check_navigable_size(self, key: str, names: int, topic: str = TOPIC_NAVIGABLE) -> None:
        if names - 1 > self.max_candidates:
            problem = f"{names - 1} candidates, more than max_candidates = {self.max_candidates}"
            raise MessageError(topic, "name", problem, key)

    def check_observation_size(
        self, key: str, rows: int, columns: int, values: int, topic: str = TOPIC_OBSERVATION
    ) -> None:
        if rows - 1 > self.max_candidates:
            problem = f"{rows - 1} candidate rows, more than max_candidates = {self.max_candidates}"
            raise MessageError(topic, "layout.dim[0].size", problem, key)
        if columns > self.max_feature_values:
            problem = f"{columns} values per row, more than max_feature_values = {self.max_feature_values}"
            raise MessageError(topic, "layout.dim[1].size", problem, key)
        if values > (self.max_candidates + 1) * self.max_feature_values:
            problem = f"{values} values, more than (max_candidates + 1) x max_feature_values allow"
            raise MessageError(topic, "data", problem, key)


# -- key ---------------------------------------------------------------------------------


def make_key(instr_id: str, step: int) -> str:
    """``"<instr_id>/<step>"``: what pairs the two halves of one step's observation."""
    if not isinstance(instr_id, str) or not instr_id or instr_id != instr_id.strip():
        raise ValueError(f"instr_id must be a non-empty string without surrounding blanks, got {instr_id!r}")
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    return f"{instr_id}{KEY_SEPARATOR}{int(step)}"


def parse_key(key: str, topic: str, field: str) -> tuple[str, int]:
    """``(instr_id, step)`` of a key; the step is after the *last* separator."""
    instr_id, separator, step_text = key.rpartition(KEY_SEPARATOR)
    if not separator or not instr_id or not step_text.isascii() or not step_text.isdigit():
        raise MessageError(topic, field, f"expected '<instr_id>{KEY_SEPARATOR}<step>', got {quote(key)}")
    return instr_id, int(step_text)


# -- /navigable ----------------------------------------------------------------------------


@dataclass(frozen=True)
class NavigableFields:
    """One ``/navigable`` JointState: the step's action set (without features) under its key."""

    key: str  # header.frame_id
    actions: ActionSet  # name, position (relative headings), velocity (elevations), effort (distances)
    stamp: tuple[int, int] = (0, 0)  # header.stamp (sec, nanosec): the sim stamps /agent_pose alike

    @property
    def names(self) -> tuple[str, ...]:
        return self.actions.names

    @property
    def viewpoints(self) -> tuple[str, ...]:
        return self.actions.viewpoints


def navigable_fields(key: str, candidates: Sequence[Candidate]) -> NavigableFields:
    """The ``/navigable`` values of one step (``graph_sim.env.Observation.candidates``)."""
    actions = ActionSet.from_candidates(candidates)
    return check_navigable(key, actions.names, actions.rel_headings, actions.rel_elevations, actions.distances)


def _finite_vector(values: Any, expected: int, topic: str, field: str, key: str | None) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise MessageError(topic, field, f"expected a flat list, got shape {array.shape}", key)
    if array.size != expected:
        raise MessageError(topic, field, f"has {array.size} entries, expected {expected} (one per name)", key)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise MessageError(topic, field, f"entry {bad[0]} is not finite: {array[bad[0]]}", key)
    return array


def check_navigable(
    key: str, names: Sequence[str], position: Any, velocity: Any, effort: Any, topic: str = TOPIC_NAVIGABLE
) -> NavigableFields:
    """Validate the field values of a ``/navigable`` message and return them as arrays."""
    parse_key(key, topic, "header.frame_id")
    names = tuple(names)
    if not names or names[0] != STOP_NAME:
        got = quote(names[0]) if names else None
        raise MessageError(topic, "name", f"entry 0 must be {STOP_NAME!r}, got {got}", key)
    for index, name in enumerate(names[1:], start=1):
        if not isinstance(name, str) or not name or name != name.strip():
            raise MessageError(topic, "name", f"entry {index} is not a viewpoint id: {quote(name)}", key)
    if len(set(names)) != len(names):
        duplicate = next(name for name, count in Counter(names).items() if count > 1)
        raise MessageError(topic, "name", f"viewpoint {quote(duplicate)} appears more than once", key)
    count = len(names)
    headings = _finite_vector(position, count, topic, "position", key)
    elevations = _finite_vector(velocity, count, topic, "velocity", key)
    distances = _finite_vector(effort, count, topic, "effort", key)
    outside = np.flatnonzero((headings <= -math.pi) | (headings > math.pi))
    if outside.size:
        index = outside[0]
        raise MessageError(topic, "position", f"entry {index} = {headings[index]} rad is outside (-pi, pi]", key)
    negative = np.flatnonzero(distances < 0.0)
    if negative.size:
        index = negative[0]
        raise MessageError(topic, "effort", f"entry {index} is a negative distance: {distances[index]}", key)
    for field, values in (("position", headings), ("velocity", elevations), ("effort", distances)):
        if values[0] != 0.0:
            raise MessageError(topic, field, f"entry 0 ({STOP_NAME}) must be 0, got {values[0]}", key)
    return NavigableFields(key, ActionSet(names, headings, elevations, distances))


# -- /observation --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArrayDimension:
    """One ``std_msgs/MultiArrayDimension``."""

    label: str
    size: int
    stride: int


@dataclass(frozen=True)
class ArrayFields:
    """The values of one Float32MultiArray (``/observation``, ``/text_attention``); the key labels dim 0."""

    dims: tuple[ArrayDimension, ...]  # /observation: (key, K + 1), ("feature", F)
    data: np.ndarray  # float32, row-major; layout.data_offset is 0

    @property
    def key(self) -> str:
        return self.dims[0].label


def flatten_features(key: str, features: np.ndarray, topic: str = TOPIC_OBSERVATION) -> ArrayFields:
    """The ``/observation`` values of a ``(K + 1) x F`` feature matrix (``Observation.features``)."""
    parse_key(key, topic, "layout.dim[0].label")
    matrix = np.asarray(features)
    if matrix.ndim != OBSERVATION_DIMS or matrix.shape[0] < 1 or matrix.shape[1] < 1:
        raise MessageError(topic, "data", f"expected a non-empty (K + 1) x F matrix, got shape {matrix.shape}", key)
    matrix = np.ascontiguousarray(matrix, dtype=np.float32)
    check_feature_matrix(matrix, topic, key)
    rows, columns = matrix.shape
    dims = (ArrayDimension(key, rows, rows * columns), ArrayDimension(FEATURE_DIM_LABEL, columns, columns))
    return ArrayFields(dims, matrix.reshape(-1))


def check_feature_matrix(matrix: np.ndarray, topic: str, key: str) -> None:
    bad = np.argwhere(~np.isfinite(matrix))
    if bad.size:
        row, column = bad[0]
        problem = f"value at row {row}, column {column} is not finite: {matrix[row, column]}"
        raise MessageError(topic, "data", problem, key)
    if np.any(matrix[0] != 0.0):
        raise MessageError(topic, "data", f"row 0 ({STOP_NAME}) must be all zeros", key)


def unflatten_features(
    dims: Sequence[ArrayDimension], data: Any, data_offset: int = 0, topic: str = TOPIC_OBSERVATION
) -> tuple[str, np.ndarray]:
    """``(key, (K + 1) x F float32 matrix)`` from the values of an ``/observation`` message."""
    if len(dims) != OBSERVATION_DIMS:
        problem = f"expected {OBSERVATION_DIMS} dimensions (key, feature), got {len(dims)}"
        raise MessageError(topic, "layout.dim", problem)
    rows_dim, feature_dim = dims
    key = rows_dim.label
    parse_key(key, topic, "layout.dim[0].label")
    if feature_dim.label != FEATURE_DIM_LABEL:
        problem = f"expected {FEATURE_DIM_LABEL!r}, got {quote(feature_dim.label)}"
        raise MessageError(topic, "layout.dim[1].label", problem, key)
    rows, columns = int(rows_dim.size), int(feature_dim.size)
    if rows < 1 or columns < 1:
        raise MessageError(topic, "layout.dim", f"sizes must be positive, got {rows} x {columns}", key)
    if feature_dim.stride != columns:
        raise MessageError(topic, "layout.dim[1].stride", f"expected {columns} (= size), got {feature_dim.stride}", key)
    if rows_dim.stride != rows * columns:
        problem = f"expected {rows * columns} (= {rows} x {columns}), got {rows_dim.stride}"
        raise MessageError(topic, "layout.dim[0].stride", problem, key)
    if data_offset != 0:
        raise MessageError(topic, "layout.data_offset", f"expected 0, got {data_offset}", key)
    flat = np.asarray(data, dtype=np.float32).reshape(-1)
    if flat.size != rows * columns:
        problem = f"has {flat.size} values, layout says {rows} x {columns} = {rows * columns}"
        raise MessageError(topic, "data", problem, key)
    matrix = flat.reshape(rows, columns)
    check_feature_matrix(matrix, topic, key)
    return key, matrix


def pair(navigable: NavigableFields, key: str, features: np.ndarray) -> ActionSet:
    """The two halves of one step joined, once they agree: same key, one feature row per name."""
    if navigable.key != key:
        problem = f"key differs from /navigable's {quote(navigable.key)}"
        raise MessageError(TOPIC_OBSERVATION, "layout.dim[0].label", problem, key)
    if features.shape[0] != len(navigable.names):
        problem = f"{features.shape[0]} rows, but /navigable names {len(navigable.names)} actions (STOP + candidates)"
        raise MessageError(TOPIC_OBSERVATION, "layout.dim[0].size", problem, key)
    return navigable.actions.with_features(features)


# -- /chosen_viewpoint ------------------------------------------------------------------


@dataclass(frozen=True)
class Choice:
    """``/chosen_viewpoint`` (``diagnostic_msgs/KeyValue``): the answer to the step ``key``."""

    key: str  # "<instr_id>/<step>" of the observation answered
    viewpoint: str  # a viewpoint id of that step's /navigable, or STOP


def parse_choice(key: Any, value: Any, topic: str = TOPIC_CHOSEN_VIEWPOINT) -> Choice:
    """The key and viewpoint id (or ``STOP``) of a ``/chosen_viewpoint`` message, blanks around the id removed.

    Only the form is checked here; whether the key is awaited and the id navigable is the sim's business.
    """
    if not isinstance(key, str):
        raise MessageError(topic, "key", f"expected a string, got {type(key).__name__}")
    if len(key) > MAX_KEY_LENGTH:
        raise MessageError(topic, "key", f"{len(key)} characters, longer than any step key: {quote(key)}")
    parse_key(key, topic, "key")
    if not isinstance(value, str):
        raise MessageError(topic, "value", f"expected a string, got {type(value).__name__}", key)
    choice = value.strip()
    if not choice:
        raise MessageError(topic, "value", f"empty: expected a viewpoint id or {STOP_NAME!r}", key)
    if len(choice) > MAX_VIEWPOINT_ID_LENGTH:
        problem = f"{len(choice)} characters, longer than any viewpoint id ({MAX_VIEWPOINT_ID_LENGTH}): {quote(choice)}"
        raise MessageError(topic, "value", problem, key)
    if not choice.isprintable() or any(character.isspace() for character in choice):
        raise MessageError(topic, "value", f"expected one viewpoint id or {STOP_NAME!r}, got {quote(choice)}", key)
    return Choice(key, choice)
