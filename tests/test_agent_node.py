"""The agent node as a process over real DDS: bad input, a sim restarted mid-episode, Ctrl-C.

The agent runs as a child process (``python -m selfmon_ros.agent_node``) with a tiny
untrained checkpoint. In the first test this process plays the sim with its own rclpy
context and sends the agent every kind of malformed input, checking the specific log line
each one produces and that the agent keeps answering, with the decision the in-process
:class:`EpisodeStepper` makes on the same observation. In the second a real sim process is
killed mid-episode and a new one started: the agent must begin the new episode from
scratch and walk exactly the trajectory of a fresh in-process decoder.
(Whole runs compared with ``run_inference`` are in tests/test_evaluate.py.)
"""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, MultiArrayDimension, String

from agent_processes import (
    START_TIMEOUT_S,
    TinyAgent,
    agent_command,
    assert_clean_exit,
    node_process,
    ros_node,
    sim_command,
)
from graph_sim.env import BatchEnv, Observation
from graph_sim.panorama import ActionSet
from selfmon_ros import batch_messages, episode_messages, markers, messages, node_main
from selfmon_ros.agent import checkpoint_header
from selfmon_ros.agent.modes import GREEDY, PROGRESS
from selfmon_ros.agent.stepper import EpisodeStepper, report_warnings
from selfmon_ros.agent_node_config import AgentNodeConfig, load_stepper, progress_to_unit
from selfmon_ros.messages import STOP_NAME
from selfmon_ros.ros_messages import (
    array_msg,
    batch_msgs,
    navigable_msg,
    progress_keyed_from_msg,
    qos_profile,
    text_attention_from_msg,
)

SPIN_PERIOD_S = 0.02
LONG_STEP_TIMEOUT_S = 30.0
QUIET_PERIOD_S = 0.3  # no further answer may arrive meanwhile
KILLED_SIM_DRAIN_S = 1.0
RECORDER_ABSENT_S = 2.0  # discovery on loopback takes well under this; the agent must still hold back


# ----------------------------------------------------------------------------- the fake sim


@dataclass
class FakeSim:
    """Publishes what a sim publishes (or anything else); records what the agent answers."""

    node: rclpy.node.Node
    executor: SingleThreadedExecutor
    announcement: rclpy.publisher.Publisher | None
    navigable: rclpy.publisher.Publisher | None
    observation: rclpy.publisher.Publisher | None
    chosen: list[tuple[str, str]] = field(default_factory=list)  # (key, viewpoint or STOP)
    progress: list[float] = field(default_factory=list)
    progress_keyed: list[tuple[str, float]] = field(default_factory=list)
    attention: list[tuple[str, np.ndarray]] = field(default_factory=list)
    keys_seen: list[str] = field(default_factory=list)  # of /navigable (a real sim's steps)
    results: list[dict] = field(default_factory=list)

    def spin(self) -> None:
        self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)

    def spin_until(self, condition: Callable[[], bool], what: str, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout_s} s")
            self.spin()

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.spin()

    def announce(self, instr_id: str, instruction: str) -> None:
        self.announcement.publish(KeyValue(key=instr_id, value=instruction))

    def send_pair(self, navigable: JointState | None, observation: Float32MultiArray | None) -> None:
        if navigable is not None:
            self.navigable.publish(navigable)
        if observation is not None:
            self.observation.publish(observation)


@contextmanager
def fake_sim(publishing: bool = True) -> Iterator[FakeSim]:
    """The fake sim; with ``publishing`` False only a listener (beside a real sim)."""
    with ros_node("agent_test_sim") as (node, executor):
        yield make_fake_sim(node, executor, publishing)


def make_fake_sim(node: rclpy.node.Node, executor: SingleThreadedExecutor, publishing: bool) -> FakeSim:
    """The fake sim's publishers (unless not ``publishing``) and recording subscriptions on ``node``."""

    def publisher(kind: type, topic: str) -> rclpy.publisher.Publisher | None:
        return node.create_publisher(kind, topic, qos_profile(topic)) if publishing else None

    sim = FakeSim(
        node,
        executor,
        announcement=publisher(KeyValue, messages.TOPIC_EPISODE_INSTRUCTION),
        navigable=publisher(JointState, messages.TOPIC_NAVIGABLE),
        observation=publisher(Float32MultiArray, messages.TOPIC_OBSERVATION),
    )
    node.create_subscription(
        KeyValue,
        messages.TOPIC_CHOSEN_VIEWPOINT,
        lambda m: sim.chosen.append((m.key, m.value)),
        qos_profile(messages.TOPIC_CHOSEN_VIEWPOINT),
    )
    node.create_subscription(
        Float32, messages.TOPIC_PROGRESS, lambda m: sim.progress.append(m.data), qos_profile(messages.TOPIC_PROGRESS)
    )
    node.create_subscription(
        Float32MultiArray,
        messages.TOPIC_PROGRESS_KEYED,
        lambda m: sim.progress_keyed.append(progress_keyed_from_msg(m)),
        qos_profile(messages.TOPIC_PROGRESS_KEYED),
    )
    node.create_subscription(
        Float32MultiArray,
        messages.TOPIC_TEXT_ATTENTION,
        lambda m: sim.attention.append(text_attention_from_msg(m)),
        qos_profile(messages.TOPIC_TEXT_ATTENTION),
    )
    node.create_subscription(
        JointState,
        messages.TOPIC_NAVIGABLE,
        lambda m: sim.keys_seen.append(m.header.frame_id),
        qos_profile(messages.TOPIC_NAVIGABLE),
    )
    node.create_subscription(
        String,
        messages.TOPIC_EPISODE_RESULT,
        lambda m: sim.results.append(episode_messages.parse_episode_result(m.data)),
        qos_profile(messages.TOPIC_EPISODE_RESULT),
    )
    return sim


def step_messages(
    node: rclpy.node.Node, key: str, observation: Observation, features: np.ndarray | None = None
) -> tuple[JointState, Float32MultiArray]:
    """The two halves of one step, as the sim builds them."""
    navigable = messages.navigable_fields(key, observation.candidates)
    matrix = observation.features if features is None else features
    return (
        navigable_msg(navigable, node.get_clock().now().to_msg()),
        array_msg(messages.flatten_features(key, matrix)),
    )


# -------------------------------------------------------------------------------- tests


@pytest.mark.ros
def test_bad_input_is_logged_and_the_agent_keeps_answering(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    episode, other = tiny.episodes[0], tiny.episodes[1]
    env = BatchEnv(tiny.world, tiny.store.get)
    first = env.reset([episode])[0]
    instr_id = episode.instr_id
    known = tiny.vocab.words[3]
    long_text = "zyzzyva qwxlrp " + episode.instruction + f" {known}" * 90  # > 80 tokens, two unknown words

    with (
        node_process("agent", agent_command(tiny.checkpoint, PROGRESS), node_env, tmp_path) as agent,
        fake_sim() as sim,
    ):
        agent.wait_log("ready: checkpoint")
        agent.wait_log("/chosen_viewpoint advertised", spin=sim.spin)  # it hears the fake sim's publishers
        sim.spin_until(
            lambda: (
                sim.node.count_subscribers(messages.TOPIC_NAVIGABLE) > 0
                and sim.node.count_publishers(messages.TOPIC_CHOSEN_VIEWPOINT) > 0
            ),
            "agent discovery",
        )

        def expect(text: str) -> None:
            agent.wait_log(text, spin=sim.spin)

        sim.send_pair(*step_messages(sim.node, f"{instr_id}/3", first))
        expect(
            f"dropped key '{instr_id}/3': of episode '{instr_id}', but the last /episode_instruction "
            f"announced no episode"
        )
        sim.announce(instr_id, "  ")
        expect("topic /episode_instruction, field 'value': empty instruction (the current episode goes on)")
        sim.announce(instr_id, "x" * 6000)
        expect("field 'value': 6000 characters, more than the limit of 5000")
        sim.send_pair(*step_messages(sim.node, f"{instr_id}/0", first))
        expect(f"key '{instr_id}/0' held until its /episode_instruction")

        # The announcement arrives late: the held step 0 is answered at once.
        sim.announce(instr_id, long_text)
        stepper = EpisodeStepper(tiny.model, tiny.vocab, tiny.cfg, PROGRESS)
        report = stepper.start(long_text)
        assert report.unknown_words[:2] == ("zyzzyva", "qwxlrp") and report.truncated
        unknown_line, truncated_line = report_warnings(report, tiny.cfg.max_words)
        expect(unknown_line)
        expect(truncated_line)
        sim.spin_until(
            lambda: sim.chosen and sim.progress and sim.attention and sim.progress_keyed,
            "the answer to the held step 0",
        )
        decision = stepper.step(first.actions)
        assert sim.chosen == [(f"{instr_id}/0", decision.viewpoint or STOP_NAME)]
        assert sim.progress == [np.float32(progress_to_unit(decision.progress))]
        assert sim.progress_keyed == [(f"{instr_id}/0", sim.progress[0])]
        ((key, weights),) = sim.attention
        assert key == f"{instr_id}/0" and weights.size == tiny.cfg.max_words  # 79 kept tokens + <eos>
        np.testing.assert_array_equal(weights, decision.text_attention)

        # Malformed halves of the awaited step 1: each dropped with the topic, key and field named.
        step1 = f"{instr_id}/1"
        assert decision.viewpoint is not None, "the seed's agent stops at step 0: pick an episode it walks"
        after = env.move_to(0, decision.viewpoint)
        navigable, observation = step_messages(sim.node, step1, after)
        navigable.position = list(navigable.position)[:-1]
        sim.send_pair(navigable, None)
        count = len(after.candidates) + 1
        expect(f"topic /navigable, key '{step1}', field 'position': has {count - 1} entries, expected {count}")
        _, observation = step_messages(sim.node, step1, after)
        observation.data = list(observation.data)[:-1]
        sim.send_pair(None, observation)
        expect(f"topic /observation, key '{step1}', field 'data': has {after.features.size - 1} values")
        _, observation = step_messages(sim.node, step1, after)
        values = list(observation.data)
        values[after.features.shape[1] + 2] = math.nan
        observation.data = values
        sim.send_pair(None, observation)
        expect(f"topic /observation, key '{step1}', field 'data': value at row 1, column 2 is not finite: nan")
        navigable, _ = step_messages(sim.node, step1, after)
        navigable.effort = [0.0] + [math.inf] * (count - 1)
        sim.send_pair(navigable, None)
        expect(f"topic /navigable, key '{step1}', field 'effort': entry 1 is not finite: inf")
        big = np.zeros((messages.Limits.max_candidates + 2, after.features.shape[1]), dtype=np.float32)
        _, oversized = step_messages(sim.node, step1, after, big)
        sim.send_pair(None, oversized)
        expect(
            f"key '{step1}', field 'layout.dim[0].size': {messages.Limits.max_candidates + 1} candidate rows, "
            f"more than max_candidates = {messages.Limits.max_candidates}"
        )
        huge = Float32MultiArray()  # 50 MB: refused from its layout, its values never read
        huge.layout.dim = [
            MultiArrayDimension(label=step1, size=2, stride=12_500_000),
            MultiArrayDimension(label=messages.FEATURE_DIM_LABEL, size=6_250_000, stride=6_250_000),
        ]
        huge.data = np.zeros(12_500_000, dtype=np.float32)
        sim.send_pair(None, huge)
        expect(f"key '{step1}', field 'layout.dim[1].size': 6250000 values per row, more than max_feature_values")
        # A well-formed navigable with features that disagree with it (a foreign publisher's), then the
        # sim's own features: the good half is not spoilt by the bad one.
        navigable, _ = step_messages(sim.node, step1, after)
        _, short = step_messages(sim.node, step1, after, after.features[:-1])
        sim.send_pair(navigable, short)
        expect(
            f"not paired: topic /observation, key '{step1}', field 'layout.dim[0].size': {count - 1} rows, "
            f"but /navigable names {count} actions"
        )
        assert len(sim.chosen) == 1
        sim.send_pair(None, step_messages(sim.node, step1, after)[1])
        sim.spin_until(lambda: len(sim.chosen) == 2, "the answer to the well-formed step 1")
        assert sim.chosen[1] == (step1, stepper.step(after.actions).viewpoint or STOP_NAME)

        # A new episode. The sim's /navigable of step 0 comes first; then a foreign publisher's pair of
        # the same key, whose halves agree but whose features are of another width; then the sim's
        # /observation. The foreign pair is never taken, so the sim's /navigable still pairs.
        second = env.reset([other])[0]
        first_key = f"{other.instr_id}/0"
        sim.announce(other.instr_id, other.instruction)
        expect(f"new episode '{other.instr_id}' (episode {instr_id} interrupted)")
        sim_navigable, sim_observation = step_messages(sim.node, first_key, second)
        sim.send_pair(sim_navigable, None)
        ghosts = [dataclasses.replace(c, viewpoint=f"ghost_{i}") for i, c in enumerate(second.candidates * 2)]
        sim.send_pair(
            navigable_msg(messages.navigable_fields(first_key, ghosts), sim.node.get_clock().now().to_msg()),
            array_msg(messages.flatten_features(first_key, np.eye(len(ghosts) + 1, 4, k=-1, dtype=np.float32))),
        )
        expect(
            f"not paired: key '{first_key}': candidate features have 4 columns, "
            f"the checkpoint's model expects feature_dim = {tiny.cfg.feature_dim}"
        )
        assert len(sim.chosen) == 2
        sim.send_pair(None, sim_observation)
        sim.spin_until(lambda: len(sim.chosen) == 3, "the answer to the well-formed step")
        stepper.start(other.instruction)
        assert sim.chosen[2] == (f"{other.instr_id}/0", stepper.step(second.actions).viewpoint or STOP_NAME)

        # Stale keys: a step answered already, a step not yet due, a step of another episode.
        sim.send_pair(*step_messages(sim.node, f"{other.instr_id}/0", second))
        expect(
            f"dropped key '{other.instr_id}/0': not the awaited step 1 of episode '{other.instr_id}' (answered already)"
        )
        sim.send_pair(*step_messages(sim.node, f"{other.instr_id}/4", second))
        expect(f"dropped key '{other.instr_id}/4': not the awaited step 1 of episode '{other.instr_id}'")
        sim.send_pair(*step_messages(sim.node, f"{instr_id}/2", first))
        expect(
            f"dropped key '{instr_id}/2': of episode '{instr_id}', but the last /episode_instruction "
            f"announced '{other.instr_id}'"
        )
        sim.spin_for(QUIET_PERIOD_S)
        assert len(sim.chosen) == 3 and agent.process.poll() is None
        returncode = agent.interrupt()  # Ctrl-C
    assert_clean_exit(agent, returncode)


@pytest.mark.ros
def test_concurrent_episodes_each_answered_and_a_result_frees_its_slot(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    """Episodes two at a time; a sim ends three at their step limit (a result, no STOP) while one runs on.

    The agent keeps twice concurrent_episodes episodes; the results free the ended ones'
    places, so announcing a fifth does not forget the running one, answered least recently.
    """
    walks = {e.instr_id: len(e.leaderboard) - 1 for e in tiny.reference(PROGRESS).episodes}  # moves
    running = next(e for e in tiny.episodes if walks[e.instr_id] >= 2)
    ended = [e for e in tiny.episodes if e is not running and walks[e.instr_id] >= 1][:3]
    assert len(ended) == 3, "the seed gives too few episodes that move"
    last = next(e for e in tiny.episodes if e is not running and e not in ended)
    chosen = [running, *ended, last]
    env = {e.instr_id: BatchEnv(tiny.world, tiny.store.get) for e in chosen}
    start = {e.instr_id: env[e.instr_id].reset([e])[0] for e in chosen}
    extra = ("-p", "concurrent_episodes:=2", "--log-level", "agent:=debug")  # it says when it has read a result
    with (
        node_process("agent", agent_command(tiny.checkpoint, PROGRESS, *extra), node_env, tmp_path) as agent,
        fake_sim() as sim,
    ):
        agent.wait_log("at most 2 episodes at once")
        agent.wait_log("/chosen_viewpoint advertised", spin=sim.spin)
        result_pub = sim.node.create_publisher(
            String, messages.TOPIC_EPISODE_RESULT, qos_profile(messages.TOPIC_EPISODE_RESULT)
        )
        sim.spin_until(lambda: sim.node.count_publishers(messages.TOPIC_CHOSEN_VIEWPOINT) > 0, "agent discovery")

        def start_episode(episode) -> None:
            sim.announce(episode.instr_id, episode.instruction)
            agent.wait_log(f"new episode '{episode.instr_id}'", spin=sim.spin)

        def answer(episode, step: int, observation: Observation) -> str:
            key = f"{episode.instr_id}/{step}"
            sim.send_pair(*step_messages(sim.node, key, observation))
            sim.spin_until(lambda: any(k == key for k, _ in sim.chosen), f"the answer to {key}")
            return next(v for k, v in sim.chosen if k == key)

        start_episode(running)
        first_move = answer(running, 0, start[running.instr_id])
        for episode in ended:
            start_episode(episode)
            env[episode.instr_id].move_to(0, answer(episode, 0, start[episode.instr_id]))
            trajectory = env[episode.instr_id].trajectories()[episode.instr_id]
            status = episode_messages.STATUS_MAX_STEPS
            result_pub.publish(
                String(
                    data=episode_messages.episode_result_json(episode.instr_id, episode.scan, trajectory, status, None)
                )
            )
            agent.wait_log(f"episode {episode.instr_id!r} ended at the sim", spin=sim.spin)
        start_episode(last)
        answer(running, 1, env[running.instr_id].move_to(0, first_move))
        answer(last, 0, start[last.instr_id])
        returncode = agent.interrupt()
    assert_clean_exit(agent, returncode)
    assert "interrupted" not in agent.log() and "dropped key" not in agent.log()


@pytest.mark.ros
def test_goal_pose_waits_for_the_pose_stamped_like_its_step(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    """/agent_pose comes on its own topic and may arrive after the decision it places.

    Step 0's pose comes first (so the agent learns that poses are stamped like steps); step 1's
    comes only after its answer, while the latest pose the agent holds is a decoy (another
    stamp, another place): step 1's goal must wait for its own pose.
    """
    episode = next(e for e in tiny.reference(GREEDY).episodes if len(e.leaderboard) > 2)
    task = tiny.by_id[episode.instr_id]
    house = tiny.world[task.scan]
    env = BatchEnv(tiny.world, tiny.store.get)
    observations = [env.reset([task])[0]]
    goals: list[np.ndarray] = []
    topic = messages.TOPIC_AGENT_POSE
    with node_process("agent", agent_command(tiny.checkpoint, GREEDY), node_env, tmp_path) as agent, fake_sim() as sim:
        pose_pub = sim.node.create_publisher(PoseStamped, topic, qos_profile(topic))
        sim.node.create_subscription(
            PoseStamped,
            messages.TOPIC_GOAL_POSE,
            lambda m: goals.append(np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])),
            qos_profile(messages.TOPIC_GOAL_POSE),
        )
        agent.wait_log("/chosen_viewpoint advertised", spin=sim.spin)
        sim.spin_until(lambda: sim.node.count_subscribers(topic) > 0, "agent discovery")
        sim.announce(task.instr_id, task.instruction)
        agent.wait_log(f"new episode '{task.instr_id}'", spin=sim.spin)

        def step(number: int, pose_first: bool) -> str:
            key, observation = f"{task.instr_id}/{number}", observations[number]
            stamp = sim.node.get_clock().now().to_msg()
            pose = markers.pose_msg(house.position(observation.viewpoint), observation.heading, stamp)
            navigable, features = step_messages(sim.node, key, observation)
            navigable.header.stamp = stamp
            if pose_first:
                pose_pub.publish(pose)
                sim.spin_for(QUIET_PERIOD_S)
            sim.send_pair(navigable, features)
            sim.spin_until(lambda: any(k == key for k, _ in sim.chosen), f"the answer to {key}")
            if not pose_first:
                sim.spin_for(QUIET_PERIOD_S)
                assert len(goals) == number, f"step {number}'s goal drawn before its pose arrived"
                pose_pub.publish(pose)
            sim.spin_until(lambda: len(goals) > number, f"/goal_pose of step {number}")
            return next(v for k, v in sim.chosen if k == key)

        chosen = [step(0, pose_first=True)]
        observations.append(env.move_to(0, chosen[0]))
        decoy = markers.pose_msg(house.position(chosen[0]) + 25.0, 1.0, sim.node.get_clock().now().to_msg())
        decoy.header.stamp.sec += 100
        pose_pub.publish(decoy)
        chosen.append(step(1, pose_first=False))
        returncode = agent.interrupt()
    assert_clean_exit(agent, returncode)
    assert chosen == [viewpoint for viewpoint, *_ in episode.leaderboard[1:3]]
    for goal, viewpoint in zip(goals, chosen, strict=True):
        assert goal == pytest.approx(house.position(viewpoint), abs=1e-6)


@pytest.mark.ros
def test_with_a_recorder_expected_the_agent_advertises_its_answers_only_once_it_reads_every_topic(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from visualization_msgs.msg import MarkerArray

    with (
        node_process(
            "agent", agent_command(tiny.checkpoint, GREEDY, "-p", "recorders:=1"), node_env, tmp_path
        ) as agent,
        fake_sim() as sim,  # publishes the step topics and reads /progress, /progress_keyed and /text_attention
    ):
        agent.wait_log("ready: checkpoint")
        sim.spin_until(lambda: sim.node.count_subscribers(messages.TOPIC_NAVIGABLE) > 0, "the agent's readers")
        sim.spin_for(RECORDER_ABSENT_S)  # the agent hears the sim, but nobody reads its markers or diagnostics
        assert sim.node.count_publishers(messages.TOPIC_CHOSEN_VIEWPOINT) == 0
        assert "/chosen_viewpoint advertised" not in agent.log()
        for kind, topic in (
            (MarkerArray, messages.TOPIC_CANDIDATE_MARKERS),
            (PoseStamped, messages.TOPIC_GOAL_POSE),
            (DiagnosticArray, messages.TOPIC_DIAGNOSTICS),
            (JointState, messages.TOPIC_PROGRESS_BATCH),
        ):
            sim.node.create_subscription(kind, topic, lambda m: None, qos_profile(topic))
        agent.wait_log("/chosen_viewpoint advertised", spin=sim.spin)
        sim.spin_until(lambda: sim.node.count_publishers(messages.TOPIC_CHOSEN_VIEWPOINT) > 0, "the answers' publisher")
        returncode = agent.interrupt()
    assert_clean_exit(agent, returncode)


@pytest.mark.ros
def test_agent_resets_when_the_sim_is_restarted_mid_episode(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    walked = [e for e in tiny.reference(PROGRESS).episodes if len(e.leaderboard) >= 4]
    assert walked, "the seed gives no episode with three moves"
    instr_id = walked[0].instr_id
    (expected,) = tiny.reference(PROGRESS, [tiny.by_id[instr_id]]).episodes  # a fresh decoder on it alone
    # The sim starts its episode once the agent is there; the delay gives the listening
    # watcher time to discover the sim too, or it could miss the first steps.
    episode_parameters = (
        "-p",
        f'episodes:=["{instr_id}"]',
        "-p",
        f"step_timeout:={LONG_STEP_TIMEOUT_S}",
        "-p",
        "max_steps:=20",
        "-p",
        "start_delay:=3.0",
    )
    with (
        node_process("agent", agent_command(tiny.checkpoint, PROGRESS), node_env, tmp_path) as agent,
        fake_sim(publishing=False) as watcher,
    ):
        with node_process("sim1", sim_command(tiny.root, *episode_parameters), node_env, tmp_path) as sim1:
            watcher.spin_until(lambda: f"{instr_id}/2" in watcher.keys_seen, "step 2 of the first sim's episode")
            sim1.process.send_signal(signal.SIGKILL)  # the sim crashes mid-episode
            sim1.process.wait(timeout=START_TIMEOUT_S)
        watcher.spin_for(KILLED_SIM_DRAIN_S)  # what the killed sim sent just before it died
        assert not watcher.results
        restarted_at = len(watcher.keys_seen)
        with node_process(
            "sim2", sim_command(tiny.root, *episode_parameters, "-p", "exit_when_done:=true"), node_env, tmp_path
        ) as sim2:
            watcher.spin_until(lambda: watcher.results, "the restarted episode's result")
            sim2_code = sim2.process.wait(timeout=START_TIMEOUT_S)
        agent.wait_log(f"new episode '{instr_id}' (episode {instr_id} interrupted)")
        returncode = agent.interrupt()
    assert_clean_exit(agent, returncode)
    assert_clean_exit(sim2, sim2_code)
    (result,) = watcher.results
    assert result["instr_id"] == instr_id and watcher.keys_seen[restarted_at] == f"{instr_id}/0"
    assert [tuple(step) for step in result["trajectory"]] == expected.leaderboard  # a fresh decoder's walk
    assert "dropped key" not in agent.log()


@pytest.mark.ros
def test_bad_parameters_stop_the_node_with_a_reason(
    tiny: TinyAgent, node_env, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "data" / "compact_synthetic.pt"
    monkeypatch.setattr(checkpoint_header, "DEFAULT_CHECKPOINT", missing)
    with pytest.raises(FileNotFoundError, match=f"shipped default checkpoint is missing: {missing}"):
        AgentNodeConfig("", PROGRESS, "cpu", -1, 0).checkpoint_path()
    with pytest.raises(ValueError, match="parameter 'mode' must be one of"):
        AgentNodeConfig("", "beam", "cpu", -1, 0)
    with pytest.raises(ValueError, match="parameter 'max_candidates' must be >= 1"):
        AgentNodeConfig("", PROGRESS, "cpu", -1, 0, max_candidates=0)
    with pytest.raises(ValueError, match="parameter 'rollback_width' must be >= 1"):
        AgentNodeConfig("", "rollback", "cpu", -1, 0, rollback_width=0)
    with pytest.raises(ValueError, match="parameter 'weight_precision' must be '' or one of"):
        AgentNodeConfig("", PROGRESS, "cpu", -1, 0, weight_precision="bfloat16")
    stepper, _, summary = load_stepper(
        AgentNodeConfig(str(tiny.checkpoint), PROGRESS, "cpu", -1, 0, weight_precision="int8")
    )
    assert stepper.cache.precision == "int8" and "int8 weights" in summary

    with node_process("agent", agent_command(tmp_path / "nothing.pt", PROGRESS), node_env, tmp_path) as agent:
        code = agent.process.wait(timeout=START_TIMEOUT_S)
    assert code == node_main.EXIT_CONFIG_ERROR
    assert f"agent: error: parameter 'checkpoint': no such file: {tmp_path / 'nothing.pt'}" in agent.log()
    assert "Traceback" not in agent.log()


@pytest.mark.ros
def test_step_batches_are_answered_whole_and_a_bad_batch_or_step_is_refused_alone(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    """A batch with a broken layout is dropped whole, a malformed or unannounced step alone; the
    steps that remain are answered in one /chosen_batch under the batch key, with their progress."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import PointCloud2

    (a, b), env = tiny.episodes[:2], BatchEnv(tiny.world, tiny.store.get)
    steps = {}
    for episode in (a, b):
        observation = env.reset([episode])[0]
        steps[f"{episode.instr_id}/0"] = ActionSet.from_candidates(observation.candidates, observation.features)

    def batch(batch_key: str, chosen: dict[str, ActionSet]) -> tuple[DiagnosticStatus, PointCloud2]:
        return batch_msgs(batch_messages.StepBatch(batch_key, tuple(chosen.items())), Time())

    with (
        node_process(
            "agent", agent_command(tiny.checkpoint, PROGRESS, "-p", "concurrent_episodes:=2"), node_env, tmp_path
        ) as agent,
        fake_sim() as sim,
    ):
        node, answers, progress = sim.node, {}, {}
        names_pub = node.create_publisher(
            DiagnosticStatus, messages.TOPIC_NAVIGABLE_BATCH, qos_profile(messages.TOPIC_NAVIGABLE_BATCH)
        )
        cloud_pub = node.create_publisher(
            PointCloud2, messages.TOPIC_OBSERVATION_BATCH, qos_profile(messages.TOPIC_OBSERVATION_BATCH)
        )
        node.create_subscription(
            DiagnosticStatus,
            messages.TOPIC_CHOSEN_BATCH,
            lambda m: answers.setdefault(m.name, [(v.key, v.value) for v in m.values]),
            qos_profile(messages.TOPIC_CHOSEN_BATCH),
        )
        node.create_subscription(
            JointState,
            messages.TOPIC_PROGRESS_BATCH,
            lambda m: progress.setdefault(m.header.frame_id, list(zip(m.name, m.position, strict=True))),
            qos_profile(messages.TOPIC_PROGRESS_BATCH),
        )
        agent.wait_log("/chosen_viewpoint advertised", spin=sim.spin)
        sim.spin_until(lambda: node.count_publishers(messages.TOPIC_CHOSEN_BATCH) > 0, "the agent's answers")
        for episode in (a, b):
            sim.announce(episode.instr_id, episode.instruction)
        agent.wait_log(f"new episode '{b.instr_id}'", spin=sim.spin)

        names, cloud = batch("1@fake", steps)
        cloud.fields[3].datatype = 8  # features as float64: not the layout
        names_pub.publish(names)
        cloud_pub.publish(cloud)
        agent.wait_log("dropped step batch: topic /observation_batch", spin=sim.spin)

        key_a, key_b = f"{a.instr_id}/0", f"{b.instr_id}/0"
        names, cloud = batch("2@fake", steps)
        for value in names.values:
            if value.key == key_b and value.value != STOP_NAME:
                value.value = next(v.value for v in names.values if v.key == key_b and v.value != STOP_NAME)
        names_pub.publish(names)  # step b names one viewpoint twice: refused alone
        cloud_pub.publish(cloud)
        sim.spin_until(lambda: "2@fake" in answers and "2@fake" in progress, "the answer to batch 2@fake")
        assert [key for key, _ in answers["2@fake"]] == [key_a]
        assert answers["2@fake"][0][1] in steps[key_a].names
        assert "appears more than once" in agent.log()

        names, cloud = batch("3@fake", {key_b: steps[key_b], "never_announced/0": steps[key_a]})
        names_pub.publish(names)
        cloud_pub.publish(cloud)  # the unannounced step is held, then the batch is answered without it
        sim.spin_until(lambda: "3@fake" in answers and "3@fake" in progress, "the answer to batch 3@fake")
        assert [key for key, _ in answers["3@fake"]] == [key_b]
        for batch_key in ("2@fake", "3@fake"):
            assert [key for key, _ in progress[batch_key]] == [key for key, _ in answers[batch_key]]
            assert all(0.0 <= value <= 1.0 for _, value in progress[batch_key])
        assert "1@fake" not in answers and not sim.chosen  # nothing on the per-step topics
        assert agent.process.poll() is None
        returncode = agent.interrupt()
    assert_clean_exit(agent, returncode)
