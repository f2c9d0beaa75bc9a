"""The sim node as a process over real DDS, driven by a scripted rclpy client.

The sim runs as a child process (``python -m selfmon_ros.sim_node`` with
``config/sim.yaml`` and overrides) on a tiny generated dataset; the client lives in this
process on its own rclpy context and plays the agent: an oracle that answers every step
with the next hop of the shortest path, a silent agent, one that sends bad choices, and a
human who publishes an instruction. What the sim publishes is checked against graph_sim
run in-process on the same data. The feature sources computed from the graphs (geometry,
orientation) are checked on the hand-made dataset of ``tests/fixtures.py``, whose view
geometry is known.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float32MultiArray, String
from visualization_msgs.msg import MarkerArray

import fixtures
from agent_processes import NodeProcess, node_process, ros_node
from graph_sim import formats, metrics
from graph_sim.baselines import oracle_path
from graph_sim.dataset import DatasetPaths
from graph_sim.env import BatchEnv
from graph_sim.features import GEOMETRY_DIM, FeatureStore, geometry_panoramas
from graph_sim.panorama import ORIENTATION_DIM, navigable, orientation_features
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import Scan
from selfmon_ros import episode_messages, messages
from selfmon_ros.messages import STOP_NAME, NavigableFields
from selfmon_ros.ros_messages import batch_from_msgs, features_from_msg, navigable_from_msg, qos_profile

TINY_CONFIG = SyntheticConfig(
    scale=0.05, dim=16, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=3
)
SPLIT = "val_unseen"
START_TIMEOUT_S = 30.0  # process start + discovery on a loaded 2-core machine
RUN_TIMEOUT_S = 40.0
SPIN_PERIOD_S = 0.02
EXIT_TIMEOUT_S = 10.0
EXIT_GRACE_S = 2.0  # after the sim exits, how long its last messages may take to arrive
LONG_STEP_TIMEOUT_S = 20.0  # a step that must not time out while the test works
SHORT_STEP_TIMEOUT_S = 2.0
# The step's timer starts when the sim publishes it, a moment before this test receives it.
STEP_DELIVERY_ALLOWANCE_S = 0.5
TIMEOUT_SLACK_S = 5.0  # tick period, scheduling and delivery of the result on a loaded machine
HUMAN_INSTRUCTION = "walk into the kitchen"


# ----------------------------------------------------------------------------- fixtures


@dataclass
class TinyDataset:
    root: Path
    world: object
    episodes: dict[str, formats.InstructionEpisode]
    store: FeatureStore

    def first_episode(self) -> tuple[str, formats.InstructionEpisode, Scan]:
        """The id of the sim's first episode, the episode and its scan."""
        instr_id = next(iter(self.episodes))
        episode = self.episodes[instr_id]
        return instr_id, episode, self.world[episode.scan]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TinyDataset]:
    root = tmp_path_factory.mktemp("sim_dataset")
    generate(root, TINY_CONFIG, progress=False)
    paths = DatasetPaths(root / "connectivity", (root / f"R2R_{SPLIT}.json",), root / "features.tsv")
    items = formats.expand_instructions(paths.load_episodes())
    store = paths.open_features()
    yield TinyDataset(root, paths.load_world(items), {e.instr_id: e for e in items}, store)
    store.close()


@pytest.fixture
def sim_env(ros_env: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return dict(ros_env, SELFMON_CACHE_DIR=str(tmp_path / "graph_cache"))


SimProcess = NodeProcess  # the sim as a child process; its log holds stdout and stderr


def running_sim(repo_root: Path, environment: dict[str, str], log_dir: Path, dataset: Path, **parameters: object):
    """The sim node as a child process; whatever happens, it is gone afterwards."""
    command = [
        sys.executable,
        "-m",
        "selfmon_ros.sim_node",
        "--ros-args",
        "--params-file",
        str(repo_root / "config" / "sim.yaml"),
        "-p",
        f"dataset_dir:={dataset}",
    ]
    for name, value in parameters.items():
        text = json.dumps(value) if isinstance(value, (list, bool)) else str(value)
        command += ["-p", f"{name}:={text}"]
    return node_process("sim", command, environment, log_dir, cwd=repo_root)


@dataclass
class Step:
    navigable: NavigableFields
    features: np.ndarray
    received_at: float


@dataclass
class Client:
    """The agent side: every sim topic recorded, choices and instructions sent on demand."""

    context: rclpy.Context
    node: rclpy.node.Node
    executor: SingleThreadedExecutor
    chosen: rclpy.publisher.Publisher
    instruction: rclpy.publisher.Publisher
    navigable: dict[str, NavigableFields] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict)
    arrival: dict[str, float] = field(default_factory=dict)
    results: list[dict] = field(default_factory=list)
    result_times: list[float] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    instructions: list[tuple[str, str]] = field(default_factory=list)  # /episode_instruction (key, value)
    last_key: str = ""  # of the latest /navigable: the step a person answers by hand
    sim: SimProcess | None = None  # fail fast, with its stderr, if it dies

    def spin_until(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        exited = False
        while not condition():
            now = time.monotonic()
            if self.sim is not None and not exited and self.sim.process.poll() is not None:
                exited, deadline = True, min(deadline, now + EXIT_GRACE_S)  # what it sent may still arrive
            if now > deadline:
                cause = (
                    f"the sim exited with {self.sim.process.returncode}:\n{self.sim.log()}"
                    if exited
                    else f"after {timeout_s} s; status lines: {self.statuses}"
                )
                raise AssertionError(f"no {what}: {cause}")
            self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)

    def step(self, key: str, since: float = 0.0) -> Step | None:
        """Both halves of ``key``, if both arrived after ``since`` (a restarted episode reuses keys)."""
        if key in self.navigable and key in self.features:
            received_at = max(self.arrival[key + "#n"], self.arrival[key + "#f"])
            if min(self.arrival[key + "#n"], self.arrival[key + "#f"]) > since:
                return Step(self.navigable[key], self.features[key], received_at)
        return None

    def wait_step(self, key: str, since: float = 0.0, timeout_s: float = START_TIMEOUT_S) -> Step:
        self.spin_until(lambda: self.step(key, since) is not None, timeout_s, f"both halves of step {key}")
        step = self.step(key, since)
        assert step is not None
        return step

    def choose(self, text: str, key: str | None = None) -> None:
        """Answer ``key`` (default: the latest /navigable's, as a person driving by hand does)."""
        self.chosen.publish(KeyValue(key=self.last_key if key is None else key, value=text))

    def wait_status(self, prefix: str, timeout_s: float = RUN_TIMEOUT_S) -> str:
        def found() -> str | None:
            return next((s for s in self.statuses if s.startswith(prefix)), None)

        self.spin_until(lambda: found() is not None, timeout_s, f"a /sim_status line starting {prefix!r}")
        line = found()
        assert line is not None
        self.statuses.remove(line)
        return line


@contextmanager
def agent_client(sim: SimProcess) -> Iterator[Client]:
    with ros_node("sim_test_client") as (node, executor):
        yield make_client(node, executor, sim)


def make_client(node: rclpy.node.Node, executor: SingleThreadedExecutor, sim: SimProcess) -> Client:
    """The agent side's publishers and recording subscriptions on ``node``."""
    client = Client(
        node.context,
        node,
        executor,
        chosen=node.create_publisher(
            KeyValue, messages.TOPIC_CHOSEN_VIEWPOINT, qos_profile(messages.TOPIC_CHOSEN_VIEWPOINT)
        ),
        # rclpy's default QoS (reliable, volatile, depth 10) is what a plain `ros2 topic pub` offers.
        instruction=node.create_publisher(String, messages.TOPIC_INSTRUCTION, 10),
        sim=sim,
    )

    def on_navigable(message: JointState) -> None:
        fields = navigable_from_msg(message)
        client.navigable[fields.key] = fields
        client.last_key = fields.key
        client.arrival[fields.key + "#n"] = time.monotonic()

    def on_observation(message: Float32MultiArray) -> None:
        key, matrix = features_from_msg(message)
        client.features[key] = matrix
        client.arrival[key + "#f"] = time.monotonic()

    def on_result(message: String) -> None:
        client.results.append(episode_messages.parse_episode_result(message.data))
        client.result_times.append(time.monotonic())

    node.create_subscription(JointState, messages.TOPIC_NAVIGABLE, on_navigable, qos_profile(messages.TOPIC_NAVIGABLE))
    node.create_subscription(
        Float32MultiArray, messages.TOPIC_OBSERVATION, on_observation, qos_profile(messages.TOPIC_OBSERVATION)
    )
    node.create_subscription(
        String, messages.TOPIC_EPISODE_RESULT, on_result, qos_profile(messages.TOPIC_EPISODE_RESULT)
    )
    node.create_subscription(
        String,
        messages.TOPIC_SIM_STATUS,
        lambda m: client.statuses.append(m.data),
        qos_profile(messages.TOPIC_SIM_STATUS),
    )
    node.create_subscription(
        KeyValue,
        messages.TOPIC_EPISODE_INSTRUCTION,
        lambda m: client.instructions.append((m.key, m.value)),
        qos_profile(messages.TOPIC_EPISODE_INSTRUCTION),
    )
    return client


def oracle_reply(tiny: TinyDataset, key: str, here: str) -> str:
    """Next hop of the shortest path from ``here`` to the episode's goal, or STOP there."""
    instr_id, _ = messages.parse_key(key, "test", "key")
    goal = tiny.episodes[instr_id].path[-1]
    return STOP_NAME if here == goal else tiny.world[tiny.episodes[instr_id].scan].next_step(here, goal)


def play_oracle(
    client: Client, tiny: TinyDataset, instr_id: str, start: str, first_step: int = 0, since: float = 0.0
) -> list[str]:
    """Answer every step of one episode from ``first_step`` on with the oracle until it stops; the keys seen.

    Only observations received after ``since`` count.
    """
    here, step, keys = start, first_step, []
    while True:
        key = messages.make_key(instr_id, step)
        observed = client.wait_step(key, since)
        keys.append(key)
        reply = oracle_reply(tiny, key, here)
        assert reply in observed.navigable.names, (key, reply, observed.navigable.names)
        client.choose(reply, key)
        if reply == STOP_NAME:
            return keys
        here, step = reply, step + 1


def assert_clean_exit(sim: SimProcess, returncode: int) -> None:
    stderr = sim.log()
    assert returncode == 0, stderr
    assert "Traceback" not in stderr, stderr


# -------------------------------------------------------------------------------- tests


@pytest.mark.ros
def test_oracle_agent_succeeds_everywhere_and_results_match_graph_sim(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    expected_ids = list(tiny.episodes)
    with (
        running_sim(
            repo_root, sim_env, tmp_path, tiny.root, exit_when_done=True, step_timeout=LONG_STEP_TIMEOUT_S
        ) as sim,
        agent_client(sim) as client,
    ):
        for instr_id in expected_ids:
            play_oracle(client, tiny, instr_id, tiny.episodes[instr_id].path[0])
        client.spin_until(lambda: len(client.results) == len(expected_ids), RUN_TIMEOUT_S, "every result")
        returncode = sim.process.wait(timeout=EXIT_TIMEOUT_S)  # exit_when_done
    assert_clean_exit(sim, returncode)
    assert f"all {len(expected_ids)} episodes done" in sim.log()
    assert [r["instr_id"] for r in client.results] == expected_ids
    last = tiny.episodes[expected_ids[-1]]
    assert client.instructions[-1] == (last.instr_id, last.instruction)  # transient-local, latest

    env = BatchEnv(tiny.world, tiny.store.get, max_steps=20)
    for result in client.results:
        episode = tiny.episodes[result["instr_id"]]
        assert result["status"] == episode_messages.STATUS_STOPPED
        assert result["scan"] == episode.scan
        assert [tuple(step) for step in result["trajectory"]] == oracle_path(tiny.world, episode)
        viewpoints = [step[0] for step in result["trajectory"]]
        expected = metrics.episode_metrics(viewpoints, episode.path, tiny.world.distance_fn(episode.scan))
        assert result["metrics"] == expected.as_dict()
        assert result["metrics"]["success"] == 1.0
        # Every step's two halves are exactly graph_sim's observation at that pose.
        observation = env.reset([episode])[0]
        for step, _viewpoint in enumerate(viewpoints):
            key = messages.make_key(episode.instr_id, step)
            assert client.navigable[key].viewpoints == tuple(c.viewpoint for c in observation.candidates)
            np.testing.assert_array_equal(
                client.navigable[key].actions.rel_headings[1:], [c.rel_heading for c in observation.candidates]
            )
            np.testing.assert_array_equal(client.features[key], observation.features)
            if step + 1 < len(viewpoints):
                observation = env.move_to(0, viewpoints[step + 1])


@pytest.mark.ros
def test_bad_choices_are_rejected_with_a_reason_and_the_episode_goes_on(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    instr_id, episode, scan = tiny.first_episode()
    start, goal = episode.path[0], episode.path[-1]
    with (
        running_sim(
            repo_root, sim_env, tmp_path, tiny.root, episodes=[instr_id], step_timeout=LONG_STEP_TIMEOUT_S
        ) as sim,
        agent_client(sim) as client,
    ):
        first = client.wait_step(f"{instr_id}/0")
        far = next(v for v in scan.viewpoints if v != start and v not in first.navigable.names)
        rejections = {
            far: "is not navigable from",
            "no_such_viewpoint": "is unknown: not a viewpoint of scan",
            "two words": "field 'value': expected one viewpoint id",
            "   ": "field 'value': empty",
        }
        for choice, reason in rejections.items():
            client.choose(choice)
            line = client.wait_status(f"{episode_messages.EVENT_REJECTED} {instr_id}/0:")
            assert reason in line, line
            assert sim.process.poll() is None, sim.log()

        hop = scan.next_step(start, goal)
        client.choose(f" {hop}\n")  # surrounding blanks are tolerated
        second = client.wait_step(f"{instr_id}/1")
        # Answers to another step change nothing: the step already answered, another episode, no key.
        onward = scan.next_step(hop, goal) if hop != goal else STOP_NAME
        for key in (f"{instr_id}/0", "other_episode/1", f"{instr_id}/2"):
            client.choose(onward, key)
            line = client.wait_status(f"{episode_messages.EVENT_REJECTED} {instr_id}/1:")
            assert f"for key '{key}' is stale or foreign: the step awaiting a choice is '{instr_id}/1'" in line
        client.choose(onward, "")
        assert "field 'key': expected '<instr_id>/<step>'" in client.wait_status(
            f"{episode_messages.EVENT_REJECTED} {instr_id}/1:"
        )
        assert f"{instr_id}/2" not in client.navigable and not client.results
        client.choose(hop)  # offered at step 0, but that is where the agent now stands
        assert "is where the agent stands" in client.wait_status(f"{episode_messages.EVENT_REJECTED} {instr_id}/1:")
        stale = next((v for v in first.navigable.viewpoints if v not in second.navigable.names and v != hop), None)
        if stale is not None:
            client.choose(stale)
            assert "is stale: it was navigable at step 0" in client.wait_status(
                f"{episode_messages.EVENT_REJECTED} {instr_id}/1:"
            )

        keys = play_oracle(client, tiny, instr_id, hop, first_step=1)
        client.spin_until(lambda: len(client.results) == 1, RUN_TIMEOUT_S, "the result")
        client.choose(hop, keys[-1])  # nothing awaits a choice any more
        assert "is stale: no step awaits a choice" in client.wait_status(f"{episode_messages.EVENT_REJECTED} idle:")
        assert sim.process.poll() is None, sim.log()
        returncode = sim.interrupt()
    assert_clean_exit(sim, returncode)
    assert client.results[0]["status"] == episode_messages.STATUS_STOPPED
    assert client.results[0]["metrics"]["success"] == 1.0
    assert len(client.results[0]["trajectory"]) == len(keys) + 1  # start, the first hop, one move per later step


@pytest.mark.ros
def test_step_batches_carry_graph_sims_steps_and_only_answers_to_this_sims_batch_move(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    """Three episodes at once in step batches, answered by an oracle: every step is graph_sim's, and a
    foreign batch key, a step not in the batch and a bad viewpoint are refused without a move."""
    expected_ids = list(tiny.episodes)
    batches: dict[str, dict[str, object]] = {}
    with (
        running_sim(
            repo_root,
            sim_env,
            tmp_path,
            tiny.root,
            exit_when_done=True,
            step_timeout=LONG_STEP_TIMEOUT_S,
            concurrent_episodes=3,
            step_batches=True,
        ) as sim,
        agent_client(sim) as client,
    ):
        node = client.node
        answer = node.create_publisher(
            DiagnosticStatus, messages.TOPIC_CHOSEN_BATCH, qos_profile(messages.TOPIC_CHOSEN_BATCH)
        )
        for topic, kind, key_of in (
            (messages.TOPIC_NAVIGABLE_BATCH, DiagnosticStatus, lambda m: m.name),
            (messages.TOPIC_OBSERVATION_BATCH, PointCloud2, lambda m: m.header.frame_id),
        ):
            node.create_subscription(
                kind,
                topic,
                lambda m, t=topic, k=key_of: batches.setdefault(k(m), {}).__setitem__(t, m),
                qos_profile(topic),
            )
        here = {instr_id: tiny.episodes[instr_id].path[0] for instr_id in expected_ids}
        env = BatchEnv(tiny.world, tiny.store.get, max_steps=20)
        answered: set[str] = set()
        first = True
        while len(client.results) < len(expected_ids):
            client.spin_until(
                lambda: (
                    any(len(b) == 2 and k not in answered for k, b in batches.items())
                    or len(client.results) == len(expected_ids)
                ),
                RUN_TIMEOUT_S,
                "a step batch",
            )
            for batch_key, halves in list(batches.items()):
                if len(halves) < 2 or batch_key in answered:
                    continue
                steps = batch_from_msgs(
                    halves[messages.TOPIC_NAVIGABLE_BATCH], halves[messages.TOPIC_OBSERVATION_BATCH]
                )
                choices = []
                for key, actions in steps:
                    instr_id, step = messages.parse_key(key, "test", "key")
                    episode = tiny.episodes[instr_id]
                    observation = env.reset([episode])[0]
                    for viewpoint in [s[0] for s in oracle_path(tiny.world, episode)][1 : step + 1]:
                        observation = env.move_to(0, viewpoint)
                    assert actions.viewpoints == tuple(c.viewpoint for c in observation.candidates), key
                    np.testing.assert_array_equal(actions.features, observation.features)
                    choices.append(KeyValue(key=key, value=oracle_reply(tiny, key, here[instr_id])))
                if first:  # refusals first: none of them moves an agent
                    first, key = False, choices[0].key
                    answer.publish(DiagnosticStatus(name="1@another-sim", values=choices))
                    assert "not a batch of this sim" in client.wait_status(f"{episode_messages.EVENT_REJECTED} batch:")
                    answer.publish(DiagnosticStatus(name=batch_key, values=[KeyValue(key="other/0", value="x")]))
                    assert "not a step of batch" in client.wait_status(f"{episode_messages.EVENT_REJECTED} other/0:")
                    answer.publish(DiagnosticStatus(name=batch_key, values=[KeyValue(key=key, value="nowhere")]))
                    assert "is unknown" in client.wait_status(f"{episode_messages.EVENT_REJECTED} {key}:")
                    # The step an answer moves to is in no batch yet: the same message cannot answer it.
                    instr_id, step = messages.parse_key(key, "test", "key")
                    ahead = KeyValue(key=messages.make_key(instr_id, step + 1), value=STOP_NAME)
                    answer.publish(DiagnosticStatus(name=batch_key, values=[*choices, ahead]))
                    line = client.wait_status(f"{episode_messages.EVENT_REJECTED} {ahead.key}:")
                    assert "not a step of batch" in line
                else:
                    answer.publish(DiagnosticStatus(name=batch_key, values=choices))
                answered.add(batch_key)
                for choice in choices:
                    instr_id, _ = messages.parse_key(choice.key, "test", "key")
                    here[instr_id] = here[instr_id] if choice.value == STOP_NAME else choice.value
        returncode = sim.process.wait(timeout=EXIT_TIMEOUT_S)
    assert_clean_exit(sim, returncode)
    assert sorted(r["instr_id"] for r in client.results) == sorted(expected_ids)
    assert all(r["metrics"]["success"] == 1.0 for r in client.results)
    assert not client.navigable  # no per-step /navigable in batch mode
    steps_per_batch = [len({v.key for v in b[messages.TOPIC_NAVIGABLE_BATCH].values}) for b in batches.values()]
    assert max(steps_per_batch) > 1  # the episodes ran at once, their steps in one batch


@pytest.mark.ros
def test_silent_agent_times_out_within_step_timeout_and_the_next_episode_starts(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    silent_id, next_id = list(tiny.episodes)[:2]
    with (
        running_sim(
            repo_root, sim_env, tmp_path, tiny.root, episodes=[silent_id, next_id], step_timeout=SHORT_STEP_TIMEOUT_S
        ) as sim,
        agent_client(sim) as client,
    ):
        step = client.wait_step(f"{silent_id}/0")
        client.spin_until(lambda: bool(client.results), SHORT_STEP_TIMEOUT_S + TIMEOUT_SLACK_S, "the timeout result")
        waited = client.result_times[0] - step.received_at
        assert client.wait_status(f"{episode_messages.EVENT_TIMEOUT} {silent_id}/0:")
        client.wait_step(f"{next_id}/0")
        returncode = sim.interrupt()  # Ctrl-C while a step awaits the agent
    assert_clean_exit(sim, returncode)
    result = client.results[0]
    assert result["status"] == episode_messages.STATUS_TIMEOUT
    assert SHORT_STEP_TIMEOUT_S - STEP_DELIVERY_ALLOWANCE_S < waited < SHORT_STEP_TIMEOUT_S + TIMEOUT_SLACK_S
    assert result["trajectory"] == [[tiny.episodes[silent_id].path[0], tiny.episodes[silent_id].heading, 0.0]]
    assert result["metrics"]["success"] == 0.0 and result["metrics"]["spl"] == 0.0  # recorded as failed
    assert len(client.results) == 1  # the interrupted second episode has no result


@pytest.mark.ros
def test_a_sim_told_of_a_recorder_starts_only_once_the_recorder_reads_every_topic(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    """evaluate's sim waits for its recorder: volatile messages sent before a reader matches are lost to it."""
    first = next(iter(tiny.episodes))
    with (
        running_sim(repo_root, sim_env, tmp_path, tiny.root, episodes=[first], recorders=1) as sim,
        agent_client(sim) as client,
    ):
        waiting = f"{episode_messages.EVENT_WAITING} recorder:"  # logged; on /sim_status before any reader matched
        sim.wait_log(waiting, spin=lambda: client.executor.spin_once(timeout_sec=SPIN_PERIOD_S))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            client.executor.spin_once(timeout_sec=SPIN_PERIOD_S)
        assert not client.navigable, "a step went out before the recorder read every topic"
        recorded: list[str] = []
        sim_topics = (  # what a recorder reads of the sim
            (JointState, messages.TOPIC_NAVIGABLE),
            (Float32MultiArray, messages.TOPIC_OBSERVATION),
            (KeyValue, messages.TOPIC_EPISODE_INSTRUCTION),
            (String, messages.TOPIC_EPISODE_RESULT),
            (String, messages.TOPIC_SIM_STATUS),
            (MarkerArray, messages.TOPIC_HOUSE_MARKERS),
            (PoseStamped, messages.TOPIC_AGENT_POSE),
            (PathMsg, messages.TOPIC_AGENT_PATH),
        )
        for kind, topic in sim_topics:
            client.node.create_subscription(kind, topic, lambda _m, t=topic: recorded.append(t), qos_profile(topic))
        client.wait_step(f"{first}/0")
        # Matched on the sim's side first: the recorder's readers get step 0 when they match too.
        wanted = {messages.TOPIC_NAVIGABLE, messages.TOPIC_OBSERVATION, messages.TOPIC_AGENT_PATH}
        client.spin_until(lambda: wanted <= set(recorded), START_TIMEOUT_S, f"step 0 on {sorted(wanted)}")
        returncode = sim.interrupt()
    assert_clean_exit(sim, returncode)


@pytest.mark.ros
def test_human_instruction_starts_a_free_episode_where_the_agent_stands(
    tiny: TinyDataset, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    instr_id, episode, scan = tiny.first_episode()
    hop = scan.next_step(episode.path[0], episode.path[-1])
    with (
        running_sim(
            repo_root, sim_env, tmp_path, tiny.root, episodes=[instr_id], step_timeout=LONG_STEP_TIMEOUT_S
        ) as sim,
        agent_client(sim) as client,
    ):
        client.wait_step(f"{instr_id}/0")
        client.choose(hop)
        client.wait_step(f"{instr_id}/1")
        assert not any(key.startswith("free_") for key in client.navigable)  # its own instruction is no human's

        client.instruction.publish(String(data="walk " * 200_000))  # 1 MB: refused, quoted, nothing changes
        refused = client.wait_status(f"{episode_messages.EVENT_REJECTED} instruction:")
        assert "1000000 characters, more than the limit of 5000" in refused and len(refused) < 500, refused[:600]
        assert not any(key.startswith("free_") for key in client.navigable)
        client.instruction.publish(String(data=HUMAN_INSTRUCTION))
        assert "restarts after the free episode" in client.wait_status(
            f"{episode_messages.EVENT_INTERRUPTED} {instr_id}:"
        )
        free = client.wait_step("free_1/0")
        assert client.instructions[-1] == ("free_1", HUMAN_INSTRUCTION)  # announced under the free episode's id
        heading = next(c.heading for c in navigable(scan, episode.path[0], episode.heading) if c.viewpoint == hop)
        assert free.navigable.viewpoints == tuple(c.viewpoint for c in navigable(scan, hop, heading))
        stopped_free_at = time.monotonic()
        client.choose(STOP_NAME)
        client.spin_until(lambda: bool(client.results), RUN_TIMEOUT_S, "the free episode's result")

        # The interrupted episode again, from its start and with the same keys.
        play_oracle(client, tiny, instr_id, episode.path[0], since=stopped_free_at)
        client.spin_until(lambda: len(client.results) == 2, RUN_TIMEOUT_S, "the restarted episode's result")
        assert client.wait_status(f"{episode_messages.EVENT_SUMMARY} all: 1 episodes")
        returncode = sim.interrupt()
    assert_clean_exit(sim, returncode)
    free_result, dataset_result = client.results
    assert free_result == {
        "instr_id": "free_1",
        "scan": episode.scan,
        "trajectory": [[hop, heading, 0.0]],
        "status": episode_messages.STATUS_STOPPED,
    }  # no reference path: no metrics
    assert dataset_result["instr_id"] == instr_id and dataset_result["metrics"]["success"] == 1.0
    assert dataset_result["trajectory"][0][0] == episode.path[0]


# ------------------------------------------------- feature sources computed from the graphs

# corridor: a0 -> a1 -> a2 -> a3, two moves of which the test walks (a1 has two neighbours).
HAND_MADE_EPISODE = fixtures.episode(7, fixtures.CORRIDOR, ["a0", "a1", "a2", "a3"], heading=0.3)
HAND_MADE_ID = "7_0"


@pytest.fixture(scope="module")
def hand_made(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture layouts on disk, with a D = 4 features.tsv that computed sources must not read."""
    return fixtures.write_dataset(tmp_path_factory.mktemp("hand_made"), {SPLIT: [HAND_MADE_EPISODE]})


def walk_two_steps(client: Client) -> list[tuple[str, float, Step]]:
    """Steps 0 and 1 of the hand-made episode (the first move is the oracle's): (viewpoint, heading, step)."""
    scan = fixtures.make_scan(fixtures.CORRIDOR)
    first = client.wait_step(f"{HAND_MADE_ID}/0")
    assert first.navigable.names == (STOP_NAME, "a1")
    client.choose("a1")
    second = client.wait_step(f"{HAND_MADE_ID}/1")
    heading = next(c.heading for c in navigable(scan, "a0", HAND_MADE_EPISODE.heading) if c.viewpoint == "a1")
    return [("a0", HAND_MADE_EPISODE.heading, first), ("a1", heading, second)]


def walk_two_steps_with(
    repo_root: Path, sim_env: dict[str, str], tmp_path: Path, hand_made: Path, feature_source: str
) -> tuple[SimProcess, list[tuple[str, float, Step]]]:
    """:func:`walk_two_steps` with a sim on ``feature_source``, then Ctrl-C: it must exit cleanly."""
    with (
        running_sim(
            repo_root, sim_env, tmp_path, hand_made, feature_source=feature_source, step_timeout=LONG_STEP_TIMEOUT_S
        ) as sim,
        agent_client(sim) as client,
    ):
        steps = walk_two_steps(client)
        returncode = sim.interrupt()
    assert_clean_exit(sim, returncode)
    return sim, steps


def expected_orientation(viewpoint: str, heading: float) -> tuple[list[str], list[int], np.ndarray]:
    """The candidates' ids, views and orientation codes, from graph_sim in-process."""
    candidates = navigable(fixtures.make_scan(fixtures.CORRIDOR), viewpoint, heading)
    codes = orientation_features(
        np.array([c.rel_heading for c in candidates]), np.array([c.rel_elevation for c in candidates])
    )
    return [c.viewpoint for c in candidates], [c.view_index for c in candidates], codes


@pytest.mark.ros
def test_geometry_features_are_served_as_rows_of_18_plus_128(
    hand_made: Path, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    panoramas = geometry_panoramas(fixtures.CORRIDOR, fixtures.layout_records(fixtures.CORRIDOR))
    sim, steps = walk_two_steps_with(repo_root, sim_env, tmp_path, hand_made, "geometry")
    assert "geometry features D = 18 computed from the graphs" in sim.log()
    for viewpoint, heading, step in steps:
        ids, views, codes = expected_orientation(viewpoint, heading)
        assert step.navigable.viewpoints == tuple(ids)
        assert step.features.shape == (1 + len(ids), GEOMETRY_DIM + ORIENTATION_DIM) == (1 + len(ids), 146)
        assert not step.features[0].any()  # STOP
        panorama = panoramas[(fixtures.CORRIDOR, viewpoint)]
        assert panorama[views].any()  # a neighbour is visible in its own view: the check can fail
        np.testing.assert_array_equal(step.features[1:, :GEOMETRY_DIM], panorama[views])
        np.testing.assert_array_equal(step.features[1:, GEOMETRY_DIM:], codes)


@pytest.mark.ros
def test_orientation_features_are_served_as_rows_of_128(
    hand_made: Path, repo_root: Path, sim_env: dict[str, str], tmp_path: Path
) -> None:
    _, steps = walk_two_steps_with(repo_root, sim_env, tmp_path, hand_made, "orientation")
    for viewpoint, heading, step in steps:
        ids, _, codes = expected_orientation(viewpoint, heading)
        assert step.features.shape == (1 + len(ids), ORIENTATION_DIM)
        np.testing.assert_array_equal(step.features[1:], codes)


# ------------------------------------------------------------------ bad parameters at start


@pytest.fixture(scope="module")
def tiny_root(tiny: TinyDataset) -> Path:
    return tiny.root


@pytest.mark.ros
@pytest.mark.parametrize(
    ("dataset", "parameters", "expected"),
    [
        pytest.param(
            "tiny_root",
            {"feature_dim": TINY_CONFIG.dim + 1},
            ["features.tsv", "feature_dim", f"D = {TINY_CONFIG.dim}"],
            id="feature_dim",
        ),
        pytest.param(
            "tiny_root",
            {"episodes": ["no_such_episode_0"]},
            ["parameter 'episodes'", "no_such_episode_0", "R2R_val_unseen.json"],
            id="unknown_episode",
        ),
        pytest.param("tiny_root", {"step_timeout": 0.0}, ["parameter 'step_timeout' must be > 0"], id="bad_timeout"),
        # Feature sources computed from the graphs, on the hand-made dataset.
        pytest.param(
            "hand_made",
            {"feature_source": "resnet"},
            ["parameter 'feature_source'", "'resnet'", "geometry"],
            id="unknown_source",
        ),
        pytest.param(
            "hand_made",
            {"feature_source": "geometry", "features_file": "/x/features.tsv"},
            ["parameter 'features_file'", "/x/features.tsv", "feature_source geometry"],
            id="file_with_computed_source",
        ),
        pytest.param(
            "hand_made",
            {"feature_source": "geometry", "feature_dim": fixtures.FEATURE_DIM},
            ["geometry features", f"D = {GEOMETRY_DIM}", f"parameter 'feature_dim' is {fixtures.FEATURE_DIM}"],
            id="computed_feature_dim",
        ),
    ],
)
def test_bad_parameters_exit_2_at_start_with_a_clear_message(
    request: pytest.FixtureRequest,
    repo_root: Path,
    sim_env: dict[str, str],
    tmp_path: Path,
    dataset: str,
    parameters: dict[str, object],
    expected: list[str],
) -> None:
    """The sim exits 2 at start, without a traceback, saying each of ``expected``."""
    dataset_root: Path = request.getfixturevalue(dataset)
    with running_sim(repo_root, sim_env, tmp_path, dataset_root, **parameters) as sim:
        returncode = sim.process.wait(timeout=START_TIMEOUT_S)
    stderr = sim.log()
    assert returncode == 2, stderr
    assert "Traceback" not in stderr, stderr
    for text in expected:
        assert text in stderr, stderr


# ------------------------------------------------------------- message objects (no DDS)


def test_messages_carry_the_fields_exactly(tiny: TinyDataset) -> None:
    from builtin_interfaces.msg import Time

    from selfmon_ros.ros_messages import array_msg, navigable_msg

    episode = next(iter(tiny.episodes.values()))
    observation = BatchEnv(tiny.world, tiny.store.get).reset([episode])[0]
    key = messages.make_key(episode.instr_id, observation.step)
    fields = messages.navigable_fields(key, observation.candidates)
    # Every column distinct from the others, so a swapped or dropped one shows.
    tilted = np.concatenate([[0.0], 0.1 + 0.05 * np.arange(len(fields.names) - 1)])
    fields = dataclasses.replace(fields, actions=dataclasses.replace(fields.actions, rel_elevations=tilted))
    joint_state = navigable_msg(fields, Time(sec=5, nanosec=7))
    assert joint_state.header.frame_id == key and joint_state.header.stamp.sec == 5
    back = navigable_from_msg(joint_state)
    assert back.names == fields.names and back.stamp == (5, 7)
    np.testing.assert_array_equal(back.actions.rel_headings, fields.actions.rel_headings)
    np.testing.assert_array_equal(back.actions.rel_elevations, tilted)
    np.testing.assert_array_equal(back.actions.distances, fields.actions.distances)

    multi_array = array_msg(messages.flatten_features(key, observation.features))
    assert [(d.label, d.size, d.stride) for d in multi_array.layout.dim] == [
        (key, observation.action_count, observation.features.size),
        ("feature", observation.features.shape[1], observation.features.shape[1]),
    ]
    back_key, matrix = features_from_msg(multi_array)
    assert back_key == key
    np.testing.assert_array_equal(matrix, observation.features)

    joint_state.velocity = joint_state.velocity[:-1]
    with pytest.raises(messages.MessageError, match="topic /navigable, key .*, field 'velocity': has"):
        navigable_from_msg(joint_state)


def test_echo_text_is_ros2_topic_echo_yaml() -> None:
    from builtin_interfaces.msg import Time
    from std_msgs.msg import MultiArrayDimension

    from selfmon_ros.ros_messages import ECHO_TRUNCATE_LENGTH, message_to_yaml, navigable_msg

    fields = messages.check_navigable("7_2/3", [STOP_NAME, "vp1"], [0.0, 0.5], [0.0, 0.0], [0.0, 2.0])
    assert message_to_yaml(navigable_msg(fields, Time(sec=5, nanosec=7))) == (
        "header:\n  stamp:\n    sec: 5\n    nanosec: 7\n  frame_id: 7_2/3\n"
        "name:\n- STOP\n- vp1\nposition:\n- 0.0\n- 0.5\nvelocity:\n- 0.0\n- 0.0\neffort:\n- 0.0\n- 2.0\n---\n"
    )
    long = Float32MultiArray(data=[0.25] * (ECHO_TRUNCATE_LENGTH + 2))
    long.layout.dim = [MultiArrayDimension(label="k/0", size=1, stride=1)]
    lines = message_to_yaml(long).splitlines()
    assert lines[:5] == ["layout:", "  dim:", "  - label: k/0", "    size: 1", "    stride: 1"]
    assert lines.count("- 0.25") == ECHO_TRUNCATE_LENGTH and lines[-2:] == ["- '...'", "---"]
    assert message_to_yaml(String(data="x" * 200), truncate_length=None) == f"data: {'x' * 200}\n---\n"
