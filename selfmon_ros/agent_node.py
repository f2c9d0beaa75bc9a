"""The ``agent`` node: the self-monitoring agent answering the sim's observations over ROS 2.

A thin adapter around :class:`selfmon_ros.agent.stepper.EpisodeStepper`: it pairs the
two halves of each step by key, answers only the announced episode's next step, and
publishes ``/chosen_viewpoint``, ``/progress``, ``/progress_keyed`` and
``/text_attention``; a sim's step batches are answered whole on ``/chosen_batch`` and
``/progress_batch`` (:mod:`selfmon_ros.batch_messages`). Whatever is stale, foreign or
malformed is logged with its reason and changes no state. Topics: msg_docs/; parameters:
:data:`PARAMETERS` (in :mod:`selfmon_ros.agent_node_config`); the ROS-free bookkeeping of halves and poses:
:mod:`selfmon_ros.agent_pairing`, :mod:`selfmon_ros.agent_poses`.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float32, Float32MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_sim.panorama import ActionSet
from graph_sim.world import heading_between
from selfmon_ros import episode_messages, markers, messages, monitor_messages, node_main
from selfmon_ros.agent.modes import PROGRESS, ROLLBACK
from selfmon_ros.agent.stepper import Decision, EpisodeStepper, StepperError, report_warnings, step_episodes
from selfmon_ros.agent_node_config import (
    CONFIG_ERRORS,
    NODE_MODES,
    PARAMETERS,
    AgentNodeConfig,
    LoadedStepper,
    load_stepper,
    make_stepper,
    progress_to_unit,
    release_free_memory,
)
from selfmon_ros.agent_pairing import PARKED_KEY_LIFETIME_S, Halves, HalvesByKey
from selfmon_ros.agent_poses import POSE_WAIT_S, Placed, PoseMatcher, Stamp, Undrawn
from selfmon_ros.diagnostics import REPORT_PERIOD_S, NodeStats, diagnostic_msg
from selfmon_ros.messages import STOP_NAME, MessageError, quote
from selfmon_ros.node_main import declare_parameters, exit_now, log, publisher, readers_matched, run_node, subscriber
from selfmon_ros.ros_messages import (
    answers_msg,
    array_msg,
    batch_from_msgs,
    features_from_msg,
    key_value_msg,
    navigable_from_msg,
    progress_batch_msg,
    read_or_reject,
)

NODE_NAME = "agent"
HEARING_CHECK_PERIOD_S = 0.05  # how often, until a sim is heard, the observation readers' matches are checked
UNPAIRED_BATCHES = 8  # step batches of which one half has come, kept until the other does
# A batch whose first steps came before their announcements is decided whole once they come (one
# answer, so the sim's next batch stays whole too), or after this long with the steps it has.
BATCH_HOLD_S = 0.25


# -- the node ----------------------------------------------------------------------------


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
    episode: _Episode | None  # None only while parked until its announcement
    key: str
    observed: ActionSet
    stamp: Stamp
    batch: str | None = None  # the step batch it came in (answered on /chosen_batch), or None


class AgentNode(Node):
    """One agent: answers, in order, the steps of every episode announced (up to ``concurrent_episodes`` at once)."""

    def __init__(self, prepared: node_main.Prepared[AgentNodeConfig, LoadedStepper] | None = None) -> None:
        """``prepared``: the stepper loaded before the node existed (``node_main.run_node``)."""
        super().__init__(NODE_NAME)
        try:
            self.config = AgentNodeConfig(**declare_parameters(self, PARAMETERS))
            loaded = node_main.loaded_for(prepared, self.config, load_stepper)
            self.stepper, self.checkpoint_path, summary = loaded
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
        self._poses = PoseMatcher()
        self.create_timer(POSE_WAIT_S / 2, self._draw_overdue)
        # Before the announcements: a result and the next announcement that come together are taken in this order.
        subscriber(self, String, messages.TOPIC_EPISODE_RESULT, self._on_result)
        subscriber(self, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, self._on_announcement)
        self._navigable_sub = subscriber(self, JointState, messages.TOPIC_NAVIGABLE, self._on_navigable)
        self._observation_sub = subscriber(self, Float32MultiArray, messages.TOPIC_OBSERVATION, self._on_observation)
        # Step batches (msg_docs/step_batches.md): both halves by batch key, then each step as above.
        self._batch_halves: OrderedDict[str, dict[str, object]] = OrderedDict()
        # Batched first steps that came before their episode's announcement (other topics are not ordered
        # with it): taken when it comes, as a parked /navigable + /observation pair is.
        self._parked_steps: OrderedDict[str, tuple[_Ready, float]] = OrderedDict()
        self._hold_timer = self.create_timer(BATCH_HOLD_S / 2, self._decide_held)
        self._hold_timer.cancel()  # runs only while a batched step is held
        self._chosen_batch_pub: Publisher | None = None
        self._progress_batch_pub = publisher(self, JointState, messages.TOPIC_PROGRESS_BATCH)
        self._batch_subs = (
            subscriber(self, DiagnosticStatus, messages.TOPIC_NAVIGABLE_BATCH, self._on_navigable_batch),
            subscriber(self, PointCloud2, messages.TOPIC_OBSERVATION_BATCH, self._on_observation_batch),
        )
        self._hearing_timer = self.create_timer(HEARING_CHECK_PERIOD_S, self._advertise_when_heard)

        self._episodes: dict[str, _Episode] = {}  # by instr_id, least recently announced or answered first
        self._last_announced: str | None = None
        self._halves_by_key = HalvesByKey()  # halves of awaited keys, and of step 0 keys awaiting their announcement
        self._ready: list[_Ready] = []  # steps taken, not yet decided
        self._decide_soon = self.create_guard_condition(self._decide)
        self._info(f"ready: {summary}; at most {self.config.concurrent_episodes} episodes at once")
        if not self.stepper.model.has_progress_monitor:
            self._warn(f"the model has no progress monitor: nothing is published on {messages.TOPIC_PROGRESS}")

    def _advertise_when_heard(self) -> None:
        """Create the /chosen_viewpoint publisher once both observation readers hear a publisher
        and every topic the node publishes has matched ``recorders`` readers.

        A sim counts an agent as connected when it hears /chosen_viewpoint, and DDS drops
        volatile messages from writers a reader has not matched yet: advertising earlier
        could let the sim publish a first step this node never receives, or let the node
        answer it before a recorder reads its /progress.
        """
        recorded = (
            self._progress_pub,
            self._progress_keyed_pub,
            self._attention_pub,
            self._candidates_pub,
            self._goal_pub,
            self._diagnostics_pub,
            self._progress_batch_pub,
        )
        heard = (self._navigable_sub.get_publisher_count() and self._observation_sub.get_publisher_count()) or all(
            sub.get_publisher_count() for sub in self._batch_subs
        )
        if heard and readers_matched(recorded, self.config.recorders, self.config.unrecorded_topics):
            self._advertise()

    def _advertise(self) -> Publisher:
        if self._chosen_pub is None:
            self._chosen_pub = publisher(self, KeyValue, messages.TOPIC_CHOSEN_VIEWPOINT)
            self._chosen_batch_pub = publisher(self, DiagnosticStatus, messages.TOPIC_CHOSEN_BATCH)
            self._hearing_timer.cancel()
            self._info(
                f"hearing {messages.TOPIC_NAVIGABLE} and {messages.TOPIC_OBSERVATION} (or their batches): "
                f"{messages.TOPIC_CHOSEN_BATCH} and {messages.TOPIC_CHOSEN_VIEWPOINT} advertised"
            )
        return self._chosen_pub

    # -- logging
    def _info(self, text: str) -> None:
        log(self.get_logger(), LoggingSeverity.INFO, text)

    def _warn(self, text: str) -> None:
        log(self.get_logger(), LoggingSeverity.WARN, text)

    def _error(self, text: str) -> None:
        log(self.get_logger(), LoggingSeverity.ERROR, text)

    def _reject(self, text: str) -> None:
        """A message dropped (logged with the reason, counted on /diagnostics); nothing else changes."""
        self.stats.counts["messages_rejected"] += 1
        self._error(text)

    def _debug(self, text: str) -> None:
        log(self.get_logger(), LoggingSeverity.DEBUG, text)

    # -- episodes --------------------------------------------------------------------------
    def _on_announcement(self, message: KeyValue) -> None:
        announced = episode_messages.announcement_or_reject(message.key, message.value, self.limits, self._reject)
        if announced is None:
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
        self._halves_by_key.drop_earlier_run(instr_id, first_key)
        self._unpark_step(instr_id, first_key)
        parked_at = self._halves_by_key.unpark(first_key)
        if earlier is not None and earlier.running:
            interrupted.insert(0, instr_id)
        reset = "".join(f" (episode {i} interrupted)" for i in interrupted)
        self._info(f"new episode {instr_id!r}{reset}: {report.token_count} tokens: {quote(announced.instruction)}")
        for line in report_warnings(report, stepper.cfg.max_words):
            self._warn(f"{messages.TOPIC_EPISODE_INSTRUCTION}: {line}")
        if first_key in self._halves_by_key:
            if parked_at is not None and time.monotonic() - parked_at > PARKED_KEY_LIFETIME_S:
                self._reject(
                    f"dropped key {first_key!r}: its announcement came more than {PARKED_KEY_LIFETIME_S:g} s after it"
                )
                self._halves_by_key.drop(first_key)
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
            result = episode_messages.parse_episode_result(message.data)
        except MessageError as error:
            self._reject(f"dropped: {error}")
            return
        instr_id = result["instr_id"]
        episode = self._episodes.get(instr_id)
        moves = len(result["trajectory"]) - 1
        if episode is None or not episode.stepper.active or moves not in (episode.next_step, episode.next_step - 1):
            return
        del self._episodes[instr_id]
        self._halves_by_key.forget(instr_id)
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
            self._halves_by_key.forget(victim)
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

    # -- observation halves ---------------------------------------------------------------
    def _on_navigable(self, message: JointState) -> None:
        fields = read_or_reject(navigable_from_msg, message, self.limits, self._reject)
        if fields is None:
            return
        halves = self._halves(fields.key)
        if halves is not None:
            halves.add_navigable(fields)
            self._try_pair(fields.key)

    def _on_observation(self, message: Float32MultiArray) -> None:
        read = read_or_reject(features_from_msg, message, self.limits, self._reject)
        if read is None:
            return
        key, matrix = read
        halves = self._halves(key)
        if halves is not None:
            halves.add_features(matrix)
            self._try_pair(key)

    def _halves(self, key: str) -> Halves | None:
        """Where a half of ``key`` is kept, or None (logged) if the key is not awaited."""
        instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE, "key")
        halves = self._halves_by_key.get(key)
        if halves is None:
            halves = self._halves_by_key.taken(key)  # kept: the pair taken may not be decided
        if halves is not None:
            return halves
        episode = self._episodes.get(instr_id)
        if episode is not None:
            if step == episode.next_step:
                return self._halves_by_key.open(key)
            self._reject(
                f"dropped key {quote(key)}: not the awaited step {episode.next_step} of episode "
                f"{instr_id!r}" + (" (answered already)" if step < episode.next_step else "")
            )
            return None
        announced = "no episode" if self._last_announced is None else repr(self._last_announced)
        if step == 0:  # an episode whose announcement may still be on its way
            halves, parked = self._halves_by_key.park(key, time.monotonic())
            if parked:
                self._warn(
                    f"key {quote(key)} held until its {messages.TOPIC_EPISODE_INSTRUCTION}: "
                    f"the last one announced {announced}"
                )
            return halves
        self._reject(
            f"dropped key {quote(key)}: of episode {quote(instr_id)}, but the last "
            f"{messages.TOPIC_EPISODE_INSTRUCTION} announced {announced}"
        )
        return None

    def _on_navigable_batch(self, message: DiagnosticStatus) -> None:
        self._batch_half(message.name, "names", message)

    def _on_observation_batch(self, message: PointCloud2) -> None:
        self._batch_half(message.header.frame_id, "cloud", message)

    def _batch_half(self, batch_key: str, half: str, message: object) -> None:
        """Keep one half of a step batch; once both are here, take each step the way a paired step is taken."""
        halves = self._batch_halves.setdefault(batch_key, {})
        halves[half] = message
        if len(halves) < 2:
            while len(self._batch_halves) > UNPAIRED_BATCHES:
                dropped, _ = self._batch_halves.popitem(last=False)
                self._reject(f"dropped half of step batch {quote(dropped)}: its other half never came")
            return
        del self._batch_halves[batch_key]
        try:
            steps = batch_from_msgs(halves["names"], halves["cloud"], self.limits)
        except MessageError as error:
            self._reject(f"dropped step batch: {error}")
            return
        stamp = (halves["cloud"].header.stamp.sec, halves["cloud"].header.stamp.nanosec)
        for key, observed in steps:
            if isinstance(observed, MessageError):
                self._reject(f"dropped: {observed}")
                continue
            instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE_BATCH, "key")
            episode = self._episodes.get(instr_id)
            if episode is None and step == 0:
                self._park_step(_Ready(instr_id, None, key, observed, stamp, batch_key))
                continue
            if episode is None or step != episode.next_step:
                awaited = "no announced episode" if episode is None else f"awaits step {episode.next_step}"
                self._reject(f"dropped key {quote(key)} of step batch {quote(batch_key)}: {awaited}")
                continue
            self._take_batched(_Ready(instr_id, episode, key, observed, stamp, batch_key))
        self._decide_soon.trigger()

    def _take_batched(self, item: _Ready) -> None:
        try:
            item.episode.stepper.check_features(item.observed)
        except StepperError as error:
            self._reject(f"dropped key {quote(item.key)}: {error}")
            return
        item.episode.next_step += 1
        self._ready.append(item)

    def _park_step(self, item: _Ready) -> None:
        """Hold ``item`` for its announcement; a repeat of it keeps the first time it came (its lifetime runs)."""
        earlier = self._parked_steps.get(item.key)
        self._parked_steps[item.key] = (item, time.monotonic() if earlier is None else earlier[1])
        if self._hold_timer.is_canceled():
            self._hold_timer.reset()
        self._debug(f"key {quote(item.key)} held until its {messages.TOPIC_EPISODE_INSTRUCTION}")
        while len(self._parked_steps) > self._capacity:
            dropped, _ = self._parked_steps.popitem(last=False)
            self._reject(f"dropped key {quote(dropped)}: no {messages.TOPIC_EPISODE_INSTRUCTION} came for it")

    def _unpark_step(self, instr_id: str, first_key: str) -> None:
        """The batched first step of an episode just announced, if it came before the announcement."""
        parked = self._parked_steps.pop(first_key, None)
        if parked is None:
            return
        item, parked_at = parked
        if time.monotonic() - parked_at > PARKED_KEY_LIFETIME_S:
            late = f"its announcement came more than {PARKED_KEY_LIFETIME_S:g} s after it"
            self._reject(f"dropped key {first_key!r}: {late}")
            return
        self._take_batched(item._replace(episode=self._episodes[instr_id]))
        self._decide_soon.trigger()

    def _try_pair(self, key: str) -> None:
        """Act on the newest pair of halves of ``key`` that agree, if the key is an awaited step."""
        instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE, "key")
        episode = self._episodes.get(instr_id)
        if episode is None or step != episode.next_step:
            return  # parked until its announcement, or taken and awaiting its decision
        halves = self._halves_by_key[key]
        for navigable, features in halves.newest_first():
            try:
                observed = messages.pair(navigable, key, features)
                episode.stepper.check_features(observed)
            except MessageError as error:
                self._reject(f"not paired: {error}")
                continue
            except StepperError as error:
                self._reject(f"not paired: key {quote(key)}: {error}")
                continue
            self._halves_by_key.take(key, halves.without(navigable, features))
            episode.next_step += 1  # taken: once decided, a late duplicate half of it is answered already
            self._ready.append(_Ready(instr_id, episode, key, observed, navigable.stamp))
            if self.config.concurrent_episodes == 1:
                self._decide()
            else:  # decided on the next spin, with the steps of other episodes that come meanwhile
                self._decide_soon.trigger()
            return

    # -- acting ---------------------------------------------------------------------------
    def _decide_held(self) -> None:
        """While batched steps are held: drop those whose announcement never came, decide what waits no more."""
        now = time.monotonic()
        for key, (_, parked_at) in list(self._parked_steps.items()):
            if now - parked_at > PARKED_KEY_LIFETIME_S:
                del self._parked_steps[key]
                self._reject(f"dropped key {quote(key)}: no {messages.TOPIC_EPISODE_INSTRUCTION} came for it")
        if not self._parked_steps:
            self._hold_timer.cancel()
        if self._ready:
            self._decide()

    def _decide(self) -> None:
        """Decide every step taken since the last call, their decoder steps as one batch, and answer each."""
        now = time.monotonic()
        # A batch with a step held for its announcement waits for it (each unparked step decides again)
        # or for the hold to end; every other step is decided now.
        held = {item.batch for item, parked_at in self._parked_steps.values() if now - parked_at < BATCH_HOLD_S}
        waiting = [r for r in self._ready if r.batch in held]
        # Decided now: not held, and not forgotten meanwhile.
        ready = [r for r in self._ready if r.batch not in held and self._episodes.get(r.instr_id) is r.episode]
        self._ready = waiting
        if not ready:
            return
        started = time.perf_counter()
        decisions = step_episodes([r.episode.stepper for r in ready], [r.observed for r in ready])
        seconds = time.perf_counter() - started
        batches: dict[str, list[tuple[str, Decision]]] = {}
        for item, decision in zip(ready, decisions, strict=True):
            answered = not isinstance(decision, StepperError)
            left = None if item.batch is not None else self._halves_by_key.settle(item.key, answered=answered)
            if not answered:
                item.episode.next_step -= 1  # not answered: the step is still awaited
                self._reject(f"dropped key {item.key!r}: {decision}")
                if left:  # the other halves (the sim's, if the pair taken was a foreign one's) pair next
                    self._try_pair(item.key)
                continue
            if left:  # more halves of a step answered: duplicates, or a foreign publisher's
                count = len(left.navigables) + len(left.features)
                self._reject(f"dropped {count} more half/halves of key {item.key!r}: answered already")
            self.stats.step(seconds)
            self.stats.counts["steps_answered"] += 1
            self._episodes[item.instr_id] = self._episodes.pop(item.instr_id)  # most recently answered last
            if item.batch is not None:  # answered with the rest of its batch, below
                batches.setdefault(item.batch, []).append((item.key, decision))
                continue
            self._publish(item.key, decision)
            self._draw(item.key, item.observed, decision, item.stamp)
        for batch_key, decided in batches.items():
            self._publish_batch(batch_key, decided)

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
        self._halves_by_key.clear()
        self._batch_halves.clear()
        self._parked_steps.clear()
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
        pose = markers.pose_or_reject(message, self._reject)
        if pose is None:
            return
        position, heading = pose
        stamp = (message.header.stamp.sec, message.header.stamp.nanosec)
        self._draw_placed(self._poses.add_pose(stamp, position, heading))

    def _draw(self, key: str, observed: ActionSet, decision: Decision, stamp: Stamp) -> None:
        """/candidate_markers and /goal_pose of a decision, from the pose stamped like its step (agent_poses)."""
        if decision.probabilities is None:
            return
        if self._candidates_pub.get_subscription_count() == 0 and self._goal_pub.get_subscription_count() == 0:
            return  # nobody draws: no pose to wait for either
        self._draw_placed(self._poses.place(Undrawn(key, observed, decision, stamp, time.monotonic())))

    def _draw_overdue(self) -> None:
        self._draw_placed(self._poses.overdue(time.monotonic()))

    def _draw_placed(self, placed: list[Placed]) -> None:
        for item, position, heading, late in placed:
            if late:
                self._warn(f"no {messages.TOPIC_AGENT_POSE} stamped like step {item.key!r}: drawn from the latest pose")
            self._draw_now(item, position, heading)

    def _draw_now(self, item: Undrawn, position: np.ndarray, heading: float) -> None:
        """Build the drawings only for topics someone reads: a MarkerArray costs more to publish than a decision."""
        watched = self._candidates_pub.get_subscription_count() > 0
        goal_wanted = item.decision.viewpoint is not None and self._goal_pub.get_subscription_count() > 0
        if not (watched or goal_wanted):
            return
        decision, now = item.decision, self.get_clock().now().to_msg()
        try:
            if watched:
                drawn, targets = markers.candidate_markers(
                    position, heading, item.observed, decision.probabilities, decision.action, now
                )
                self._candidates_pub.publish(drawn)
            else:
                targets = markers.candidate_targets(position, heading, item.observed)
        except ValueError as error:  # drawing is a view of the decision: never a reason to stop answering
            self._error(f"{messages.TOPIC_CANDIDATE_MARKERS} not published: {error}")
            return
        if goal_wanted:
            goal = targets[decision.action]
            self._goal_pub.publish(markers.pose_msg(goal, float(heading_between(position, goal)), now))

    def _publish_batch(self, batch_key: str, decided: list[tuple[str, Decision]]) -> None:
        """One batch's answers on /chosen_batch, then their progress on /progress_batch (no per-step topics)."""
        self._advertise()
        choices = [(key, STOP_NAME if d.viewpoint is None else d.viewpoint) for key, d in decided]
        self._chosen_batch_pub.publish(answers_msg(batch_key, choices))
        progress = [(key, progress_to_unit(d.progress)) for key, d in decided if d.progress is not None]
        if progress:
            self._progress_batch_pub.publish(progress_batch_msg(batch_key, progress, self.get_clock().now().to_msg()))
        if self.get_logger().is_enabled_for(LoggingSeverity.DEBUG):
            pairs = zip(decided, choices, strict=True)
            answers = ", ".join(f"{key}: {d.event} -> {choice}" for (key, d), (_, choice) in pairs)
            self._debug(f"step batch {batch_key}: {answers}")

    def _publish(self, key: str, decision: Decision) -> None:
        choice = STOP_NAME if decision.viewpoint is None else decision.viewpoint
        self._advertise().publish(key_value_msg(key, choice))  # a step can only come from a publisher we hear
        if decision.progress is not None:
            unit = progress_to_unit(decision.progress)
            self._progress_pub.publish(Float32(data=unit))
            self._progress_keyed_pub.publish(array_msg(monitor_messages.progress_keyed_fields(key, unit)))
        if decision.text_attention is not None:
            try:
                self._attention_pub.publish(
                    array_msg(monitor_messages.text_attention_fields(key, decision.text_attention))
                )
            except MessageError as error:  # a model whose weights are not a distribution: say so, act anyway
                self._error(f"{messages.TOPIC_TEXT_ATTENTION} not published: {error}")
        progress = "" if decision.progress is None else f", progress {progress_to_unit(decision.progress):.3f}"
        self._debug(f"{key}: {decision.event} -> {choice}{progress}")


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run selfmon_ros agent [--ros-args --params-file config/agent.yaml]``."""
    prepare = node_main.preparing(PARAMETERS, NODE_NAME, AgentNodeConfig, load_stepper)
    return run_node(NODE_NAME, AgentNode, rclpy.spin, CONFIG_ERRORS, args, prepare=prepare)


if __name__ == "__main__":
    exit_now(main())
