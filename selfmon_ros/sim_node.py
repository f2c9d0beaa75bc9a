"""The ``sim`` node: R2R-style episodes of a graph_sim world, served over ROS 2 topics.

Each episode is announced on ``/episode_instruction``; each step publishes ``/navigable``
and ``/observation`` under the key ``<instr_id>/<step>``, and only a ``/chosen_viewpoint``
with that key moves the agent. A person's ``/instruction`` starts a free episode where the
agent stands. Nothing an agent sends, and no episode's data, stops the node: refusals and
errors go to ``/sim_status``. Topics: msg_docs/; parameters: :data:`PARAMETERS`.
"""

from __future__ import annotations

import itertools
import math
import os
import socket
import sys
import time
import uuid
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_sim import dataset, formats, metrics
from graph_sim.env import BatchEnv, Observation
from graph_sim.features import COMPUTED_SOURCES, FEATURE_SOURCES, ComputedFeatures, FeatureStore
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.world import World, heading_between, wrap_angle
from selfmon_ros import markers, messages
from selfmon_ros.diagnostics import REPORT_PERIOD_S, NodeStats, diagnostic_msg
from selfmon_ros.messages import STOP_NAME, Limits, MessageError, check_minimums, quote
from selfmon_ros.node_main import ParameterSpec, declare_parameters, minimums, publisher, run_node, subscriber
from selfmon_ros.ros_messages import array_msg, choice_from_msg, key_value_msg, navigable_msg, qos_profile, string_msg

NODE_NAME = "sim"
FREE_EPISODE_PREFIX = "free_"
TICK_PERIOD_S = 0.05  # how often step deadlines are checked (and a start that waits for an agent)
IDENTITY_PERIOD_S = 2.0  # how often a sim repeats its /sim_identity
# Bounded waits for reliable delivery: the announcement reaches the agent before its first
# observation, and the results reach their readers before the node exits.
INSTRUCTION_ACK_TIMEOUT_S = 1.0
RESULT_ACK_TIMEOUT_S = 5.0
MAX_NAMES_IN_STATUS = 12  # navigable ids listed in a rejection before "and N more"
JUMP, DRIVE = "jump", "drive"
MOTIONS = (JUMP, DRIVE)
ODOM_RATE_HZ = 20.0
HEADING_TOLERANCE_RAD = 1e-9  # turned far enough to drive: the base aims exactly, then moves

CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, KeyError, ParameterException)


# -- parameters --------------------------------------------------------------------------


PARAMETERS: dict[str, ParameterSpec] = {
    "dataset_dir": ParameterSpec(
        "",
        "dataset directory (connectivity/, R2R_<split>.json, features.tsv); "
        "empty = graph_sim.dataset.default_dataset_dir(), the synthetic benchmark",
    ),
    "split": ParameterSpec("val_unseen", "split name: reads <dataset_dir>/R2R_<split>.json"),
    "connectivity_dir": ParameterSpec("", "connectivity directory (overrides <dataset_dir>/connectivity)"),
    "episodes_files": ParameterSpec(Parameter.Type.STRING_ARRAY, "R2R episode files (override split)"),
    "features_file": ParameterSpec(
        "",
        "view features TSV (default: <dataset_dir>/features.tsv; files named "
        "by path never pick up the default dataset's features)",
    ),
    "episodes": ParameterSpec(Parameter.Type.STRING_ARRAY, "instr_ids to run, in this order; unset or empty = all"),
    "max_episodes": ParameterSpec(0, "run at most this many of the selected episodes; 0 = all", minimum=0),
    "max_steps": ParameterSpec(20, "moves per episode before it ends with status max_steps", minimum=1),
    "step_timeout": ParameterSpec(
        5.0, "seconds (> 0) an agent has to answer one step; then the episode ends with status timeout", minimum=0.0
    ),
    "start_delay": ParameterSpec(0.5, "seconds after start before the first episode", minimum=0.0),
    "feature_source": ParameterSpec(
        "",
        "where view features come from: tsv (features_file, else the dataset's "
        "features.tsv), synthetic (the embedded world's file), geometry (D = 18) or "
        "orientation (D = 0), both computed from the connectivity graphs; empty = tsv",
    ),
    "feature_dim": ParameterSpec(
        0, "expected values per view D of the feature source; 0 = whatever it gives", minimum=0
    ),
    "exit_when_done": ParameterSpec(False, "exit after the last selected episode instead of staying idle"),
    "wait_for_agent": ParameterSpec(
        True,
        "start an episode only while an agent is connected (a subscriber of "
        "/navigable and /observation and a publisher of /chosen_viewpoint)",
    ),
    "max_instruction_characters": ParameterSpec(
        Limits.max_instruction_characters, "a longer /instruction is refused before any work", minimum=1
    ),
    "feature_check_limit": ParameterSpec(
        20000,
        "the feature lines of the selected scans are decoded and checked at start when there are at most this many "
        "panoramas; past it (a multi-GB TSV) a bad line fails only the episode that meets it",
        minimum=0,
    ),
    "motion": ParameterSpec(
        JUMP,
        "jump (a chosen viewpoint is reached at once) | drive (a simulated base turns, then drives to it at "
        "angular_speed and linear_speed, publishing /odom at 20 Hz; the next step follows on arrival)",
    ),
    "linear_speed": ParameterSpec(0.5, "drive: metres per second of the simulated base", minimum=0.001),
    "angular_speed": ParameterSpec(1.0, "drive: radians per second the simulated base turns in place", minimum=0.001),
    "arrival_tolerance": ParameterSpec(0.05, "drive: metres from the goal that count as arrived", minimum=0.0),
    "concurrent_episodes": ParameterSpec(
        1,
        f"dataset episodes served at once (1..{messages.MAX_CONCURRENT_EPISODES}), each under its own keys, for an "
        "agent that answers several (the agent node does); motion drive and a person's /instruction run one",
        minimum=1,
    ),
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
    max_instruction_characters: int
    feature_check_limit: int
    motion: str = JUMP
    linear_speed: float = 0.5
    angular_speed: float = 1.0
    arrival_tolerance: float = 0.05
    concurrent_episodes: int = 1

    def __post_init__(self) -> None:
        check_minimums(self, **minimums(PARAMETERS))
        if self.concurrent_episodes > messages.MAX_CONCURRENT_EPISODES:
            raise ValueError(
                f"parameter 'concurrent_episodes' must be at most {messages.MAX_CONCURRENT_EPISODES} (the depth of "
                f"the step topics' history), got {self.concurrent_episodes}"
            )
        if self.motion == DRIVE and self.concurrent_episodes != 1:
            raise ValueError(
                f"parameter 'concurrent_episodes' must be 1 with motion {DRIVE} (one base drives one episode), "
                f"got {self.concurrent_episodes}"
            )
        if self.motion not in MOTIONS:
            raise ValueError(f"parameter 'motion' must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if not self.step_timeout > 0.0:
            raise ValueError(f"parameter 'step_timeout' must be > 0 seconds, got {self.step_timeout}")
        if self.feature_source and self.feature_source not in FEATURE_SOURCES:
            raise ValueError(
                f"parameter 'feature_source' must be empty or one of {', '.join(FEATURE_SOURCES)}, "
                f"got {self.feature_source!r}"
            )
        if self.feature_source in COMPUTED_SOURCES and self.features_file:
            raise ValueError(
                f"parameter 'features_file' ({self.features_file}) is not read with feature_source "
                f"{self.feature_source}, which is computed from the connectivity graphs; leave it empty"
            )

    def dataset_paths(self) -> dataset.DatasetPaths:
        """The files to load, resolved by the same rules as every command."""
        return dataset.resolve_dataset(
            dataset=self.dataset_dir,
            splits=[self.split or PARAMETERS["split"].default],
            connectivity=self.connectivity_dir,
            episodes=self.episodes_files,
            features=self.features_file,
            feature_source=self.feature_source,
        )


# -- data ----------------------------------------------------------------------------------


@dataclass
class SimData:
    """What the node serves: the world, its features and the episodes to run, all checked."""

    world: World
    features: FeatureStore | ComputedFeatures
    feature_source: str
    episodes: list[InstructionEpisode]
    episode_files: str  # for messages


def load_sim_data(config: SimConfig) -> SimData:
    """Load and check everything at start, so a bad file fails here and not mid-run."""
    paths = config.dataset_paths()
    paths.check()
    episode_files = ", ".join(str(p) for p in paths.episodes)
    episodes = formats.expand_instructions(paths.load_episodes())
    selected = dataset.select_episodes(
        episodes, config.episodes, config.max_episodes, episode_files, option="parameter 'episodes'"
    )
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


def _check_selection(
    world: World,
    store: FeatureStore | ComputedFeatures,
    episodes: Sequence[InstructionEpisode],
    config: SimConfig,
    files: str,
    connectivity_dir: Path,
) -> None:
    if config.feature_dim and store.dim != config.feature_dim:
        problem = f"D = {store.dim} values per view, but parameter 'feature_dim' is {config.feature_dim}"
        raise FormatError(store.path, None, "features", problem)
    dataset.check_reference_paths(world, episodes, files)  # start, every hop, goal, reachability
    panoramas: list[tuple[str, str]] = []
    for name in sorted({e.scan for e in episodes}):
        scan = world[name]
        if STOP_NAME in scan:
            problem = f"a viewpoint named {STOP_NAME!r} clashes with the STOP action"
            raise FormatError(formats.connectivity_path(connectivity_dir, name), STOP_NAME, "image_id", problem)
        missing = [vp for vp in scan.viewpoints if (name, vp) not in store]
        if missing:
            problem = f"no features for {len(missing)} viewpoints of scan {name!r}, e.g. {missing[:3]}"
            raise FormatError(store.path, None, "viewpointId", problem)
        panoramas += [(name, vp) for vp in scan.viewpoints]
    if len(panoramas) <= config.feature_check_limit:
        store.check_lines(panoramas)


# -- the node ----------------------------------------------------------------------------


@dataclass
class _Running:
    """An episode in progress (it has an environment of its own) and the step that awaits a choice."""

    episode: InstructionEpisode
    free: bool
    env: BatchEnv
    key: str = ""
    names: tuple[str, ...] = ()
    offered_at: dict[str, int] = field(default_factory=dict)  # viewpoint -> last step it was navigable
    deadline: float = math.inf  # no step clock until its first step is out
    published_at: float = 0.0  # when the awaited step went out

    @property
    def instr_id(self) -> str:
        return self.episode.instr_id


@dataclass
class _Motion:
    """The simulated base driving to a chosen viewpoint (drive mode)."""

    running: _Running
    viewpoint: str
    position: np.ndarray
    heading: float
    goal: np.ndarray
    goal_heading: float


@dataclass(frozen=True)
class _Pose:
    scan: str
    viewpoint: str
    heading: float


def _error_reason(error: BaseException) -> str:
    return f"{type(error).__name__}: {quote(str(error), 400)}"


class SimNode(Node):
    """Serves episodes, ``concurrent_episodes`` at a time, over the topics of :mod:`selfmon_ros.messages`."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            self.config = SimConfig(**declare_parameters(self, PARAMETERS))
            self.data = load_sim_data(self.config)
        except BaseException:
            self.destroy_node()
            raise
        self._spare_envs: list[BatchEnv] = []  # environments of finished episodes, reused
        self.done: Future = Future()  # completed only with exit_when_done, after the last episode
        host, pid = socket.gethostname(), os.getpid()
        self.identity = f"{host}:{pid}:{uuid.uuid4().hex[:8]}"

        # Its history holds every running episode's announcement: a late agent gets them all.
        announce_qos = replace(
            messages.TOPIC_QOS[messages.TOPIC_EPISODE_INSTRUCTION], depth=self.config.concurrent_episodes
        )
        self._announce_pub = self.create_publisher(
            KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, qos_profile(announce_qos)
        )
        self._navigable_pub = publisher(self, JointState, messages.TOPIC_NAVIGABLE)
        self._observation_pub = publisher(self, Float32MultiArray, messages.TOPIC_OBSERVATION)
        self._result_pub = publisher(self, String, messages.TOPIC_EPISODE_RESULT)
        self._status_pub = publisher(self, String, messages.TOPIC_SIM_STATUS)
        self._identity_pub = publisher(self, String, messages.TOPIC_SIM_IDENTITY)
        self._house_pub = publisher(self, MarkerArray, messages.TOPIC_HOUSE_MARKERS)
        self._pose_pub = publisher(self, PoseStamped, messages.TOPIC_AGENT_POSE)
        self._path_pub = publisher(self, PathMsg, messages.TOPIC_AGENT_PATH)
        self._house_drawn: str | None = None  # the scan /house_markers shows
        self._motion: _Motion | None = None  # drive mode: the base on its way to the chosen viewpoint
        self._odom_pub = publisher(self, Odometry, messages.TOPIC_ODOM)
        if self.config.motion == DRIVE:
            self.create_timer(1.0 / ODOM_RATE_HZ, self._guarded(self._drive))
        self._diagnostics_pub = publisher(self, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
        self.stats = NodeStats("episodes_done", "steps_answered", "messages_rejected")
        self.create_service(Trigger, "~/cancel", self._guarded_service(self._on_cancel))
        self._choice_sub = subscriber(self, KeyValue, messages.TOPIC_CHOSEN_VIEWPOINT, self._guarded(self._on_choice))
        subscriber(self, String, messages.TOPIC_INSTRUCTION, self._guarded(self._on_instruction))
        subscriber(self, String, messages.TOPIC_SIM_IDENTITY, self._guarded(self._on_identity))

        self._queue: deque[InstructionEpisode] = deque(self.data.episodes)
        self._dataset_ids = {e.instr_id for e in self.data.episodes}
        self._running: dict[str, _Running] = {}  # by instr_id, in the order they started
        self._handling: _Running | None = None  # the episode a callback works on: an error there ends it
        self._pending_human: str | None = None
        self._free_count = 0
        self._others: set[str] = set()  # identities of other sims heard on this domain
        first = self.data.episodes[0]
        self._pose = _Pose(first.scan, first.path[0], float(first.heading))
        self._results: list[tuple[str, metrics.EpisodeMetrics | None]] = []  # (status, metrics) of dataset episodes
        self._summarised = False
        self._waiting_reported = False
        self._start_after = time.monotonic() + self.config.start_delay
        self._tick_timer = self.create_timer(TICK_PERIOD_S, self._guarded(self._tick))
        # Triggered when an episode ends or a person's instruction comes in: the next episode starts
        # on the next spin instead of at the next tick (which cost a run half a tick per episode).
        self._start_soon = self.create_guard_condition(self._guarded(self._tick))
        data = self.data
        self._identity_text = messages.identity_json(self.identity, host, pid, data.episode_files)
        self._identity_timer = self.create_timer(IDENTITY_PERIOD_S, self._guarded(self._announce_identity))
        self._diagnostics_timer = self.create_timer(REPORT_PERIOD_S, self._guarded(self._report))
        self._announce_identity()
        origin = "computed from the graphs" if data.feature_source in COMPUTED_SOURCES else f"from {data.features.path}"
        self.get_logger().info(
            f"sim {self.identity} serving {len(data.episodes)} episodes of {data.episode_files} ({len(data.world)} "
            f"scans, {data.feature_source} features D = {data.features.dim} {origin}); "
            f"max_steps {self.config.max_steps}, step_timeout {self.config.step_timeout:g} s, "
            f"{self.config.concurrent_episodes} episode(s) at a time"
        )

    def destroy_node(self) -> None:
        data = getattr(self, "data", None)
        if data is not None:
            data.features.close()
        super().destroy_node()

    def _guarded(self, callback: Any) -> Any:
        """``callback`` that turns any exception into an ``error`` of the episode it handled: the node goes on."""

        def guarded(*args: Any) -> None:
            self._handling = None
            try:
                callback(*args)
            except Exception as error:  # noqa: BLE001  (one episode's data must never stop the node)
                running = self._handling
                if running is not None and self._running.get(running.instr_id) is running:
                    self._fail(running, _error_reason(error))
                else:
                    self._status(messages.EVENT_ERROR, "-", _error_reason(error), warn=True)
            finally:
                self._handling = None

        return guarded

    def _guarded_service(self, callback: Any) -> Any:
        """A service callback that answers failure, with the reason, instead of raising."""

        def guarded(request: Any, response: Any) -> Any:
            try:
                return callback(request, response)
            except Exception as error:  # noqa: BLE001  (a service call must never stop the node)
                response.success, response.message = False, _error_reason(error)
                return response

        return guarded

    def _on_cancel(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """``~/cancel``: end the running episodes now, with status ``cancelled`` (scored as failed)."""
        if not self._running:
            response.success, response.message = False, "no episode is running"
            return response
        done = []
        for running in list(self._running.values()):
            self._status(messages.EVENT_CANCELLED, running.instr_id, f"by ~/cancel at step {running.key}")
            done.append(f"cancelled episode {running.instr_id} at {running.key}")
            self._finish(running, messages.STATUS_CANCELLED)
        response.success, response.message = True, "; ".join(done)
        return response

    def _report(self) -> None:
        """``/diagnostics``: latency from a step's publication to its accepted answer, counts, the episodes."""
        ids = list(self._running)
        summary = (
            "idle" if not ids else f"running episode {ids[0]}" if len(ids) == 1 else f"running {len(ids)} episodes"
        )
        extra = {"episodes_left": str(len(self._queue)), "episode_files": self.data.episode_files}
        if len(ids) > 1:
            extra["running"] = ", ".join(ids)
        self._diagnostics_pub.publish(
            diagnostic_msg(NODE_NAME, self.stats, summary, extra, self.get_clock().now().to_msg())
        )

    # -- scheduling -----------------------------------------------------------------------

    def _announce_identity(self) -> None:
        """Transient-local reaches a sim that starts later; repeating it does not depend on that alone."""
        self._identity_pub.publish(string_msg(self._identity_text))

    def _tick(self) -> None:
        """Time out silent steps, then start as many due episodes as there are free slots."""
        now = time.monotonic()
        for running in list(self._running.values()):
            if now >= running.deadline:
                self._handling = running
                timeout = self.config.step_timeout
                reason = f"no valid {messages.TOPIC_CHOSEN_VIEWPOINT} within step_timeout = {timeout:g} s"
                self._status(messages.EVENT_TIMEOUT, running.key, reason, warn=True)
                self._finish(running, messages.STATUS_TIMEOUT)
        self._handling = None
        if any(running.free for running in self._running.values()):
            return  # a person's episode runs alone
        slots = self.config.concurrent_episodes - len(self._running)
        queued: list[InstructionEpisode] = []
        if self._pending_human is None:
            busy = set(self._running)
            for episode in itertools.islice(self._queue, max(slots, 0)):
                if episode.instr_id in busy:
                    break  # an episode queued twice waits for its first run to end
                busy.add(episode.instr_id)
                queued.append(episode)
            if not queued:
                return
        elif self._running:
            return
        if now < self._start_after:
            return
        if self.config.wait_for_agent and not self._agent_connected():
            if not self._waiting_reported:
                self._status(
                    messages.EVENT_WAITING,
                    "agent",
                    f"no agent connected (needs a subscriber of {messages.TOPIC_NAVIGABLE} "
                    f"and {messages.TOPIC_OBSERVATION} and a publisher of {messages.TOPIC_CHOSEN_VIEWPOINT})",
                )
                self._waiting_reported = True
            return
        self._waiting_reported = False
        if self._pending_human is not None:
            text, self._pending_human = self._pending_human, None
            self._begin([self._free_episode(text)], free=True)
        else:
            self._begin([self._queue.popleft() for _ in queued], free=False)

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
            instr_id=f"{FREE_EPISODE_PREFIX}{self._free_count}",
            path_id=-1,
            scan=pose.scan,
            path=(pose.viewpoint,),
            heading=pose.heading,
            distance=0.0,
            instruction=text,
        )

    # -- episodes -------------------------------------------------------------------------

    def _begin(self, episodes: Sequence[InstructionEpisode], free: bool) -> None:
        """Announce ``episodes``, then publish the first step of each."""
        started = []
        for episode in episodes:
            env = self._spare_envs.pop() if self._spare_envs else self._new_env()
            running = _Running(episode, free, env)
            self._running[episode.instr_id] = running
            started.append(running)
            self._announce_pub.publish(key_value_msg(episode.instr_id, episode.instruction))
        # The announcements are acknowledged (or 1 s passes) before a step 0 goes out, so an
        # agent knows the episode of its first key; a late agent gets them transient-local.
        self._announce_pub.wait_for_all_acked(Duration(seconds=INSTRUCTION_ACK_TIMEOUT_S))
        kind = "free episode" if free else "episode"
        for running in started:
            episode = running.episode
            try:
                observation = running.env.reset([episode])[0]
                reason = f"{kind} in scan {episode.scan} at {episode.path[0]}: {quote(episode.instruction)}"
                self._status(messages.EVENT_STARTED, episode.instr_id, reason)
                self._publish_step(running, observation)
            except Exception as error:  # noqa: BLE001  (the others start all the same)
                self._fail(running, _error_reason(error))

    def _new_env(self) -> BatchEnv:
        return BatchEnv(self.data.world, self.data.features.get, max_steps=self.config.max_steps)

    def _publish_step(self, running: _Running, observation: Observation) -> None:
        """Both halves of one step's observation, then start the step's clock."""
        key = messages.make_key(observation.instr_id, observation.step)
        navigable = messages.navigable_fields(key, observation.candidates)
        features = messages.flatten_features(key, observation.features)
        for viewpoint in navigable.viewpoints:
            running.offered_at[viewpoint] = observation.step
        running.key, running.names = key, navigable.names
        stamp = self.get_clock().now().to_msg()
        self._draw(running, observation, stamp)
        self._navigable_pub.publish(navigable_msg(navigable, stamp))
        self._observation_pub.publish(array_msg(features))
        running.published_at = time.monotonic()
        running.deadline = running.published_at + self.config.step_timeout

    def _draw(self, running: _Running, observation: Observation, stamp: Any) -> None:
        """The house (when it changes), the agent's pose and its walk, stamped like the step's /navigable."""
        scan = self.data.world[observation.scan]
        if self._house_drawn != observation.scan:
            self._house_pub.publish(markers.house_markers(scan, stamp))
            self._house_drawn = observation.scan
        position = scan.position(observation.viewpoint)
        self._pose_pub.publish(markers.pose_msg(position, observation.heading, stamp))
        walk = running.env.trajectories()[observation.instr_id]
        self._path_pub.publish(markers.path_msg(scan, walk, stamp))

    def _awaited(self) -> list[str]:
        return [running.key for running in self._running.values() if running.key]

    def _on_choice(self, message: KeyValue) -> None:
        awaited = self._awaited()
        try:
            choice = choice_from_msg(message)
        except MessageError as error:
            self._reject(awaited[0] if len(awaited) == 1 else "idle" if not awaited else "-", str(error))
            return
        if not awaited:
            self._reject(
                "idle",
                f"{messages.TOPIC_CHOSEN_VIEWPOINT} for key {quote(choice.key)} is stale: no step awaits a choice",
            )
            return
        running = self._running.get(choice.key.rpartition(messages.KEY_SEPARATOR)[0])
        if running is None or choice.key != running.key:
            subject = running.key if running is not None and running.key else awaited[0] if len(awaited) == 1 else "-"
            if len(awaited) == 1:
                waiting = f"the step awaiting a choice is {awaited[0]!r}"
            else:
                shown = ", ".join(repr(key) for key in awaited[:MAX_NAMES_IN_STATUS])
                more = len(awaited) - MAX_NAMES_IN_STATUS
                waiting = f"the steps awaiting a choice are {shown}" + (f" and {more} more" if more > 0 else "")
            self._reject(
                subject, f"{messages.TOPIC_CHOSEN_VIEWPOINT} for key {quote(choice.key)} is stale or foreign: {waiting}"
            )
            return
        self._handling = running
        if choice.viewpoint == STOP_NAME or choice.viewpoint in running.names:
            self.stats.step(time.monotonic() - running.published_at)
            self.stats.counts["steps_answered"] += 1
        if choice.viewpoint == STOP_NAME:
            running.env.stop(0)
            self._finish(running, messages.STATUS_STOPPED)
        elif choice.viewpoint in running.names:
            if self.config.motion == DRIVE:
                self._drive_to(running, choice.viewpoint)
            else:
                self._arrive(running, choice.viewpoint)
        else:
            self._reject(running.key, self._refusal(running, choice.viewpoint))

    def _arrive(self, running: _Running, viewpoint: str) -> None:
        """The agent stands at ``viewpoint``: the next step, or the end at the step limit."""
        observation = running.env.move_to(0, viewpoint)
        if observation.done:
            self._finish(running, messages.STATUS_MAX_STEPS)
        else:
            self._publish_step(running, observation)

    # -- drive mode: a simulated base closes the loop a real one under Nav2 would -----------

    def _drive_to(self, running: _Running, viewpoint: str) -> None:
        """Start driving to ``viewpoint``; until arrival no step awaits a choice and no step clock runs."""
        scan = self.data.world[running.episode.scan]
        here, heading, _ = running.env.trajectories()[running.instr_id][-1]
        start, goal = scan.position(here), scan.position(viewpoint)
        self._motion = _Motion(
            running, viewpoint, start.copy(), float(heading), goal, float(heading_between(start, goal))
        )
        running.key, running.deadline = "", math.inf

    def _drive(self) -> None:
        """One 20 Hz tick of the base: turn towards the goal, then drive straight to it; /odom either way."""
        motion = self._motion
        if motion is None:
            return
        self._handling = motion.running
        dt, turn, speed = 1.0 / ODOM_RATE_HZ, 0.0, 0.0
        left = float(wrap_angle(motion.goal_heading - motion.heading))
        remaining = motion.goal - motion.position
        distance = float(np.linalg.norm(remaining))
        if abs(left) > HEADING_TOLERANCE_RAD:
            turn = math.copysign(min(abs(left), self.config.angular_speed * dt), left)
            motion.heading += turn
        elif distance > self.config.arrival_tolerance:
            speed = min(distance, self.config.linear_speed * dt)
            motion.position = motion.position + remaining / distance * speed
        else:
            self._motion = None
            self._odom_pub.publish(markers.odometry_msg(motion.goal, motion.goal_heading, 0.0, 0.0, self._now()))
            self._arrive(motion.running, motion.viewpoint)
            return
        odometry = markers.odometry_msg(motion.position, motion.heading, speed / dt, -turn / dt, self._now())
        self._odom_pub.publish(odometry)

    def _now(self) -> Any:
        return self.get_clock().now().to_msg()

    def _refusal(self, running: _Running, choice: str) -> str:
        """Why ``choice`` (well formed, neither STOP nor navigable now) is refused."""
        here = running.env.trajectories()[running.instr_id][-1][0]
        scan = self.data.world[running.episode.scan]
        shown = ", ".join(running.names[:MAX_NAMES_IN_STATUS])
        hidden = len(running.names) - MAX_NAMES_IN_STATUS
        navigable = f"navigable: {shown}" + (f" and {hidden} more" if hidden > 0 else "")
        subject = f"{messages.TOPIC_CHOSEN_VIEWPOINT} {quote(choice)}"
        step = running.key.rpartition(messages.KEY_SEPARATOR)[2]
        if choice == here:
            return f"{subject} is where the agent stands at step {step}: not a move ({navigable})"
        if choice in running.offered_at:
            return (
                f"{subject} is stale: it was navigable at step {running.offered_at[choice]}, "
                f"not from {here!r} at step {step} ({navigable})"
            )
        if scan.has(choice):
            return f"{subject} is not navigable from {here!r} ({navigable})"
        if choice in scan.excluded:
            return f"{subject} is an excluded (not navigable) viewpoint of scan {scan.name!r} ({navigable})"
        return f"{subject} is unknown: not a viewpoint of scan {scan.name!r} ({navigable})"

    def _fail(self, running: _Running, reason: str) -> None:
        self._status(messages.EVENT_ERROR, running.instr_id, reason, warn=True)
        self._finish(running, messages.STATUS_ERROR)

    def _release(self, running: _Running) -> list[tuple[str, float, float]]:
        """Take ``running`` out of the running episodes; its walk (the start alone if it never reset)."""
        del self._running[running.instr_id]
        if self._motion is not None and self._motion.running is running:
            self._motion = None
        episode = running.episode
        start = [(episode.path[0], float(episode.heading), 0.0)]  # if the reset itself failed
        trajectory = running.env.trajectories().get(episode.instr_id, start)
        self._spare_envs.append(running.env)
        self._pose = _Pose(episode.scan, trajectory[-1][0], float(trajectory[-1][1]))
        return trajectory

    def _finish(self, running: _Running, status: str) -> None:
        """Publish the result of ``running`` and free its slot for the next episode.

        The slot is freed first, so nothing that fails below can leave an episode running.
        """
        if self._running.get(running.instr_id) is not running:
            return  # ended already
        trajectory = self._release(running)
        episode = running.episode
        scores: metrics.EpisodeMetrics | None = None
        if not running.free:
            try:
                distance = self.data.world.distance_fn(episode.scan)
                scores = messages.score_episode([step[0] for step in trajectory], episode.path, distance, status)
            except Exception as error:  # noqa: BLE001  (recorded as an error without metrics)
                self._status(messages.EVENT_ERROR, episode.instr_id, f"not scored: {_error_reason(error)}", warn=True)
                status = messages.STATUS_ERROR
        values = None if scores is None else scores.as_dict()
        result = messages.episode_result_json(episode.instr_id, episode.scan, trajectory, status, values)
        self._result_pub.publish(string_msg(result))
        self.stats.counts["episodes_done"] += 1
        self.stats.counts[f"episodes_{status}"] += 1
        summary = (
            "" if scores is None else f", SR {scores.success:d}, NE {scores.nav_error:.2f} m, SPL {scores.spl:.3f}"
        )
        self._status(messages.EVENT_FINISHED, episode.instr_id, f"{status} after {len(trajectory) - 1} moves{summary}")
        if not running.free:
            self._results.append((status, scores))
            if not self._queue and not any(not other.free for other in self._running.values()):
                self._summarise()
        self._start_soon.trigger()

    def _summarise(self) -> None:
        if self._summarised:
            return
        self._summarised = True
        scored = [scores for _, scores in self._results if scores is not None]
        statuses = Counter(status for status, _ in self._results)
        if scored:
            aggregate = metrics.aggregate(scored)
            table = metrics.format_table({NODE_NAME: aggregate}, columns=metrics.DEFAULT_TABLE_COLUMNS + ("episodes",))
            self.get_logger().info(f"all {len(self._results)} episodes done ({dict(statuses)}):\n{table}")
            figures = ", ".join(f"{name} {aggregate[name]:.3f}" for name in ("success", "spl", "nav_error", "ndtw"))
        else:
            figures = "none scored"
        self._status(messages.EVENT_SUMMARY, "all", f"{len(self._results)} episodes ({dict(statuses)}): {figures}")
        self._report()  # the last report before an exit_when_done sim stops
        if self.config.exit_when_done:
            self._result_pub.wait_for_all_acked(Duration(seconds=RESULT_ACK_TIMEOUT_S))
            self.done.set_result(True)

    # -- a person's instructions, other sims ----------------------------------------------

    def _on_instruction(self, message: String) -> None:
        """A person's instruction interrupts the running episodes (dataset ones restart after it)."""
        try:
            text = messages.check_instruction(message.data, self.config.max_instruction_characters)
        except MessageError as error:
            self._reject("instruction", f"{error} (ignored)")
            return
        interrupted = list(self._running.values())
        for running in interrupted:
            then = "it restarts after the free episode" if not running.free else "it publishes no result"
            reason = f"a person's {messages.TOPIC_INSTRUCTION} replaces it ({then})"
            self._status(messages.EVENT_INTERRUPTED, running.instr_id, reason)
        # The free episode starts where the first of them stands; the others keep their order.
        for running in reversed(interrupted):
            self._release(running)
            if not running.free:
                self._queue.appendleft(running.episode)
        if not interrupted and self._pending_human is not None:
            reason = f"{quote(self._pending_human)} replaced before it started"
            self._status(messages.EVENT_INTERRUPTED, "instruction", reason)
        self._pending_human = text
        self._start_soon.trigger()

    def _on_identity(self, message: String) -> None:
        try:
            identity = messages.parse_identity(message.data)
        except MessageError as error:
            self._reject("identity", str(error))
            return
        other = identity["id"]
        if other == self.identity or other in self._others:
            return
        self._others.add(other)
        self._status(
            messages.EVENT_CLASH,
            quote(other),
            f"another sim on ROS_DOMAIN_ID {os.environ.get('ROS_DOMAIN_ID', '0')} "
            f"(host {quote(identity.get('host', '?'))}, pid {identity.get('pid', '?')}, serving "
            f"{quote(identity.get('episodes', '?'))}); this sim is {self.identity}: their episodes and "
            f"answers mix, give each run a domain of its own",
            warn=True,
        )

    # -- reporting ------------------------------------------------------------------------

    def _reject(self, subject: str, reason: str) -> None:
        self.stats.counts["messages_rejected"] += 1
        self._status(messages.EVENT_REJECTED, subject, reason, warn=True)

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
    return run_node(
        NODE_NAME, SimNode, lambda node: rclpy.spin_until_future_complete(node, node.done), CONFIG_ERRORS, args
    )


if __name__ == "__main__":
    sys.exit(main())
