"""The ``agent`` node: the self-monitoring agent answering the sim's observations over ROS 2.

A thin adapter around :class:`selfmon_ros.agent.stepper.EpisodeStepper`: it pairs the
two halves of each step by key, answers only the announced episode's next step, and
publishes ``/chosen_viewpoint``, ``/progress``, ``/progress_keyed`` and
``/text_attention``. Whatever is stale, foreign or malformed is logged with its reason and
changes no state. Topics: msg_docs/; parameters: :data:`PARAMETERS`.
"""

from __future__ import annotations

import ctypes
import dataclasses
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_sim.formats import FormatError
from graph_sim.panorama import ActionSet
from graph_sim.world import heading_between
from selfmon_ros import markers, messages
from selfmon_ros.agent.checkpoint import DEFAULT_CHECKPOINT, checkpoint_file, load_agent
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.decoding import GREEDY, PROGRESS, ROLLBACK, ROLLBACK_WIDTH
from selfmon_ros.agent.folded import ProjectionCache
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.stepper import Decision, EpisodeStepper, StepperError, report_warnings, step_episodes
from selfmon_ros.agent.vocab import Vocabulary
from selfmon_ros.diagnostics import REPORT_PERIOD_S, NodeStats, diagnostic_msg
from selfmon_ros.messages import STOP_NAME, Limits, MessageError, NavigableFields, check_minimums, quote
from selfmon_ros.node_main import ParameterSpec, declare_parameters, minimums, publisher, run_node, subscriber
from selfmon_ros.ros_messages import array_msg, features_from_msg, key_value_msg, navigable_from_msg

NODE_NAME = "agent"
NODE_MODES = (GREEDY, PROGRESS, ROLLBACK)
# Halves of one key kept while their other half is awaited: a sim sends one of each, so
# more only come from a foreign publisher, and a few are enough to find the pair that agrees.
MAX_HALVES_PER_KEY = 3
POSES_KEPT = messages.STEP_DEPTH  # recent /agent_pose messages, matched to steps by stamp
# A decision whose stamped /agent_pose has not arrived yet (another writer, another queue) is
# drawn when it comes, or from the latest pose after this wait. A pose source that has never
# stamped a pose like a step (a robot's localisation) is not waited for.
POSE_WAIT_S = 0.5
# Step 0 keys held for an announcement that has not arrived yet, and for how long. The sim
# waits at most 1 s for the announcement's acknowledgement before publishing step 0, but a
# reader that stalled gets what it missed only when DDS repairs it (up to Fast DDS's 3 s
# heartbeat period), so the hold outlasts both.
MAX_PARKED_KEYS = 2 * messages.MAX_CONCURRENT_EPISODES
PARKED_KEY_LIFETIME_S = 10.0
HEARING_CHECK_PERIOD_S = 0.05  # how often, until a sim is heard, the observation readers' matches are checked
CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, ParameterException, RuntimeError)


def release_free_memory() -> None:
    """glibc's ``malloc_trim``: hand freed heap pages back, so a long-running node's RSS stays flat."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


try:
    _LIBC: ctypes.CDLL | None = ctypes.CDLL("libc.so.6") if sys.platform == "linux" else None
except OSError:
    _LIBC = None


def progress_to_unit(progress: float) -> float:
    """The monitor's tanh output p in [-1, 1] as a completeness fraction (p + 1) / 2 in [0, 1]."""
    return min(1.0, max(0.0, (float(progress) + 1.0) / 2.0))


# -- parameters --------------------------------------------------------------------------


PARAMETERS: dict[str, ParameterSpec] = {
    "checkpoint": ParameterSpec(
        "",
        "agent checkpoint (a .pt written by `python -m selfmon_ros.agent train`); "
        f"empty = the shipped {DEFAULT_CHECKPOINT.parent.name}/{DEFAULT_CHECKPOINT.name}",
    ),
    "mode": ParameterSpec(
        PROGRESS,
        "greedy (most probable action) | progress (progress inference: walk back when the monitor's estimate "
        "falls) | rollback (the released code's progress inference: try the candidates, take the first that "
        "raises the estimate, else the best); settable at run time, applies from the next episode",
        read_only=False,
    ),
    "device": ParameterSpec("cpu", "torch device of the model: cpu, cuda, cuda:<n>"),
    "max_backtracks": ParameterSpec(
        -1,
        "progress inference: moves walked back per episode at most; -1 = the checkpoint's max_steps; "
        "settable at run time, applies from the next episode",
        minimum=-1,
        read_only=False,
    ),
    "progress_margin": ParameterSpec(
        0.0,
        "progress inference: walk back only when the monitor's estimate falls by more than this (0 = any fall)",
        minimum=0.0,
    ),
    "rollback_width": ParameterSpec(
        ROLLBACK_WIDTH,
        f"rollback: candidates weighed per viewpoint (default {ROLLBACK_WIDTH}, the released code's beam size)",
        minimum=1,
    ),
    "threads": ParameterSpec(0, "torch intra-op threads; 0 = torch's default", minimum=0),
    "cache_mb": ParameterSpec(
        2.0,
        "megabytes of the projection cache (g(v) and tables of viewpoints seen, reused "
        "on revisits); bounds the node's memory; 0 = bounded only by its 4096 "
        "viewpoints, as in-process inference, whose results it then equals bit for bit",
        minimum=0.0,
    ),
    "max_candidates": ParameterSpec(
        Limits.max_candidates,
        "navigable candidates per step; a larger /navigable or /observation is refused unread",
        minimum=1,
    ),
    "max_feature_values": ParameterSpec(
        Limits.max_feature_values, "values per candidate feature row; a wider /observation is refused unread", minimum=1
    ),
    "max_instruction_characters": ParameterSpec(
        Limits.max_instruction_characters, "a longer /episode_instruction is refused", minimum=1
    ),
    "concurrent_episodes": ParameterSpec(
        1,
        f"announced episodes answered at once (1..{messages.MAX_CONCURRENT_EPISODES}; the sim's "
        "concurrent_episodes); past it an ended episode is forgotten first, else the one least recently announced "
        "or answered: with 1, a new announcement ends the previous episode",
        minimum=1,
    ),
}


@dataclass(frozen=True)
class AgentNodeConfig:
    """The node's parameters, validated."""

    checkpoint: str
    mode: str
    device: str
    max_backtracks: int
    threads: int
    progress_margin: float = 0.0
    rollback_width: int = ROLLBACK_WIDTH
    cache_mb: float = 2.0
    max_candidates: int = Limits.max_candidates
    max_feature_values: int = Limits.max_feature_values
    max_instruction_characters: int = Limits.max_instruction_characters
    concurrent_episodes: int = 1

    @property
    def limits(self) -> Limits:
        return Limits(self.max_candidates, self.max_feature_values, self.max_instruction_characters)

    def __post_init__(self) -> None:
        self.limits  # noqa: B018  (validates the limits)
        if self.concurrent_episodes > messages.MAX_CONCURRENT_EPISODES:
            raise ValueError(
                f"parameter 'concurrent_episodes' must be at most {messages.MAX_CONCURRENT_EPISODES} (the depth of the "
                f"step topics' history), got {self.concurrent_episodes}"
            )
        if self.mode not in NODE_MODES:
            raise ValueError(f"parameter 'mode' must be one of {NODE_MODES}, got {self.mode!r}")
        if self.max_backtracks < -1:
            raise ValueError(f"parameter 'max_backtracks' must be >= 0, or -1 for max_steps, got {self.max_backtracks}")
        check_minimums(self, **minimums(PARAMETERS))

    def checkpoint_path(self) -> Path:
        """The checkpoint to load; a missing shipped default is an error that names its path."""
        return checkpoint_file(self.checkpoint)

    def torch_device(self) -> torch.device:
        try:
            device = torch.device(self.device)
        except RuntimeError as error:
            raise ValueError(f"parameter 'device': {error}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"parameter 'device' is {self.device!r}, but torch sees no CUDA device")
        return device


def make_stepper(
    model: SelfMonitoringAgent,
    vocab: Vocabulary,
    cfg: AgentConfig,
    config: AgentNodeConfig,
    cache: ProjectionCache | None = None,
) -> EpisodeStepper:
    """A stepper of the node's parameters (one per running episode; they share ``cache`` when given)."""
    return EpisodeStepper(
        model,
        vocab,
        cfg,
        config.mode,
        None if config.max_backtracks < 0 else config.max_backtracks,
        cache_bytes=int(config.cache_mb * 2**20) if config.cache_mb else None,
        progress_margin=config.progress_margin,
        cache=cache,
        rollback_width=config.rollback_width,
    )


def load_stepper(config: AgentNodeConfig) -> tuple[EpisodeStepper, Path, str]:
    """The stepper of the configured checkpoint, and a line describing it for the log."""
    if config.threads:
        torch.set_num_threads(config.threads)
    path = config.checkpoint_path()
    model, checkpoint = load_agent(path, config.torch_device())
    cfg = checkpoint.config
    stepper = make_stepper(model, checkpoint.vocab, cfg, config)
    summary = (
        f"checkpoint {path} (arch {cfg.arch}, iteration {checkpoint.iteration}, {len(checkpoint.vocab)} words, "
        f"feature_dim {cfg.feature_dim}, max_steps {cfg.max_steps}); mode {config.mode}"
        + (f", max_backtracks {stepper.max_backtracks}" if config.mode == PROGRESS else "")
        + (f", rollback width {config.rollback_width}" if config.mode == ROLLBACK else "")
        + f", device {config.device}; at most {stepper.max_moves} moves per episode"
    )
    return stepper, path, summary


# -- the node ----------------------------------------------------------------------------


def _episode_of(key: str) -> str:
    """The instr_id of a step key ``<instr_id>/<step>``."""
    return key.rpartition(messages.KEY_SEPARATOR)[0]


@dataclass
class _Halves:
    """The halves received for one key (more than one of a kind only from a foreign publisher)."""

    navigables: list[NavigableFields] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)


@dataclass(eq=False)
class _Episode:
    """An announced episode: its stepper and the only step answered next."""

    instruction: str
    stepper: EpisodeStepper
    next_step: int = 0

    @property
    def running(self) -> bool:
        """Answered a step and not ended (what a new announcement of its id interrupts)."""
        return self.stepper.active and self.next_step > 0


class _Ready(NamedTuple):
    """A step whose halves paired, awaiting its decision."""

    instr_id: str
    episode: _Episode
    key: str
    observed: ActionSet
    stamp: tuple[int, int]


class _Undrawn(NamedTuple):
    """A decision awaiting the /agent_pose stamped like its step."""

    key: str
    observed: ActionSet
    decision: Decision
    stamp: tuple[int, int]
    decided: float  # time.monotonic()


class AgentNode(Node):
    """One agent: answers, in order, the steps of every episode announced (up to ``concurrent_episodes`` at once)."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            self.config = AgentNodeConfig(**declare_parameters(self, PARAMETERS))
            self.stepper, self.checkpoint_path, summary = load_stepper(self.config)
        except BaseException:
            self.destroy_node()
            raise
        self.limits = self.config.limits
        self.stats = NodeStats("episodes_started", "steps_answered", "messages_rejected", "episodes_cancelled")
        self._spare: list[EpisodeStepper] = [self.stepper]  # steppers of ended episodes, of the current settings
        self._in_use = self.stepper  # the stepper of the episode announced last: what /diagnostics reports
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._diagnostics_pub = publisher(self, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
        self.create_timer(REPORT_PERIOD_S, self._report)
        self.create_service(Trigger, "~/cancel", self._on_cancel)
        self._chosen_pub: Publisher | None = None  # created by _advertise_when_heard
        self._progress_pub = publisher(self, Float32, messages.TOPIC_PROGRESS)
        self._progress_keyed_pub = publisher(self, Float32MultiArray, messages.TOPIC_PROGRESS_KEYED)
        self._attention_pub = publisher(self, Float32MultiArray, messages.TOPIC_TEXT_ATTENTION)
        self._candidates_pub = publisher(self, MarkerArray, messages.TOPIC_CANDIDATE_MARKERS)
        self._goal_pub = publisher(self, PoseStamped, messages.TOPIC_GOAL_POSE)
        subscriber(self, PoseStamped, messages.TOPIC_AGENT_POSE, self._on_pose)
        self._poses: deque[tuple[tuple[int, int], np.ndarray, float]] = deque(maxlen=POSES_KEPT)
        self._poses_stamped_like_steps = False  # set by the first pose that matches a step's stamp
        self._undrawn: deque[_Undrawn] = deque()  # decisions awaiting their stamped pose
        self.create_timer(POSE_WAIT_S / 2, self._draw_overdue)
        # Before the announcements: a result and the next announcement that come together are taken in this order.
        subscriber(self, String, messages.TOPIC_EPISODE_RESULT, self._on_result)
        subscriber(self, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, self._on_announcement)
        self._navigable_sub = subscriber(self, JointState, messages.TOPIC_NAVIGABLE, self._on_navigable)
        self._observation_sub = subscriber(self, Float32MultiArray, messages.TOPIC_OBSERVATION, self._on_observation)
        self._hearing_timer = self.create_timer(HEARING_CHECK_PERIOD_S, self._advertise_when_heard)

        self._episodes: dict[str, _Episode] = {}  # by instr_id, least recently announced or answered first
        self._last_announced: str | None = None
        self._open: dict[str, _Halves] = {}  # halves of awaited keys (and of parked step-0 keys)
        self._parked: dict[str, float] = {}  # step-0 key -> when its first half came, awaiting its announcement
        self._ready: list[_Ready] = []  # steps taken, not yet decided
        self._decide_soon = self.create_guard_condition(self._decide)
        self._info(f"ready: {summary}; at most {self.config.concurrent_episodes} episodes at once")
        if not self.stepper.model.has_progress_monitor:
            self._warn(f"the model has no progress monitor: nothing is published on {messages.TOPIC_PROGRESS}")

    def _advertise_when_heard(self) -> None:
        """Create the /chosen_viewpoint publisher once both observation readers hear a publisher.

        A sim counts an agent as connected when it hears /chosen_viewpoint, and DDS drops
        volatile messages from writers a reader has not matched yet: advertising earlier
        could let the sim publish a first step this node never receives.
        """
        if self._navigable_sub.get_publisher_count() and self._observation_sub.get_publisher_count():
            self._advertise()

    def _advertise(self) -> Publisher:
        if self._chosen_pub is None:
            self._chosen_pub = publisher(self, KeyValue, messages.TOPIC_CHOSEN_VIEWPOINT)
            self._hearing_timer.cancel()
            self._info(
                f"hearing {messages.TOPIC_NAVIGABLE} and {messages.TOPIC_OBSERVATION}: "
                f"{messages.TOPIC_CHOSEN_VIEWPOINT} advertised"
            )
        return self._chosen_pub

    # -- logging (rclpy fixes a call site's severity at its first call: one site per level)
    def _info(self, text: str) -> None:
        self.get_logger().info(text)

    def _warn(self, text: str) -> None:
        self.get_logger().warning(text)

    def _error(self, text: str) -> None:
        self.get_logger().error(text)

    def _reject(self, text: str) -> None:
        """A message dropped (logged with the reason, counted on /diagnostics); nothing else changes."""
        self.stats.counts["messages_rejected"] += 1
        self._error(text)

    def _debug(self, text: str) -> None:
        self.get_logger().debug(text)

    # -- episodes --------------------------------------------------------------------------
    def _on_announcement(self, message: KeyValue) -> None:
        try:
            announced = messages.check_announcement(message.key, message.value, self.limits.max_instruction_characters)
        except MessageError as error:
            self._reject(f"dropped: {error} (the current episode goes on)")
            return
        instr_id = announced.instr_id
        earlier = self._episodes.get(instr_id)
        if earlier is not None and earlier.instruction == announced.instruction and earlier.next_step == 0:
            self._debug(f"{messages.TOPIC_EPISODE_INSTRUCTION} {instr_id!r} repeated before its first step")
            return
        stepper, interrupted = self._stepper_for(instr_id)
        if not any(episode.running for episode in self._episodes.values()):
            release_free_memory()  # between episodes: what the last ones freed goes back to the system
        self.stats.counts["episodes_started"] += 1
        report = stepper.start(announced.instruction)
        self._episodes[instr_id] = _Episode(announced.instruction, stepper)
        self._in_use = stepper
        self._last_announced = instr_id
        first_key = messages.make_key(instr_id, 0)
        # Halves of an earlier run of this episode are dropped; a parked step 0 is kept.
        for key in [k for k in self._open if k != first_key and _episode_of(k) == instr_id]:
            del self._open[key]
        parked_at = self._parked.pop(first_key, None)
        if earlier is not None and earlier.running:
            interrupted.insert(0, instr_id)
        reset = "".join(f" (episode {i} interrupted)" for i in interrupted)
        self._info(f"new episode {instr_id!r}{reset}: {report.token_count} tokens: {quote(announced.instruction)}")
        for line in report_warnings(report, stepper.cfg.max_words):
            self._warn(f"{messages.TOPIC_EPISODE_INSTRUCTION}: {line}")
        if first_key in self._open:
            if parked_at is not None and time.monotonic() - parked_at > PARKED_KEY_LIFETIME_S:
                self._reject(
                    f"dropped key {first_key!r}: its announcement came more than {PARKED_KEY_LIFETIME_S:g} s after it"
                )
                del self._open[first_key]
            else:
                self._try_pair(first_key)

    @property
    def _capacity(self) -> int:
        """Episodes kept: with several at once, room for ended ones whose result comes after the next
        announcement (DDS orders messages per topic, not across topics), so a running one is never the one
        forgotten; with one, a new announcement ends the previous episode."""
        count = self.config.concurrent_episodes
        return count if count == 1 else 2 * count

    def _on_result(self, message: String) -> None:
        """An ``/episode_result`` ends that episode here too: a sim ends one at its step limit without a STOP.

        Only a result that can be this run's counts: its moves are the moves answered (or one
        fewer, the last answer being STOP), so a transient-local result of an earlier run of
        the same id changes nothing.
        """
        try:
            result = messages.parse_episode_result(message.data)
        except MessageError as error:
            self._reject(f"dropped: {error}")
            return
        instr_id = result["instr_id"]
        episode = self._episodes.get(instr_id)
        moves = len(result["trajectory"]) - 1
        if episode is None or not episode.stepper.active or moves not in (episode.next_step, episode.next_step - 1):
            return
        del self._episodes[instr_id]
        self._forget_keys(instr_id)
        self._retire(episode.stepper)
        self._debug(f"episode {instr_id!r} ended at the sim: {result['status']} after {moves} moves")

    def _stepper_for(self, instr_id: str) -> tuple[EpisodeStepper, list[str]]:
        """A stepper for a new run of ``instr_id`` (a spare one, or a new one of the current settings),
        and the running episodes it displaced.

        Past :attr:`_capacity`, an ended episode is forgotten first, else the one least recently
        announced or answered.
        """
        earlier = self._episodes.pop(instr_id, None)
        if earlier is not None:
            self._retire(earlier.stepper)
        interrupted = []
        while len(self._episodes) >= self._capacity:
            victim = next((i for i, e in self._episodes.items() if not e.stepper.active), next(iter(self._episodes)))
            evicted = self._episodes.pop(victim)
            if evicted.running:
                interrupted.append(victim)
            self._forget_keys(victim)
            self._retire(evicted.stepper)
        if self._spare:
            return self._spare.pop(), interrupted
        template = self.stepper
        return make_stepper(template.model, template.vocab, template.cfg, self.config, template.cache), interrupted

    def _retire(self, stepper: EpisodeStepper) -> None:
        """Keep an ended episode's stepper for the next one, if it is of the current settings."""
        if stepper.mode == self.stepper.mode and stepper.max_backtracks == self.stepper.max_backtracks:
            if len(self._spare) < self.config.concurrent_episodes:
                self._spare.append(stepper)

    def _forget_keys(self, instr_id: str) -> None:
        for key in [k for k in self._open if _episode_of(k) == instr_id]:
            del self._open[key]
            self._parked.pop(key, None)

    # -- observation halves ---------------------------------------------------------------
    def _on_navigable(self, message: JointState) -> None:
        try:
            fields = navigable_from_msg(message, self.limits)
        except MessageError as error:
            self._reject(f"dropped: {error}")
            return
        halves = self._halves(fields.key)
        if halves is not None:
            halves.navigables = [*halves.navigables, fields][-MAX_HALVES_PER_KEY:]
            self._try_pair(fields.key)

    def _on_observation(self, message: Float32MultiArray) -> None:
        try:
            key, matrix = features_from_msg(message, self.limits)
        except MessageError as error:
            self._reject(f"dropped: {error}")
            return
        halves = self._halves(key)
        if halves is not None:
            halves.features = [*halves.features, matrix][-MAX_HALVES_PER_KEY:]
            self._try_pair(key)

    def _halves(self, key: str) -> _Halves | None:
        """Where a half of ``key`` is kept, or None (logged) if the key is not awaited."""
        instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE, "key")
        if key in self._open:
            return self._open[key]
        episode = self._episodes.get(instr_id)
        if episode is not None:
            if step == episode.next_step:
                self._open[key] = _Halves()
                return self._open[key]
            self._reject(
                f"dropped key {quote(key)}: not the awaited step {episode.next_step} of episode "
                f"{instr_id!r}" + (" (answered already)" if step < episode.next_step else "")
            )
            return None
        announced = "no episode" if self._last_announced is None else repr(self._last_announced)
        if step == 0:  # an episode whose announcement may still be on its way
            if key not in self._parked:
                while len(self._parked) >= MAX_PARKED_KEYS:
                    oldest = min(self._parked, key=self._parked.__getitem__)
                    del self._parked[oldest]
                    self._open.pop(oldest, None)
                self._parked[key] = time.monotonic()
                self._warn(
                    f"key {quote(key)} held until its {messages.TOPIC_EPISODE_INSTRUCTION}: "
                    f"the last one announced {announced}"
                )
            return self._open.setdefault(key, _Halves())
        self._reject(
            f"dropped key {quote(key)}: of episode {quote(instr_id)}, but the last "
            f"{messages.TOPIC_EPISODE_INSTRUCTION} announced {announced}"
        )
        return None

    def _try_pair(self, key: str) -> None:
        """Act on the newest pair of halves of ``key`` that agree, if the key is an awaited step."""
        halves = self._open[key]
        instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE, "key")
        episode = self._episodes.get(instr_id)
        if episode is None or step != episode.next_step:
            return  # parked until its announcement
        for navigable in reversed(halves.navigables):
            for features in reversed(halves.features):
                try:
                    observed = messages.pair(navigable, key, features)
                except MessageError as error:
                    self._reject(f"not paired: {error}")
                    continue
                del self._open[key]
                episode.next_step += 1  # taken: a late duplicate half of it is answered already
                self._ready.append(_Ready(instr_id, episode, key, observed, navigable.stamp))
                if self.config.concurrent_episodes == 1:
                    self._decide()
                else:  # decided on the next spin, with the steps of other episodes that come meanwhile
                    self._decide_soon.trigger()
                return

    # -- acting ---------------------------------------------------------------------------
    def _decide(self) -> None:
        """Decide every step taken since the last call, their decoder steps as one batch, and answer each."""
        ready = [r for r in self._ready if self._episodes.get(r.instr_id) is r.episode]  # not forgotten meanwhile
        self._ready = []
        if not ready:
            return
        started = time.perf_counter()
        decisions = step_episodes([r.episode.stepper for r in ready], [r.observed for r in ready])
        seconds = time.perf_counter() - started
        for item, decision in zip(ready, decisions, strict=True):
            if isinstance(decision, StepperError):
                item.episode.next_step -= 1  # not answered: the step is still awaited
                self._reject(f"dropped key {item.key!r}: {decision}")
                continue
            self.stats.step(seconds)
            self.stats.counts["steps_answered"] += 1
            self._episodes[item.instr_id] = self._episodes.pop(item.instr_id)  # most recently answered last
            self._publish(item.key, decision)
            self._draw(item.key, item.observed, decision, item.stamp)

    # -- run-time control -------------------------------------------------------------------
    def _backtracks(self) -> str:
        """How the stepper of the episode announced last walks back (a setting applies from the next episode)."""
        stepper = self._in_use
        if stepper.mode == ROLLBACK:
            return f"walks back from the candidates it tries (rollback width {self.config.rollback_width})"
        return f"max_backtracks {stepper.max_backtracks}" if stepper.mode == PROGRESS else "no backtracks"

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """``ros2 param set /agent mode|max_backtracks``: validated now, applied from the next episode."""
        values = {"mode": self.config.mode, "max_backtracks": self.config.max_backtracks}
        values.update({parameter.name: parameter.value for parameter in parameters})
        mode, backtracks = values["mode"], values["max_backtracks"]
        if mode not in NODE_MODES:
            return SetParametersResult(successful=False, reason=f"mode must be one of {NODE_MODES}, got {mode!r}")
        if not isinstance(backtracks, int) or backtracks < -1:
            reason = f"max_backtracks must be >= 0, or -1 for max_steps, got {backtracks!r}"
            return SetParametersResult(successful=False, reason=reason)
        config = dataclasses.replace(self.config, mode=mode, max_backtracks=backtracks)
        current = self.stepper
        try:
            stepper = make_stepper(current.model, current.vocab, current.cfg, config, current.cache)
        except ValueError as error:  # e.g. progress inference without a progress monitor
            return SetParametersResult(successful=False, reason=str(error))
        # Running episodes keep their steppers; episodes announced from now on get new ones.
        self.config, self.stepper, self._spare = config, stepper, [stepper]
        self._info(f"mode {mode}, max_backtracks {backtracks}: from the next episode on")
        return SetParametersResult(successful=True)

    def _on_cancel(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """``~/cancel``: drop the running episodes; nothing is answered until the next announcement."""
        running = [instr_id for instr_id, episode in self._episodes.items() if episode.stepper.active]
        if not running:
            response.success, response.message = False, "no episode is running"
            return response
        steps = {instr_id: self._episodes[instr_id].next_step for instr_id in running}
        for episode in self._episodes.values():
            self._retire(episode.stepper)
        self._episodes.clear()
        self._open.clear()
        self._parked.clear()
        self._ready.clear()
        self.stats.counts["episodes_cancelled"] += len(running)
        for instr_id in running:
            self._info(f"episode {instr_id!r} cancelled by ~/cancel: nothing is answered before the next announcement")
        response.success = True
        response.message = "; ".join(f"dropped episode {i} at step {steps[i]}" for i in running)
        return response

    def _report(self) -> None:
        """``/diagnostics``: decoder time per step, counts, the checkpoint and the mode."""
        running = [instr_id for instr_id, episode in self._episodes.items() if episode.stepper.active]
        summary = f"answering episode {running[-1]}" if len(running) == 1 else "idle"
        if len(running) > 1:
            summary = f"answering {len(running)} episodes"
        extra = {"checkpoint": str(self.checkpoint_path), "mode": self._in_use.mode, "backtracks": self._backtracks()}
        stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(diagnostic_msg(NODE_NAME, self.stats, summary, extra, stamp))

    # -- drawing --------------------------------------------------------------------------
    def _on_pose(self, message: PoseStamped) -> None:
        try:
            position, heading = markers.pose_from_msg(message)
        except ValueError as error:
            self._reject(f"dropped {messages.TOPIC_AGENT_POSE}: {error}")
            return
        stamp = (message.header.stamp.sec, message.header.stamp.nanosec)
        self._poses.append((stamp, position, heading))
        waiting = [item for item in self._undrawn if item.stamp == stamp]
        for item in waiting:
            self._undrawn.remove(item)
            self._draw_now(item, position, heading)

    def _draw(self, key: str, observed: ActionSet, decision: Decision, stamp: tuple[int, int]) -> None:
        """/candidate_markers and /goal_pose of a decision, from the pose stamped like its step.

        The sim stamps a step's /agent_pose like its /navigable, but the pose comes on its own
        topic and may arrive after the decision; drawing from an older pose would misplace the goal.
        """
        if decision.probabilities is None:
            return
        item = _Undrawn(key, observed, decision, stamp, time.monotonic())
        for pose_stamp, position, heading in reversed(self._poses):
            if pose_stamp == stamp:
                self._poses_stamped_like_steps = True
                self._draw_now(item, position, heading)
                return
        if self._poses_stamped_like_steps:
            self._undrawn.append(item)
            if len(self._undrawn) > POSES_KEPT:
                self._draw_late(self._undrawn.popleft())
        elif self._poses:
            self._draw_now(item, self._poses[-1][1], self._poses[-1][2])

    def _draw_overdue(self) -> None:
        """Decisions whose stamped pose did not come within POSE_WAIT_S: drawn from the latest pose."""
        now = time.monotonic()
        while self._undrawn and now - self._undrawn[0].decided >= POSE_WAIT_S:
            self._draw_late(self._undrawn.popleft())

    def _draw_late(self, item: _Undrawn) -> None:
        self._warn(f"no {messages.TOPIC_AGENT_POSE} stamped like step {item.key!r}: drawn from the latest pose")
        self._draw_now(item, self._poses[-1][1], self._poses[-1][2])

    def _draw_now(self, item: _Undrawn, position: np.ndarray, heading: float) -> None:
        try:
            now = self.get_clock().now().to_msg()
            drawn, targets = markers.candidate_markers(
                position, heading, item.observed, item.decision.probabilities, item.decision.action, now
            )
        except ValueError as error:  # drawing is a view of the decision: never a reason to stop answering
            self._error(f"{messages.TOPIC_CANDIDATE_MARKERS} not published: {error}")
            return
        self._candidates_pub.publish(drawn)
        if item.decision.viewpoint is not None:
            goal = targets[item.decision.action]
            self._goal_pub.publish(markers.pose_msg(goal, float(heading_between(position, goal)), now))

    def _publish(self, key: str, decision: Decision) -> None:
        choice = STOP_NAME if decision.viewpoint is None else decision.viewpoint
        self._advertise().publish(key_value_msg(key, choice))  # a step can only come from a publisher we hear
        if decision.progress is not None:
            unit = progress_to_unit(decision.progress)
            self._progress_pub.publish(Float32(data=unit))
            self._progress_keyed_pub.publish(array_msg(messages.progress_keyed_fields(key, unit)))
        if decision.text_attention is not None:
            try:
                self._attention_pub.publish(array_msg(messages.text_attention_fields(key, decision.text_attention)))
            except MessageError as error:  # a model whose weights are not a distribution: say so, act anyway
                self._error(f"{messages.TOPIC_TEXT_ATTENTION} not published: {error}")
        progress = "" if decision.progress is None else f", progress {progress_to_unit(decision.progress):.3f}"
        self._debug(f"{key}: {decision.event} -> {choice}{progress}")


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run selfmon_ros agent [--ros-args --params-file config/agent.yaml]``."""
    return run_node(NODE_NAME, AgentNode, rclpy.spin, CONFIG_ERRORS, args)


if __name__ == "__main__":
    sys.exit(main())
