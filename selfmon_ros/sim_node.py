"""The ``sim`` node: R2R-style episodes of a graph_sim world, served over ROS 2 topics.

Each episode is announced on ``/episode_instruction``; each step publishes ``/navigable``
and ``/observation`` under the key ``<instr_id>/<step>``, and only a ``/chosen_viewpoint``
with that key moves the agent (with ``step_batches``, the steps due at once go out as one
batch, answered on ``/chosen_batch``: :mod:`selfmon_ros.batch_messages`). A person's
``/instruction`` starts a free episode where the agent stands. Nothing an agent sends, and
no episode's data, stops the node: refusals and errors go to ``/sim_status``. Topics:
msg_docs/; parameters and data: :mod:`selfmon_ros.sim_config`.
"""

from __future__ import annotations

import math
import os
import socket
import time
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.duration import Duration
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float32MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_sim import metrics
from graph_sim.env import BatchEnv, Observation
from graph_sim.features import COMPUTED_SOURCES
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import ActionSet
from selfmon_ros import batch_messages, episode_messages, markers, messages, sim_episode
from selfmon_ros.diagnostics import REPORT_PERIOD_S, NodeStats, diagnostic_msg
from selfmon_ros.messages import STOP_NAME, MessageError, quote
from selfmon_ros.node_main import (
    Prepared,
    declare_parameters,
    exit_now,
    loaded_for,
    log,
    preparing,
    publisher,
    readers_matched,
    run_node,
    subscriber,
)
from selfmon_ros.ros_messages import (
    answers_from_msg,
    array_msg,
    batch_msgs,
    choice_from_msg,
    key_value_msg,
    navigable_msg,
    qos_profile,
    string_msg,
)
from selfmon_ros.sim_config import CONFIG_ERRORS, DRIVE, PARAMETERS, SimConfig, SimData, load_sim_data
from selfmon_ros.sim_episode import Pose, Running
from selfmon_ros.sim_motion import ODOM_RATE_HZ, Motion

NODE_NAME = "sim"
TICK_PERIOD_S = 0.05  # how often step deadlines are checked (and a start that waits for an agent)
IDENTITY_PERIOD_S = 2.0  # how often a sim repeats its /sim_identity
# Bounded waits for reliable delivery: the announcement reaches the agent before its first
# observation, and the results reach their readers before the node exits.
INSTRUCTION_ACK_TIMEOUT_S = 1.0
RESULT_ACK_TIMEOUT_S = 5.0
BATCH_GATHER_S = 0.05  # step batches: how long the steps due may wait for the answers to another batch
# Step batches awaiting answers at once: the sim builds one while the agent decides the other, so
# the two processes work side by side instead of in turn; each batch has at most its share of the
# concurrent episodes.
BATCHES_IN_FLIGHT = 2


def _error_reason(error: BaseException) -> str:
    return f"{type(error).__name__}: {quote(str(error), 400)}"


class SimNode(Node):
    """Serves episodes, ``concurrent_episodes`` at a time, over the topics of :mod:`selfmon_ros.messages`."""

    def __init__(self, prepared: Prepared[SimConfig, SimData] | None = None) -> None:
        """``prepared``: the data loaded before the node existed (``node_main.run_node``)."""
        super().__init__(NODE_NAME)
        try:
            self.config = SimConfig(**declare_parameters(self, PARAMETERS))
            self.data = loaded_for(prepared, self.config, load_sim_data, lambda data: data.features.close())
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
        self._announce_pub = publisher(self, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, qos_profile(announce_qos))
        self._navigable_pub = publisher(self, JointState, messages.TOPIC_NAVIGABLE)
        self._observation_pub = publisher(self, Float32MultiArray, messages.TOPIC_OBSERVATION)
        self._result_pub = publisher(self, String, messages.TOPIC_EPISODE_RESULT)
        self._status_pub = publisher(self, String, messages.TOPIC_SIM_STATUS)
        self._identity_pub = publisher(self, String, messages.TOPIC_SIM_IDENTITY)
        self._house_pub = publisher(self, MarkerArray, messages.TOPIC_HOUSE_MARKERS)
        self._pose_pub = publisher(self, PoseStamped, messages.TOPIC_AGENT_POSE)
        self._path_pub = publisher(self, PathMsg, messages.TOPIC_AGENT_PATH)
        self._house_drawn: str | None = None  # the scan /house_markers shows
        self._motion: Motion[Running] | None = None  # drive mode: the base on its way to the chosen viewpoint
        self._odom_pub = publisher(self, Odometry, messages.TOPIC_ODOM)
        if self.config.motion == DRIVE:
            self.create_timer(1.0 / ODOM_RATE_HZ, self._guarded(self._drive))
        self._diagnostics_pub = publisher(self, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
        self.stats = NodeStats("episodes_done", "steps_answered", "messages_rejected")
        self.create_service(Trigger, "~/cancel", self._guarded_service(self._on_cancel))
        # Step batches: the steps due, sent as one pair once no batch awaits answers (or BATCH_GATHER_S on).
        self._batched: list[tuple[str, str, ActionSet]] = []  # (step key, scan, action set with features)
        self._batched_since = 0.0
        self._batch_count = 0
        if self.config.step_batches:  # answers come on /chosen_batch only, each checked against its batch
            self._navigable_batch_pub = publisher(self, DiagnosticStatus, messages.TOPIC_NAVIGABLE_BATCH)
            self._observation_batch_pub = publisher(self, PointCloud2, messages.TOPIC_OBSERVATION_BATCH)
            self._choice_sub = subscriber(
                self, DiagnosticStatus, messages.TOPIC_CHOSEN_BATCH, self._guarded(self._on_choice_batch)
            )
        else:
            self._choice_sub = subscriber(
                self, KeyValue, messages.TOPIC_CHOSEN_VIEWPOINT, self._guarded(self._on_choice)
            )
        subscriber(self, String, messages.TOPIC_INSTRUCTION, self._guarded(self._on_instruction))
        subscriber(self, String, messages.TOPIC_SIM_IDENTITY, self._guarded(self._on_identity))

        self._queue: deque[InstructionEpisode] = deque(self.data.episodes)
        self._free_ids = sim_episode.free_ids({e.instr_id for e in self.data.episodes})  # of a person's episodes
        self._running: dict[str, Running] = {}  # by instr_id, in the order they started
        self._handling: Running | None = None  # the episode a callback works on: an error there ends it
        self._pending_human: str | None = None
        self._others: set[str] = set()  # identities of other sims heard on this domain
        first = self.data.episodes[0]
        self._pose = Pose(first.scan, first.path[0], float(first.heading))
        self._results: list[tuple[str, metrics.EpisodeMetrics | None]] = []  # (status, metrics) of dataset episodes
        self._summarised = False
        self._waiting_for: str | None = None  # what the sim last said it waits for
        self._recorders_ready = False
        self._start_after = time.monotonic() + self.config.start_delay
        self._tick_timer = self.create_timer(TICK_PERIOD_S, self._guarded(self._tick))
        # Triggered when an episode ends or a person's instruction comes in: the next episode starts
        # on the next spin instead of at the next tick (which cost a run half a tick per episode).
        self._start_soon = self.create_guard_condition(self._guarded(self._tick))
        data = self.data
        self._identity_text = episode_messages.identity_json(self.identity, host, pid, data.episode_files)
        self._identity_timer = self.create_timer(IDENTITY_PERIOD_S, self._guarded(self._announce_identity))
        self._diagnostics_timer = self.create_timer(REPORT_PERIOD_S, self._guarded(self._report))
        self._announce_identity()
        origin = "computed from the graphs" if data.feature_source in COMPUTED_SOURCES else f"from {data.features.path}"
        log(
            self.get_logger(),
            LoggingSeverity.INFO,
            f"sim {self.identity} serving {len(data.episodes)} episodes of {data.episode_files} ({len(data.world)} "
            f"scans, {data.feature_source} features D = {data.features.dim} {origin}); "
            f"max_steps {self.config.max_steps}, step_timeout {self.config.step_timeout:g} s, "
            f"{self.config.concurrent_episodes} episode(s) at a time",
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
                    self._status(episode_messages.EVENT_ERROR, "-", _error_reason(error), warn=True)
            finally:
                self._handling = None
            if self._batched and self._batch_due():
                batched, self._batched = self._batched, []
                size = -(-self.config.concurrent_episodes // BATCHES_IN_FLIGHT)
                for first in range(0, len(batched), size):
                    self._flush_batch(batched[first : first + size])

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
            self._status(episode_messages.EVENT_CANCELLED, running.instr_id, f"by ~/cancel at step {running.key}")
            done.append(f"cancelled episode {running.instr_id} at {running.key}")
            self._finish(running, episode_messages.STATUS_CANCELLED)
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
        self._diagnostics_pub.publish(diagnostic_msg(NODE_NAME, self.stats, summary, extra, self._now()))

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
                answer = messages.TOPIC_CHOSEN_BATCH if self.config.step_batches else messages.TOPIC_CHOSEN_VIEWPOINT
                reason = f"no valid {answer} within step_timeout = {timeout:g} s"
                self._status(episode_messages.EVENT_TIMEOUT, running.key, reason, warn=True)
                self._finish(running, episode_messages.STATUS_TIMEOUT)
        self._handling = None
        if any(running.free for running in self._running.values()):
            return  # a person's episode runs alone
        slots = self.config.concurrent_episodes - len(self._running)
        queued: list[InstructionEpisode] = []
        if self._pending_human is None:
            queued = sim_episode.due_episodes(self._queue, self._running, slots)
            if not queued:
                return
        elif self._running:
            return
        if now < self._start_after:
            return
        if self.config.wait_for_agent and not self._agent_connected():
            navigable, observation = (pub.topic_name for pub in self._step_pubs())
            chosen = messages.TOPIC_CHOSEN_BATCH if self.config.step_batches else messages.TOPIC_CHOSEN_VIEWPOINT
            self._report_waiting(
                "agent",
                f"no agent connected (needs a subscriber of {navigable} and {observation} and a publisher of {chosen})",
            )
            return
        if not self._recorders_matched():
            self._report_waiting("recorder", f"until {self.config.recorders} recorder(s) read every topic")
            return
        self._waiting_for = None
        if self._pending_human is not None:
            text, self._pending_human = self._pending_human, None
            self._begin([sim_episode.free_episode(next(self._free_ids), self._pose, text)], free=True)
        else:
            self._begin([self._queue.popleft() for _ in queued], free=False)

    def _report_waiting(self, what: str, reason: str) -> None:
        """``waiting <what>`` on /sim_status, once until the sim waits for something else or starts."""
        if self._waiting_for != what:
            self._status(episode_messages.EVENT_WAITING, what, reason)
            self._waiting_for = what

    def _recorders_matched(self) -> bool:
        """Every topic matched ``recorders`` readers besides the agent's (checked until true once)."""
        if self._recorders_ready or self.config.recorders == 0:
            return True
        agent = 1 if self.config.wait_for_agent else 0
        read_by_the_agent = (self._announce_pub, *self._step_pubs(), self._result_pub)
        read_by_recorders = (self._status_pub, self._house_pub, self._pose_pub, self._path_pub)
        recorders, unrecorded = self.config.recorders, self.config.unrecorded_topics
        self._recorders_ready = readers_matched(read_by_the_agent, recorders + agent) and readers_matched(
            read_by_recorders, recorders, unrecorded
        )
        return self._recorders_ready

    def _step_pubs(self) -> tuple[Any, Any]:
        if self.config.step_batches:
            return self._navigable_batch_pub, self._observation_batch_pub
        return self._navigable_pub, self._observation_pub

    def _agent_connected(self) -> bool:
        return all(pub.get_subscription_count() > 0 for pub in self._step_pubs()) and (
            self._choice_sub.get_publisher_count() > 0
        )

    # -- episodes -------------------------------------------------------------------------

    def _begin(self, episodes: Sequence[InstructionEpisode], free: bool) -> None:
        """Announce ``episodes``, then publish the first step of each."""
        started = []
        for episode in episodes:
            env = self._spare_envs.pop() if self._spare_envs else self._new_env()
            running = Running(episode, free, env)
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
                self._status(episode_messages.EVENT_STARTED, episode.instr_id, reason)
                self._publish_step(running, observation)
            except Exception as error:  # noqa: BLE001  (the others start all the same)
                self._fail(running, _error_reason(error))

    def _new_env(self) -> BatchEnv:
        return BatchEnv(self.data.world, self.data.features.get, max_steps=self.config.max_steps)

    def _publish_step(self, running: Running, observation: Observation) -> None:
        """Both halves of one step's observation, then start the step's clock."""
        key = messages.make_key(observation.instr_id, observation.step)
        navigable = messages.navigable_fields(key, observation.candidates)
        for viewpoint in navigable.viewpoints:
            running.offered_at[viewpoint] = observation.step
        running.key, running.names = key, navigable.names
        if self.config.step_batches:  # published with the others due (_batch_due)
            messages.check_feature_matrix(observation.features, messages.TOPIC_OBSERVATION_BATCH, key)
            running.batch = ""  # in no batch until it is sent: no answer can name it before
            if not self._batched:
                self._batched_since = time.monotonic()
            self._batched.append((key, observation.scan, navigable.actions.with_features(observation.features)))
        else:
            features = messages.flatten_features(key, observation.features)
            stamp = self._now()
            self._draw(running, observation, stamp)
            self._navigable_pub.publish(navigable_msg(navigable, stamp))
            self._observation_pub.publish(array_msg(features))
        running.published_at = time.monotonic()
        running.deadline = running.published_at + self.config.step_timeout

    def _batch_due(self) -> bool:
        """Send the steps due once fewer than BATCHES_IN_FLIGHT sent batches await their answers, so that
        the episodes stay in their batches (answers to a batch split by a late step are gathered again),
        or after BATCH_GATHER_S at most."""
        if time.monotonic() - self._batched_since >= BATCH_GATHER_S:
            return True
        awaiting = {running.batch for running in self._running.values() if running.batch and running.key}
        return len(awaiting) < BATCHES_IN_FLIGHT

    def _flush_batch(self, batched: list[tuple[str, str, ActionSet]]) -> None:
        try:
            self._publish_batch(batched)
        except Exception as error:  # noqa: BLE001  (the batch's episodes fail; the node goes on)
            for key, _, _ in batched:
                if (running := self._awaiting(key)) is not None:
                    self._fail(running, _error_reason(error))

    def _awaiting(self, key: str) -> Running | None:
        """The running episode whose awaited step is ``key``, if any."""
        running = self._running.get(key.rpartition(messages.KEY_SEPARATOR)[0])
        return running if running is not None and running.key == key else None

    def _publish_batch(self, batched: list[tuple[str, str, ActionSet]]) -> None:
        """The steps due, as one keyed batch; a step whose episode ended or moved on meanwhile is left out."""
        current = [(running, scan, key, actions) for key, scan, actions in batched if (running := self._awaiting(key))]
        if not current:
            return
        self._batch_count += 1
        batch_key = f"{self._batch_count}@{self.identity}"
        stamp = self._now()
        steps = tuple((key, actions) for _, _, key, actions in current)
        navigable, observation = batch_msgs(batch_messages.StepBatch(batch_key, steps), stamp)
        for running, _, _, _ in current:
            running.batch = batch_key
        # A house of the batch stays drawn: not one redrawn per change of scan.
        if self._house_drawn not in {scan for _, scan, _, _ in current}:
            self._draw_house(current[0][1], stamp)
        self._navigable_batch_pub.publish(navigable)
        self._observation_batch_pub.publish(observation)

    def _draw_house(self, scan: str, stamp: Any) -> None:
        """/house_markers, when the scan drawn changes."""
        if self._house_drawn != scan:
            self._house_pub.publish(markers.house_markers(self.data.world[scan], stamp))
            self._house_drawn = scan

    def _draw(self, running: Running, observation: Observation, stamp: Any) -> None:
        """The house (when it changes), the agent's pose and its walk, stamped like the step's /navigable."""
        self._draw_house(observation.scan, stamp)
        scan = self.data.world[observation.scan]
        position = scan.position(observation.viewpoint)
        self._pose_pub.publish(markers.pose_msg(position, observation.heading, stamp))
        if self._path_pub.get_subscription_count() > 0:  # only viewers read the walk: not built for nobody
            walk = running.env.trajectories()[observation.instr_id]
            self._path_pub.publish(markers.path_msg(scan, walk, stamp))

    def _awaited(self) -> list[str]:
        return [running.key for running in self._running.values() if running.key]

    def _on_choice(self, message: KeyValue) -> None:
        try:
            choice = choice_from_msg(message)
        except MessageError as error:
            awaited = self._awaited()
            self._reject(awaited[0] if len(awaited) == 1 else "idle" if not awaited else "-", str(error))
            return
        self._apply_choice(choice)

    def _on_choice_batch(self, message: DiagnosticStatus) -> None:
        """``/chosen_batch``: each answer applied as its step's ``/chosen_viewpoint``, if the batch is this sim's."""
        try:
            batch_key, answers = answers_from_msg(message)
        except MessageError as error:
            self._reject("batch", str(error))
            return
        if not any(running.batch == batch_key and running.key for running in self._running.values()):
            reason = f"{messages.TOPIC_CHOSEN_BATCH} answers {quote(batch_key)}: not a batch of this sim awaiting one"
            self._reject("batch", reason)
            return
        for answer in answers:
            if isinstance(answer, MessageError):
                self._reject(batch_key, str(answer))
            elif (running := self._awaiting(answer.key)) is None or running.batch != batch_key:
                self._reject(answer.key, f"not a step of batch {quote(batch_key)} awaiting an answer")
            else:
                self._handling = None
                try:
                    self._move(running, answer)  # the step awaits it: checked above
                except Exception as error:  # noqa: BLE001  (that episode fails; the batch's others go on)
                    if self._handling is not None and self._running.get(self._handling.instr_id) is self._handling:
                        self._fail(self._handling, _error_reason(error))
                    else:
                        self._status(episode_messages.EVENT_ERROR, answer.key, _error_reason(error), warn=True)
        self._handling = None
        self._tick()  # episodes that ended start their successors now: their first steps join this batch

    def _apply_choice(self, choice: messages.Choice) -> None:
        """Move the episode whose step ``choice`` answers, if that step awaits it; else refuse it."""
        awaited = self._awaited()
        if not awaited:
            self._reject("idle", sim_episode.stale_reason(choice.key, awaited))
            return
        instr_id, _ = messages.parse_key(choice.key, messages.TOPIC_CHOSEN_VIEWPOINT, "key")
        running = self._running.get(instr_id)
        if running is None or choice.key != running.key:
            subject = running.key if running is not None and running.key else awaited[0] if len(awaited) == 1 else "-"
            self._reject(subject, sim_episode.stale_reason(choice.key, awaited))
            return
        self._move(running, choice)

    def _move(self, running: Running, choice: messages.Choice) -> None:
        """Move ``running`` by ``choice``, an answer to its awaited step; a viewpoint not offered is refused."""
        self._handling = running
        if choice.viewpoint == STOP_NAME or choice.viewpoint in running.names:
            self.stats.step(time.monotonic() - running.published_at)
            self.stats.counts["steps_answered"] += 1
        if choice.viewpoint == STOP_NAME:
            running.env.stop(0)
            self._finish(running, episode_messages.STATUS_STOPPED)
        elif choice.viewpoint in running.names:
            if self.config.motion == DRIVE:
                self._drive_to(running, choice.viewpoint)
            else:
                self._arrive(running, choice.viewpoint)
        else:
            self._reject(
                running.key, sim_episode.refusal(running, self.data.world[running.episode.scan], choice.viewpoint)
            )

    def _arrive(self, running: Running, viewpoint: str) -> None:
        """The agent stands at ``viewpoint``: the next step, or the end at the step limit."""
        observation = running.env.move_to(0, viewpoint)
        if observation.done:
            self._finish(running, episode_messages.STATUS_MAX_STEPS)
        else:
            self._publish_step(running, observation)

    # -- drive mode: a simulated base closes the loop a real one under Nav2 would -----------

    def _drive_to(self, running: Running, viewpoint: str) -> None:
        """Start driving to ``viewpoint``; until arrival no step awaits a choice and no step clock runs."""
        scan = self.data.world[running.episode.scan]
        here, heading, _ = running.env.trajectories()[running.instr_id][-1]
        start, goal = scan.position(here), scan.position(viewpoint)
        self._motion = Motion.towards(running, viewpoint, start, heading, goal)
        running.key, running.deadline = "", math.inf

    def _drive(self) -> None:
        """One 20 Hz tick of the base: turn towards the goal, then drive straight to it; /odom either way."""
        motion = self._motion
        if motion is None:
            return
        self._handling = motion.owner
        config = self.config
        velocity = motion.tick(1.0 / ODOM_RATE_HZ, config.linear_speed, config.angular_speed, config.arrival_tolerance)
        if velocity is None:
            self._motion = None
            self._odom_pub.publish(markers.odometry_msg(motion.goal, motion.goal_heading, 0.0, 0.0, self._now()))
            self._arrive(motion.owner, motion.viewpoint)
            return
        self._odom_pub.publish(markers.odometry_msg(motion.position, motion.heading, *velocity, self._now()))

    def _now(self) -> Any:
        return self.get_clock().now().to_msg()

    def _fail(self, running: Running, reason: str) -> None:
        self._status(episode_messages.EVENT_ERROR, running.instr_id, reason, warn=True)
        self._finish(running, episode_messages.STATUS_ERROR)

    def _release(self, running: Running) -> list[tuple[str, float, float]]:
        """Take ``running`` out of the running episodes; its walk (the start alone if it never reset)."""
        del self._running[running.instr_id]
        if self._motion is not None and self._motion.owner is running:
            self._motion = None
        trajectory = running.walk()
        self._spare_envs.append(running.env)
        self._pose = Pose(running.episode.scan, trajectory[-1][0], float(trajectory[-1][1]))
        return trajectory

    def _finish(self, running: Running, status: str) -> None:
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
                scores = episode_messages.score_episode(
                    [step[0] for step in trajectory], episode.path, distance, status
                )
            except Exception as error:  # noqa: BLE001  (recorded as an error without metrics)
                self._status(
                    episode_messages.EVENT_ERROR, episode.instr_id, f"not scored: {_error_reason(error)}", warn=True
                )
                status = episode_messages.STATUS_ERROR
        values = None if scores is None else scores.as_dict()
        result = episode_messages.episode_result_json(episode.instr_id, episode.scan, trajectory, status, values)
        self._result_pub.publish(string_msg(result))
        self.stats.counts["episodes_done"] += 1
        self.stats.counts[f"episodes_{status}"] += 1
        self._status(
            episode_messages.EVENT_FINISHED,
            episode.instr_id,
            sim_episode.finished_reason(status, len(trajectory) - 1, scores),
        )
        if not running.free:
            self._results.append((status, scores))
            if not self._queue and not any(not other.free for other in self._running.values()):
                self._summarise()
        self._start_soon.trigger()

    def _summarise(self) -> None:
        if self._summarised:
            return
        self._summarised = True
        reason, table = sim_episode.summary(self._results, NODE_NAME)
        if table is not None:
            log(self.get_logger(), LoggingSeverity.INFO, table)
        self._status(episode_messages.EVENT_SUMMARY, "all", reason)
        self._report()  # the last report before an exit_when_done sim stops
        if self.config.exit_when_done:
            self._result_pub.wait_for_all_acked(Duration(seconds=RESULT_ACK_TIMEOUT_S))
            self.done.set_result(True)

    # -- a person's instructions, other sims ----------------------------------------------

    def _on_instruction(self, message: String) -> None:
        """A person's instruction interrupts the running episodes (dataset ones restart after it)."""
        try:
            text = episode_messages.check_instruction(message.data, self.config.max_instruction_characters)
        except MessageError as error:
            self._reject("instruction", f"{error} (ignored)")
            return
        interrupted = list(self._running.values())
        for running in interrupted:
            then = "it restarts after the free episode" if not running.free else "it publishes no result"
            reason = f"a person's {messages.TOPIC_INSTRUCTION} replaces it ({then})"
            self._status(episode_messages.EVENT_INTERRUPTED, running.instr_id, reason)
        # The free episode starts where the first of them stands; the others keep their order.
        for running in reversed(interrupted):
            self._release(running)
            if not running.free:
                self._queue.appendleft(running.episode)
        if not interrupted and self._pending_human is not None:
            reason = f"{quote(self._pending_human)} replaced before it started"
            self._status(episode_messages.EVENT_INTERRUPTED, "instruction", reason)
        self._pending_human = text
        self._start_soon.trigger()

    def _on_identity(self, message: String) -> None:
        try:
            identity = episode_messages.parse_identity(message.data)
        except MessageError as error:
            self._reject("identity", str(error))
            return
        other = identity["id"]
        if other == self.identity or other in self._others:
            return
        self._others.add(other)
        self._status(
            episode_messages.EVENT_CLASH,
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
        self._status(episode_messages.EVENT_REJECTED, subject, reason, warn=True)

    def _status(self, event: str, subject: str, reason: str, warn: bool = False) -> None:
        line = episode_messages.status_line(event, subject, reason)
        log(self.get_logger(), LoggingSeverity.WARN if warn else LoggingSeverity.INFO, line)
        self._status_pub.publish(string_msg(line))


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run selfmon_ros sim [--ros-args --params-file config/sim.yaml]``."""
    return run_node(
        NODE_NAME,
        SimNode,
        lambda node: rclpy.spin_until_future_complete(node, node.done),
        CONFIG_ERRORS,
        args,
        prepare=preparing(PARAMETERS, NODE_NAME, SimConfig, load_sim_data),
    )


if __name__ == "__main__":
    exit_now(main())
