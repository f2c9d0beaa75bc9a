"""The ``sim`` node: R2R-style episodes of a graph_sim world, served over ROS 2 topics.

For each selected episode the node publishes the instruction on ``/instruction``, then,
for every step, the two halves of the observation (``/navigable`` and ``/observation``,
sharing the key ``"<instr_id>/<step>"``), and waits for the agent's ``/chosen_viewpoint``
(a navigable viewpoint id or ``STOP``). When the agent stops, reaches ``max_steps``, or
stays silent for ``step_timeout`` seconds, the episode's trajectory, metrics and status go
to ``/episode_result`` and the next episode starts. Refused choices and every other event
are reported on ``/sim_status``; nothing an agent sends can crash the node.

Own versus human instructions: ``/instruction`` is shared by the sim and people
(``ros2 topic pub --once /instruction std_msgs/msg/String "data: '...'"``). The sim
remembers the texts it has published whose echo (its own subscription receives them too)
has not come back yet; a message matching one of them is its own echo, anything else is a
human's. A human instruction starts a *free* episode (id ``free_<n>``) from wherever the
agent stands, with no reference path and therefore no metrics; the sim relays its text on
``/instruction`` before the first step, so every agent gets it whatever QoS the human's
publisher offered. A dataset episode it interrupts is restarted from its start afterwards,
and publishes no result for the interrupted attempt.

View features (``feature_source``, :mod:`graph_sim.features`): empty or ``tsv`` reads a
features TSV (``features_file``, else the dataset's ``features.tsv``); ``synthetic`` the
embedded world's file; ``geometry`` (D = 18) and ``orientation`` (D = 0) are computed at
start from the connectivity graphs of the selected episodes' scans, so any R2R dataset
runs without image features. Every source is checked at start: ``feature_dim`` against
the reader's D, and every viewpoint of the selected scans must have a panorama.

Parameters are read once at start (``--ros-args --params-file config/sim.yaml``); see
:data:`PARAMETERS` and ``msg_docs/`` for the topics.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from graph_sim import dataset, formats, metrics
from graph_sim.env import BatchEnv, Observation
from graph_sim.features import COMPUTED_SOURCES, FEATURE_SOURCES, ComputedFeatures
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.world import World
from selfmon_ros import messages
from selfmon_ros.node_main import EXIT_CONFIG_ERROR, run_node  # noqa: F401  (exit status of main)
from selfmon_ros.messages import (
    EVENT_ERROR,
    EVENT_FINISHED,
    EVENT_INTERRUPTED,
    EVENT_REJECTED,
    EVENT_STARTED,
    EVENT_SUMMARY,
    EVENT_TIMEOUT,
    EVENT_WAITING,
    STATUS_ERROR,
    STATUS_MAX_STEPS,
    STATUS_STOPPED,
    STATUS_TIMEOUT,
    STOP_NAME,
    MessageError,
)
from selfmon_ros.ros_messages import array_msg, navigable_msg, qos_profile, string_msg

NODE_NAME = "sim"
FREE_EPISODE_PREFIX = "free_"
TICK_PERIOD_S = 0.05  # how often step deadlines and the start of the next episode are checked
# Bounded waits for reliable delivery: the instruction reaches the agent before its first
# observation, and the results reach their readers before the node exits.
INSTRUCTION_ACK_TIMEOUT_S = 1.0
RESULT_ACK_TIMEOUT_S = 5.0
MAX_NAMES_IN_STATUS = 12  # navigable ids listed in a rejection before "and N more"

DATA_ERRORS = (FormatError, KeyError)  # a corrupt or missing feature line met during an episode
CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, KeyError, ParameterException)


# -- parameters --------------------------------------------------------------------------


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: its default (or, for lists, its type) and what it means."""

    default: Any
    description: str


PARAMETERS: dict[str, ParameterSpec] = {
    "dataset_dir": ParameterSpec("", "dataset directory (connectivity/, R2R_<split>.json, features.tsv); "
                                     "empty = graph_sim.dataset.default_dataset_dir(), the synthetic benchmark"),
    "split": ParameterSpec("val_unseen", "split name: reads <dataset_dir>/R2R_<split>.json"),
    "connectivity_dir": ParameterSpec("", "connectivity directory (overrides <dataset_dir>/connectivity)"),
    "episodes_files": ParameterSpec(Parameter.Type.STRING_ARRAY, "R2R episode files (override split)"),
    "features_file": ParameterSpec("", "view features TSV (default: <dataset_dir>/features.tsv; files named "
                                       "by path never pick up the default dataset's features)"),
    "episodes": ParameterSpec(Parameter.Type.STRING_ARRAY, "instr_ids to run, in this order; unset or empty = all"),
    "max_episodes": ParameterSpec(0, "run at most this many of the selected episodes; 0 = all"),
    "max_steps": ParameterSpec(20, "moves per episode before it ends with status max_steps"),
    "step_timeout": ParameterSpec(5.0, "seconds an agent has to answer one step; then the episode ends "
                                       "with status timeout"),
    "start_delay": ParameterSpec(0.5, "seconds after start before the first episode"),
    "feature_source": ParameterSpec("", "where view features come from: tsv (features_file, else the dataset's "
                                        "features.tsv), synthetic (the embedded world's file), geometry (D = 18) or "
                                        "orientation (D = 0), both computed from the connectivity graphs; empty = tsv"),
    "feature_dim": ParameterSpec(0, "expected values per view D of the feature source; 0 = whatever it gives"),
    "exit_when_done": ParameterSpec(False, "exit after the last selected episode instead of staying idle"),
    "wait_for_agent": ParameterSpec(True, "start an episode only while an agent is connected (a subscriber of "
                                          "/navigable and /observation and a publisher of /chosen_viewpoint)"),
}


@dataclass(frozen=True)
class SimConfig:
    """The node's parameters, validated."""

    dataset_dir: str
    split: str
    connectivity_dir: str
    episodes_files: tuple[str, ...]
    features_file: str
    feature_source: str
    episodes: tuple[str, ...]
    max_episodes: int
    max_steps: int
    step_timeout: float
    start_delay: float
    feature_dim: int
    exit_when_done: bool
    wait_for_agent: bool

    def __post_init__(self) -> None:
        minimums = {"max_episodes": 0, "max_steps": 1, "start_delay": 0.0, "feature_dim": 0}
        for name, minimum in minimums.items():
            if getattr(self, name) < minimum:
                raise ValueError(f"parameter '{name}' must be >= {minimum}, got {getattr(self, name)}")
        if not self.step_timeout > 0.0:
            raise ValueError(f"parameter 'step_timeout' must be > 0 seconds, got {self.step_timeout}")
        if self.feature_source and self.feature_source not in FEATURE_SOURCES:
            raise ValueError(f"parameter 'feature_source' must be empty or one of {', '.join(FEATURE_SOURCES)}, "
                             f"got {self.feature_source!r}")
        if self.feature_source in COMPUTED_SOURCES and self.features_file:
            raise ValueError(f"parameter 'features_file' ({self.features_file}) is not read with feature_source "
                             f"{self.feature_source}, which is computed from the connectivity graphs; leave it empty")

    def dataset_paths(self) -> dataset.DatasetPaths:
        """The files to load, resolved by the same rules as the graph_sim command line."""
        argv: list[str] = []
        if self.dataset_dir:
            argv += ["--dataset", self.dataset_dir]
        if self.split:
            argv += ["--split", self.split]
        if self.connectivity_dir:
            argv += ["--connectivity", self.connectivity_dir]
        if self.episodes_files:
            argv += ["--episodes", *self.episodes_files]
        if self.features_file:
            argv += ["--features", self.features_file]
        if self.feature_source:
            argv += ["--feature-source", self.feature_source]
        parser = argparse.ArgumentParser(prog=NODE_NAME, add_help=False)
        dataset.add_dataset_arguments(parser, default_split=PARAMETERS["split"].default)
        return dataset.dataset_from_args(parser.parse_args(argv))


def declare_parameters(node: Node) -> SimConfig:
    """Declare every parameter (read-only: they are read once, at start) and read them."""
    values: dict[str, Any] = {}
    for name, spec in PARAMETERS.items():
        descriptor = ParameterDescriptor(description=spec.description, read_only=True)
        value = node.declare_parameter(name, spec.default, descriptor).value
        # An unset list parameter (or `[]` in a params file) reads as None: no entries.
        values[name] = tuple(value or ()) if spec.default is Parameter.Type.STRING_ARRAY else value
    return SimConfig(**values)


# -- data ----------------------------------------------------------------------------------


@dataclass
class SimData:
    """What the node serves: the world, its features and the episodes to run, all checked."""

    world: World
    features: formats.FeatureStore | ComputedFeatures
    feature_source: str
    episodes: list[InstructionEpisode]
    episode_files: str  # for messages


def load_sim_data(config: SimConfig) -> SimData:
    """Load and check everything at start, so a bad file fails here and not mid-run."""
    paths = config.dataset_paths()
    paths.check()
    episode_files = ", ".join(str(p) for p in paths.episodes)
    episodes = formats.expand_instructions(paths.load_episodes())
    selected = _select_episodes(episodes, config, episode_files)
    world = paths.load_world(selected)
    source = _feature_source(paths)
    store = paths.open_features(selected)  # computed sources: the panoramas of the selected scans only
    try:
        _check_selection(world, store, selected, config, episode_files, paths.connectivity)
    except BaseException:
        store.close()
        raise
    return SimData(world, store, source, selected, episode_files)


def _feature_source(paths: dataset.DatasetPaths) -> str:
    """The source that will be read; no features file at all is reported in the node's own terms."""
    try:
        return paths.feature_spec().source
    except FileNotFoundError:
        if paths.features is not None:
            raise
        raise FileNotFoundError(
            f"no view features: parameter 'features_file' is empty and the dataset has no {dataset.FEATURES_FILE}; "
            f"name a TSV, or set parameter 'feature_source' to geometry or orientation (computed from the "
            f"connectivity graphs, no images needed)"
        ) from None


def _select_episodes(episodes: list[InstructionEpisode], config: SimConfig, files: str) -> list[InstructionEpisode]:
    by_id = {e.instr_id: e for e in episodes}
    if config.episodes:
        repeated = sorted(i for i, count in Counter(config.episodes).items() if count > 1)
        if repeated:
            raise ValueError(f"parameter 'episodes': instr_ids listed more than once: {repeated}")
        unknown = [i for i in config.episodes if i not in by_id]
        if unknown:
            raise ValueError(f"parameter 'episodes': instr_ids not in {files}: {unknown}")
        episodes = [by_id[i] for i in config.episodes]
    if config.max_episodes:
        episodes = episodes[: config.max_episodes]
    if not episodes:
        raise ValueError(f"no episodes to run: {files} holds none (or the selection is empty)")
    return episodes


def _check_selection(
    world: World, store: formats.FeatureStore | ComputedFeatures, episodes: Sequence[InstructionEpisode], config: SimConfig, files: str,
    connectivity_dir: Path,
) -> None:
    if config.feature_dim and store.dim != config.feature_dim:
        raise FormatError(
            store.path, None, "features",
            f"D = {store.dim} values per view, but parameter 'feature_dim' is {config.feature_dim}",
        )
    for ep in episodes:
        scan = world[ep.scan]
        for role, viewpoint in (("start", ep.path[0]), ("goal", ep.path[-1])):
            if not scan.has(viewpoint):
                raise FormatError(files, ep.instr_id, "path", f"{role} {viewpoint!r} is not a viewpoint of scan {ep.scan!r}")
        if scan.distance(ep.path[0], ep.path[-1]) == float("inf"):
            raise FormatError(files, ep.instr_id, "path", f"goal {ep.path[-1]!r} is unreachable from {ep.path[0]!r}")
    for name in sorted({e.scan for e in episodes}):
        scan = world[name]
        if STOP_NAME in scan:
            raise FormatError(formats.connectivity_path(connectivity_dir, name), STOP_NAME, "image_id",
                              f"a viewpoint named {STOP_NAME!r} clashes with the STOP action")
        missing = [vp for vp in scan.viewpoints if (name, vp) not in store]
        if missing:
            raise FormatError(store.path, None, "viewpointId",
                              f"no features for {len(missing)} viewpoints of scan {name!r}, e.g. {missing[:3]}")


# -- the node ----------------------------------------------------------------------------


@dataclass
class _Running:
    """The episode in progress and the step that awaits the agent's choice."""

    episode: InstructionEpisode
    free: bool
    key: str = ""
    names: tuple[str, ...] = ()
    offered_at: dict[str, int] = field(default_factory=dict)  # viewpoint -> last step it was navigable
    deadline: float = 0.0


@dataclass(frozen=True)
class _Pose:
    scan: str
    viewpoint: str
    heading: float


class SimNode(Node):
    """Serves episodes to one agent at a time over the topics of :mod:`selfmon_ros.messages`."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            self.config = declare_parameters(self)
            self.data = load_sim_data(self.config)
        except BaseException:
            self.destroy_node()
            raise
        self.env = BatchEnv(self.data.world, self.data.features.get, max_steps=self.config.max_steps)
        self.done: Future = Future()  # completed only with exit_when_done, after the last episode

        self._instruction_pub = self.create_publisher(String, messages.TOPIC_INSTRUCTION,
                                                      qos_profile(messages.TOPIC_INSTRUCTION))
        self._navigable_pub = self.create_publisher(JointState, messages.TOPIC_NAVIGABLE,
                                                    qos_profile(messages.TOPIC_NAVIGABLE))
        self._observation_pub = self.create_publisher(Float32MultiArray, messages.TOPIC_OBSERVATION,
                                                      qos_profile(messages.TOPIC_OBSERVATION))
        self._result_pub = self.create_publisher(String, messages.TOPIC_EPISODE_RESULT,
                                                 qos_profile(messages.TOPIC_EPISODE_RESULT))
        self._status_pub = self.create_publisher(String, messages.TOPIC_SIM_STATUS,
                                                 qos_profile(messages.TOPIC_SIM_STATUS))
        self._choice_sub = self.create_subscription(String, messages.TOPIC_CHOSEN_VIEWPOINT, self._on_choice,
                                                    qos_profile(messages.TOPIC_CHOSEN_VIEWPOINT))
        self._instruction_sub = self.create_subscription(
            String, messages.TOPIC_INSTRUCTION, self._on_instruction, qos_profile(messages.INSTRUCTION_LISTENER_QOS)
        )

        self._queue: deque[InstructionEpisode] = deque(self.data.episodes)
        self._dataset_ids = {e.instr_id for e in self.data.episodes}
        self._current: _Running | None = None
        self._pending_human: str | None = None
        self._own_echoes: Counter[str] = Counter()
        self._free_count = 0
        first = self.data.episodes[0]
        self._pose = _Pose(first.scan, first.path[0], float(first.heading))
        self._results: list[tuple[str, metrics.EpisodeMetrics]] = []  # (status, metrics) of dataset episodes
        self._summarised = False
        self._waiting_reported = False
        self._start_after = time.monotonic() + self.config.start_delay
        self._tick_timer = self.create_timer(TICK_PERIOD_S, self._tick)
        origin = "computed from the graphs" if self.data.feature_source in COMPUTED_SOURCES \
            else f"from {self.data.features.path}"
        self.get_logger().info(
            f"serving {len(self.data.episodes)} episodes of {self.data.episode_files} "
            f"({len(self.data.world)} scans, {self.data.feature_source} features D = {self.data.features.dim} "
            f"{origin}); "
            f"max_steps {self.config.max_steps}, step_timeout {self.config.step_timeout:g} s"
        )

    def destroy_node(self) -> None:
        data = getattr(self, "data", None)
        if data is not None:
            data.features.close()
        super().destroy_node()

    # -- scheduling -----------------------------------------------------------------------

    def _tick(self) -> None:
        """Time out a silent agent, or start the next episode when one is due."""
        now = time.monotonic()
        if self._current is not None:
            if now >= self._current.deadline:
                key = self._current.key
                reason = f"no valid {messages.TOPIC_CHOSEN_VIEWPOINT} within step_timeout = {self.config.step_timeout:g} s"
                self._status(EVENT_TIMEOUT, key, reason, warn=True)
                self._finish(STATUS_TIMEOUT)
            return
        if (self._pending_human is None and not self._queue) or now < self._start_after:
            return
        if self.config.wait_for_agent and not self._agent_connected():
            if not self._waiting_reported:
                self._status(EVENT_WAITING, "agent", f"no agent connected (needs a subscriber of {messages.TOPIC_NAVIGABLE} "
                             f"and {messages.TOPIC_OBSERVATION} and a publisher of {messages.TOPIC_CHOSEN_VIEWPOINT})")
                self._waiting_reported = True
            return
        self._waiting_reported = False
        if self._pending_human is not None:
            text, self._pending_human = self._pending_human, None
            self._begin(self._free_episode(text), free=True)
        else:
            self._begin(self._queue.popleft(), free=False)

    def _agent_connected(self) -> bool:
        return (
            self._navigable_pub.get_subscription_count() > 0
            and self._observation_pub.get_subscription_count() > 0
            and self._choice_sub.get_publisher_count() > 0
        )

    def _free_episode(self, text: str) -> InstructionEpisode:
        """A reference-free episode at the agent's pose; its 'path' is the start alone."""
        self._free_count += 1
        while f"{FREE_EPISODE_PREFIX}{self._free_count}" in self._dataset_ids:
            self._free_count += 1
        pose = self._pose
        return InstructionEpisode(
            instr_id=f"{FREE_EPISODE_PREFIX}{self._free_count}", path_id=-1, scan=pose.scan,
            path=(pose.viewpoint,), heading=pose.heading, distance=0.0, instruction=text,
        )

    # -- episodes -------------------------------------------------------------------------

    def _begin(self, episode: InstructionEpisode, free: bool) -> None:
        self._current = _Running(episode, free)
        # A human's instruction is relayed too: an agent whose transient-local reader does not
        # match a plain (volatile) `ros2 topic pub` still gets it, and so does a late agent.
        self._own_echoes[episode.instruction] += 1
        self._instruction_pub.publish(string_msg(episode.instruction))
        self._instruction_pub.wait_for_all_acked(Duration(seconds=INSTRUCTION_ACK_TIMEOUT_S))
        try:
            observation = self.env.reset([episode])[0]
        except DATA_ERRORS as error:
            self._fail(str(error))
            return
        kind = "free episode" if free else "episode"
        self._status(EVENT_STARTED, episode.instr_id,
                     f"{kind} in scan {episode.scan} at {episode.path[0]}: {episode.instruction!r}")
        self._publish_step(observation)

    def _publish_step(self, observation: Observation) -> None:
        """Both halves of one step's observation, then start the step's clock."""
        running = self._current
        assert running is not None
        key = messages.make_key(observation.instr_id, observation.step)
        try:
            navigable = messages.navigable_fields(key, observation.candidates)
            features = messages.flatten_features(key, observation.features)
        except MessageError as error:
            self._fail(str(error))
            return
        for viewpoint in navigable.viewpoints:
            running.offered_at[viewpoint] = observation.step
        running.key, running.names = key, navigable.names
        self._navigable_pub.publish(navigable_msg(navigable, self.get_clock().now().to_msg()))
        self._observation_pub.publish(array_msg(features))
        running.deadline = time.monotonic() + self.config.step_timeout

    def _on_choice(self, message: String) -> None:
        running = self._current
        if running is None or not running.key:
            shown = message.data[: messages.MAX_VIEWPOINT_ID_LENGTH]
            self._reject("idle", f"{messages.TOPIC_CHOSEN_VIEWPOINT} {shown!r} is stale: no step awaits a choice")
            return
        try:
            choice = messages.parse_choice(message.data)
        except MessageError as error:
            self._reject(running.key, str(error))
            return
        try:
            if choice == STOP_NAME:
                self.env.stop(0)
                self._finish(STATUS_STOPPED)
            elif choice in running.names:
                observation = self.env.move_to(0, choice)
                if observation.done:
                    self._finish(STATUS_MAX_STEPS)
                else:
                    self._publish_step(observation)
            else:
                self._reject(running.key, self._refusal(running, choice))
        except DATA_ERRORS as error:
            self._fail(str(error))

    def _refusal(self, running: _Running, choice: str) -> str:
        """Why ``choice`` (well formed, neither STOP nor navigable now) is refused."""
        here = self.env.trajectories()[running.episode.instr_id][-1][0]
        scan = self.data.world[running.episode.scan]
        shown = ", ".join(running.names[:MAX_NAMES_IN_STATUS])
        hidden = len(running.names) - MAX_NAMES_IN_STATUS
        navigable = f"navigable: {shown}" + (f" and {hidden} more" if hidden > 0 else "")
        subject = f"{messages.TOPIC_CHOSEN_VIEWPOINT} {choice!r}"
        step = running.key.rpartition(messages.KEY_SEPARATOR)[2]
        if choice == here:
            return f"{subject} is where the agent stands at step {step}: not a move ({navigable})"
        if choice in running.offered_at:
            return (f"{subject} is stale: it was navigable at step {running.offered_at[choice]}, "
                    f"not from {here!r} at step {step} ({navigable})")
        if scan.has(choice):
            return f"{subject} is not navigable from {here!r} ({navigable})"
        if choice in scan.excluded:
            return f"{subject} is an excluded (not navigable) viewpoint of scan {scan.name!r} ({navigable})"
        return f"{subject} is unknown: not a viewpoint of scan {scan.name!r} ({navigable})"

    def _fail(self, reason: str) -> None:
        self._status(EVENT_ERROR, self._current.episode.instr_id if self._current else "-", reason, warn=True)
        self._finish(STATUS_ERROR)

    def _finish(self, status: str) -> None:
        """Publish the result of the running episode and free the slot for the next one."""
        running = self._current
        assert running is not None
        episode = running.episode
        start = [(episode.path[0], float(episode.heading), 0.0)]  # if the reset itself failed
        trajectory = self.env.trajectories().get(episode.instr_id, start)
        scores = None if running.free else self._score(episode, trajectory, status)
        self._result_pub.publish(string_msg(messages.episode_result_json(
            episode.instr_id, episode.scan, trajectory, status, None if scores is None else scores.as_dict()
        )))
        summary = "" if scores is None else f", SR {scores.success:d}, NE {scores.nav_error:.2f} m, SPL {scores.spl:.3f}"
        self._status(EVENT_FINISHED, episode.instr_id, f"{status} after {len(trajectory) - 1} moves{summary}")
        self._pose = _Pose(episode.scan, trajectory[-1][0], float(trajectory[-1][1]))
        self._current = None
        if scores is not None:
            self._results.append((status, scores))
            if not self._queue:
                self._summarise()

    def _score(self, episode: InstructionEpisode, trajectory: Sequence[tuple[str, float, float]],
               status: str) -> metrics.EpisodeMetrics:
        """graph_sim's metrics of the trajectory; an episode the agent did not end is a failure."""
        scores = metrics.episode_metrics(
            [step[0] for step in trajectory], episode.path, self.data.world.distance_fn(episode.scan)
        )
        if status in (STATUS_TIMEOUT, STATUS_ERROR):
            scores = dataclasses.replace(scores, success=False, spl=0.0, sdtw=0.0)
        return scores

    def _summarise(self) -> None:
        if self._summarised:
            return
        self._summarised = True
        aggregate = metrics.aggregate([scores for _, scores in self._results])
        statuses = Counter(status for status, _ in self._results)
        table = metrics.format_table({NODE_NAME: aggregate}, columns=metrics.DEFAULT_TABLE_COLUMNS + ("episodes",))
        self.get_logger().info(f"all {len(self._results)} episodes done ({dict(statuses)}):\n{table}")
        self._status(EVENT_SUMMARY, "all", f"{len(self._results)} episodes ({dict(statuses)}): "
                     + ", ".join(f"{name} {aggregate[name]:.3f}" for name in ("success", "spl", "nav_error", "ndtw")))
        if self.config.exit_when_done:
            self._result_pub.wait_for_all_acked(Duration(seconds=RESULT_ACK_TIMEOUT_S))
            self.done.set_result(True)

    # -- human instructions ---------------------------------------------------------------

    def _on_instruction(self, message: String) -> None:
        text = message.data
        if self._own_echoes[text] > 0:
            self._own_echoes[text] -= 1
            if not self._own_echoes[text]:
                del self._own_echoes[text]
            return
        if not text.strip():
            self._reject("instruction", f"empty {messages.TOPIC_INSTRUCTION} ignored")
            return
        running = self._current
        if running is not None:
            trajectory = self.env.trajectories()[running.episode.instr_id]
            self._pose = _Pose(running.episode.scan, trajectory[-1][0], float(trajectory[-1][1]))
            then = "it restarts after the free episode" if not running.free else "it publishes no result"
            self._status(EVENT_INTERRUPTED, running.episode.instr_id,
                         f"a human {messages.TOPIC_INSTRUCTION} replaces it ({then})")
            if not running.free:
                self._queue.appendleft(running.episode)
            self._current = None
        elif self._pending_human is not None:
            self._status(EVENT_INTERRUPTED, "instruction", f"{self._pending_human!r} replaced before it started")
        self._pending_human = text

    # -- reporting ------------------------------------------------------------------------

    def _reject(self, subject: str, reason: str) -> None:
        self._status(EVENT_REJECTED, subject, reason, warn=True)

    def _status(self, event: str, subject: str, reason: str, warn: bool = False) -> None:
        line = messages.status_line(event, subject, reason)
        # rclpy fixes a logging call site's severity at its first call, hence two call sites.
        if warn:
            self.get_logger().warning(line)
        else:
            self.get_logger().info(line)
        self._status_pub.publish(string_msg(line))


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run selfmon_ros sim [--ros-args --params-file config/sim.yaml]``."""
    return run_node(NODE_NAME, SimNode, lambda node: rclpy.spin_until_future_complete(node, node.done), CONFIG_ERRORS, args)


if __name__ == "__main__":
    sys.exit(main())
