"""The ROS loop never loses an episode: a person typing, a stalled agent, broken data, two runs.

Process-level: the sim and the agent (or the evaluator with both) run as child processes
over loopback DDS on the tiny dataset and untrained checkpoint of ``agent_processes``; this
process plays a person (who types instructions on ``/instruction``, the way
``ros2 topic pub --once`` does) and a foreign publisher (who sends malformed steps), and
watches ``/navigable`` and ``/episode_result``. Each test drives the loop only through
standard messages and command lines, so it runs unchanged against any version of the nodes.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, String

from agent_processes import START_TIMEOUT_S, TinyAgent, agent_command, evaluate_command, node_process, sim_command
from selfmon_ros import episode_messages, messages
from selfmon_ros.agent.decoding import GREEDY, PROGRESS
from selfmon_ros.ros_messages import qos_profile

pytestmark = pytest.mark.ros

SPIN_PERIOD_S = 0.01
RUN_TIMEOUT_S = 120.0
TYPED_INSTRUCTIONS = 20
PERSON_QOS = 10  # rclpy's default profile (reliable, volatile, depth 10): what `ros2 topic pub` offers
ENDED_BY_THE_AGENT = (episode_messages.STATUS_STOPPED, episode_messages.STATUS_MAX_STEPS)
STALL_START_DELAY_S = 10.0
STALL_DISCOVERY_S = 2.0


@dataclass
class Person:
    """Types instructions, sends malformed steps, and watches the sim's keys and results."""

    node: rclpy.node.Node
    executor: SingleThreadedExecutor
    keys: list[str] = field(default_factory=list)  # /navigable header.frame_id, in arrival order
    results: list[dict] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.instruction = self.node.create_publisher(String, messages.TOPIC_INSTRUCTION, PERSON_QOS)
        self.navigable = self.node.create_publisher(
            JointState, messages.TOPIC_NAVIGABLE, qos_profile(messages.TOPIC_NAVIGABLE)
        )
        self.observation = self.node.create_publisher(
            Float32MultiArray, messages.TOPIC_OBSERVATION, qos_profile(messages.TOPIC_OBSERVATION)
        )
        self.node.create_subscription(
            JointState,
            messages.TOPIC_NAVIGABLE,
            lambda m: self.keys.append(m.header.frame_id),
            qos_profile(messages.TOPIC_NAVIGABLE),
        )
        self.node.create_subscription(
            String,
            messages.TOPIC_EPISODE_RESULT,
            lambda m: self.results.append(json.loads(m.data)),
            qos_profile(messages.TOPIC_EPISODE_RESULT),
        )
        self.node.create_subscription(
            String,
            messages.TOPIC_SIM_STATUS,
            lambda m: self.statuses.append(m.data),
            qos_profile(messages.TOPIC_SIM_STATUS),
        )

    def spin_until(self, condition, what: str, timeout_s: float = RUN_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout_s} s; results {[r['instr_id'] for r in self.results]}")
            self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)

    def type(self, text: str) -> None:
        self.instruction.publish(String(data=text))

    def send_malformed_step(self, key: str, rows: int = 2) -> None:
        """A /navigable + /observation pair of ``key`` with 3 names and ``rows`` feature rows of width 4.

        With 2 rows the halves disagree; with 3 they agree, but no checkpoint reads rows of 4 values.
        """
        navigable = JointState()
        navigable.header.frame_id = key
        navigable.name = [messages.STOP_NAME, "ghost_a", "ghost_b"]
        navigable.position = [0.0, 0.5, -0.5]
        navigable.velocity = [0.0, 0.0, 0.0]
        navigable.effort = [0.0, 1.0, 1.0]
        observation = Float32MultiArray()
        observation.layout.dim = [
            MultiArrayDimension(label=key, size=rows, stride=rows * 4),
            MultiArrayDimension(label="feature", size=4, stride=4),
        ]
        observation.data = [0.0] * 4 + [0.5] * 4 * (rows - 1)
        self.navigable.publish(navigable)
        self.observation.publish(observation)


@contextmanager
def person(domain_id: int | None = None) -> Iterator[Person]:
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("reliability_person", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield Person(node, executor)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _step(key: str) -> tuple[str, int]:
    instr_id, _, step = key.rpartition("/")
    return instr_id, int(step) if step.isdigit() else -1


# ------------------------------------------------------------------ a person at any moment


def test_a_person_typing_at_random_steps_never_costs_an_episode(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    rng = random.Random(7)
    dataset_ids = [e.instr_id for e in tiny.episodes]
    texts = [e.instruction for e in tiny.episodes]
    sim_parameters = ("-p", "step_timeout:=5.0", "-p", "max_steps:=15", "-p", "start_delay:=1.0")
    with (
        node_process("agent", agent_command(tiny.checkpoint, PROGRESS), node_env, tmp_path) as agent,
        node_process("sim", sim_command(tiny.root, *sim_parameters), node_env, tmp_path) as sim,
        person() as someone,
    ):
        typed, target, used_keys = 0, rng.randrange(4), set()

        def free_results() -> list[dict]:
            return [r for r in someone.results if r["instr_id"] not in dataset_ids]

        def dataset_done() -> bool:
            return {r["instr_id"] for r in someone.results} >= set(dataset_ids)

        deadline = time.monotonic() + RUN_TIMEOUT_S
        while typed < TYPED_INSTRUCTIONS and time.monotonic() < deadline:
            someone.executor.spin_once(timeout_sec=SPIN_PERIOD_S)
            if len(free_results()) < typed:
                continue  # the last typed instruction's free episode still runs
            key = someone.keys[-1] if someone.keys else ""
            instr_id, step = _step(key)
            running_dataset = instr_id in dataset_ids and key not in used_keys and step >= target
            if running_dataset or dataset_done():
                used_keys.add(key)
                someone.type(f"{rng.choice(texts)} ({typed})")
                # A foreign publisher's malformed steps, under the key the free episode will have and another.
                someone.send_malformed_step(f"free_{typed + 1}/0")
                someone.send_malformed_step(f"free_{typed + 1}/0", rows=3)
                someone.send_malformed_step(f"intruder_{typed}/0", rows=3)
                typed, target = typed + 1, rng.randrange(4)
        assert typed == TYPED_INSTRUCTIONS, f"typed {typed} instructions in {RUN_TIMEOUT_S} s"
        someone.spin_until(
            lambda: len(free_results()) == typed and dataset_done(), "the results of every free and dataset episode"
        )
        assert sim.process.poll() is None and agent.process.poll() is None
        results = list(someone.results)
    free = [r for r in results if r["instr_id"] not in dataset_ids]
    assert [r["status"] for r in free if r["status"] not in ENDED_BY_THE_AGENT] == [], free
    assert len(free) == TYPED_INSTRUCTIONS
    dataset = [r for r in results if r["instr_id"] in dataset_ids]
    assert sorted(r["instr_id"] for r in dataset) == sorted(dataset_ids)  # each exactly once
    assert all(r["status"] in ENDED_BY_THE_AGENT for r in dataset), [r["status"] for r in dataset]


# ------------------------------------------------------------------ a stalled agent


def test_a_late_answer_after_a_timeout_never_moves_the_next_episode(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    walking = [e for e in tiny.reference(GREEDY).episodes if len(e.leaderboard) >= 3]
    stalled = tiny.by_id[walking[0].instr_id]
    # The same path's other instructions next: they start where the stalled one did, so an answer
    # to the stalled step would be a move that the next episode's first step also offers.
    same_path = [e.instr_id for e in tiny.episodes if e.path_id == stalled.path_id and e is not stalled]
    order = [stalled.instr_id, *same_path] + [e.instr_id for e in tiny.episodes if e.path_id != stalled.path_id][:2]
    reference = {e.instr_id: e for e in tiny.reference(GREEDY, [tiny.by_id[i] for i in order]).episodes}
    # step_timeout above the 3 s in which DDS repairs what a stopped reader missed (Fast DDS's
    # heartbeat period), so the next episode's step 0 reaches the resumed agent in time; the
    # start delay leaves time to stop the agent once sim and agent have found each other.
    parameters = (
        "-p",
        "step_timeout:=5.0",
        "-p",
        f"episodes:={json.dumps(order)}",
        "-p",
        "max_steps:=5",
        "-p",
        f"start_delay:={STALL_START_DELAY_S}",
    )
    with (
        node_process("agent", agent_command(tiny.checkpoint, GREEDY), node_env, tmp_path) as agent,
        person() as someone,
    ):
        agent.wait_log("ready: checkpoint")  # the sim's start delay counts from here, not from torch's import
        with node_process("sim", sim_command(tiny.root, *parameters), node_env, tmp_path) as sim:
            sim.wait_log("serving")
            agent.wait_log("/chosen_viewpoint advertised")  # the agent has found the sim...
            found_by_the_sim = time.monotonic() + STALL_DISCOVERY_S  # ...and the sim the agent (0.5 s announcements)
            while time.monotonic() < found_by_the_sim:
                someone.executor.spin_once(timeout_sec=SPIN_PERIOD_S)
            assert not someone.keys, f"the sim began before the agent could be stopped: {someone.keys}"
            agent.process.send_signal(signal.SIGSTOP)  # stalled before the first episode begins
            try:
                someone.spin_until(
                    lambda: any(r["instr_id"] == stalled.instr_id for r in someone.results),
                    "the stalled episode's timeout",
                    timeout_s=30.0,
                )
                someone.spin_until(lambda: f"{order[1]}/0" in someone.keys, "the next episode's first step")
            finally:
                agent.process.send_signal(signal.SIGCONT)  # it now reads the stalled step, then the new one
            someone.spin_until(lambda: {r["instr_id"] for r in someone.results} >= set(order), "every result")
        results = {r["instr_id"]: r for r in someone.results}
    assert results[stalled.instr_id]["status"] == episode_messages.STATUS_TIMEOUT
    for instr_id in order[1:]:  # every later episode walks exactly the reference
        assert results[instr_id]["status"] in ENDED_BY_THE_AGENT, (instr_id, results[instr_id])
        assert [tuple(s) for s in results[instr_id]["trajectory"]] == reference[instr_id].leaderboard, instr_id


# ------------------------------------------------------------------ data that breaks


def _dataset_copy(tiny: TinyAgent, tmp_path: Path) -> Path:
    """The tiny dataset's files, linked into a directory of this test (to corrupt one of them)."""
    root = tmp_path / "dataset"
    root.mkdir()
    for item in tiny.root.iterdir():
        (root / item.name).symlink_to(item)
    return root


def test_a_reference_path_through_an_unknown_viewpoint_stops_evaluate_and_the_sim_at_start(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    root = _dataset_copy(tiny, tmp_path)
    records = json.loads((tiny.root / "R2R_val_unseen.json").read_text())
    broken = next(r for r in records if len(r["path"]) >= 3)
    broken["path"][1] = "no_such_viewpoint"
    (root / "R2R_val_unseen.json").unlink()
    (root / "R2R_val_unseen.json").write_text(json.dumps(records))
    expected = [str(root / "R2R_val_unseen.json"), f"{broken['path_id']}_0", "'path'", "no_such_viewpoint"]

    bag = tmp_path / "bag"
    command = evaluate_command(str(root), str(tiny.checkpoint), str(bag))
    with node_process("evaluate", command, node_env, tmp_path) as run:
        code = run.process.wait(timeout=START_TIMEOUT_S)
    assert code == 2, run.log()
    assert all(text in run.log() for text in expected) and "Traceback" not in run.log(), run.log()
    assert not bag.exists()  # before any node started

    with node_process("sim", sim_command(root), node_env, tmp_path) as sim:
        code = sim.process.wait(timeout=START_TIMEOUT_S)
    assert code == 2 and all(text in sim.log() for text in expected) and "Traceback" not in sim.log(), sim.log()


def _corrupt_feature_line(root: Path, scan: str, viewpoint: str) -> int:
    """Bad base64 (of the right length) in the line of ``viewpoint``; its line number."""
    path = root / "features.tsv"
    lines = (root / "features.tsv").resolve().read_bytes().split(b"\n")
    path.unlink()
    for number, line in enumerate(lines, start=1):
        fields = line.split(b"\t")
        if len(fields) > 4 and fields[0].decode() == scan and fields[1].decode() == viewpoint:
            fields[-1] = b"!" * 8 + fields[-1][8:]
            lines[number - 1] = b"\t".join(fields)
            path.write_bytes(b"\n".join(lines))
            return number
    raise AssertionError(f"no line for {scan}/{viewpoint}")


def test_bad_features_stop_evaluate_at_start_or_fail_one_episode_and_the_sim_goes_on(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    walking = [e for e in tiny.reference(GREEDY).episodes if len(e.leaderboard) >= 3]
    victim = walking[0]
    second_viewpoint = victim.leaderboard[1][0]  # met at step 1, not at the start
    scan = tiny.by_id[victim.instr_id].scan
    root = _dataset_copy(tiny, tmp_path)
    line = _corrupt_feature_line(root, scan, second_viewpoint)

    bag = tmp_path / "bag"
    command = evaluate_command(str(root), str(tiny.checkpoint), str(bag), "--mode", GREEDY)
    with node_process("evaluate", command, node_env, tmp_path) as run:
        code = run.process.wait(timeout=RUN_TIMEOUT_S)
    assert code == 2, run.log()
    assert str(root / "features.tsv") in run.log() and f"record {line} (" in run.log(), run.log()

    # Past the start-up check (a multi-GB file): that episode is an error, the others run.
    order = [victim.instr_id] + [e.instr_id for e in tiny.episodes if e.instr_id != victim.instr_id][:3]
    parameters = ("-p", "feature_check_limit:=0", "-p", f"episodes:={json.dumps(order)}", "-p", "max_steps:=5")
    with (
        node_process("agent", agent_command(tiny.checkpoint, GREEDY), node_env, tmp_path),
        node_process("sim", sim_command(root, *parameters), node_env, tmp_path) as sim,
        person() as someone,
    ):
        someone.spin_until(lambda: {r["instr_id"] for r in someone.results} >= set(order), "every result")
        alive = sim.process.poll() is None
    results = {r["instr_id"]: r for r in someone.results}
    assert alive, sim.log()
    assert results[victim.instr_id]["status"] == episode_messages.STATUS_ERROR
    assert all(results[i]["status"] in ENDED_BY_THE_AGENT for i in order[1:]), results
    error = next(s for s in someone.statuses if s.startswith(f"error {victim.instr_id}:"))
    assert "features.tsv" in error and f"record {line} (" in error, error


# ------------------------------------------------------------------ two runs, one shell


def _domain_of(log: str) -> int:
    found = re.search(r"ROS_DOMAIN_ID (\d+)", log)
    assert found, log
    return int(found.group(1))


def test_two_evaluate_runs_from_one_shell_take_domains_of_their_own(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    def command(name: str) -> list[str]:
        return evaluate_command(
            str(tiny.root), str(tiny.checkpoint), str(tmp_path / name), "--mode", GREEDY, "--agent-threads", "1"
        )

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    # node_env exports one ROS_DOMAIN_ID, as a shell that sourced ros_env.sh does.
    with (
        node_process("first", command("a/bag"), node_env, tmp_path / "a") as first,
        node_process("second", command("b/bag"), node_env, tmp_path / "b") as second,
    ):
        codes = (first.process.wait(timeout=RUN_TIMEOUT_S), second.process.wait(timeout=RUN_TIMEOUT_S))
    assert codes == (0, 0), first.log() + second.log()
    assert _domain_of(first.log()) != _domain_of(second.log())
    assert "interrupted" not in (tmp_path / "a" / "bag_logs" / "sim.log").read_text()


def test_a_second_sim_on_the_domain_is_named_and_a_run_on_a_busy_domain_fails_at_once(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    with (
        node_process("sim1", sim_command(tiny.root), node_env, tmp_path / "one") as one,
        node_process("sim2", sim_command(tiny.root), node_env, tmp_path / "two") as two,
    ):
        one.wait_log("clash", timeout_s=30.0)
        two.wait_log("clash", timeout_s=30.0)
        domain = int(node_env["ROS_DOMAIN_ID"])
        command = evaluate_command(
            str(tiny.root), str(tiny.checkpoint), str(tmp_path / "bag"), "--domain-id", str(domain)
        )
        with node_process("evaluate", command, node_env, tmp_path) as run:
            code = run.process.wait(timeout=RUN_TIMEOUT_S)
    assert "another sim on ROS_DOMAIN_ID" in one.log() and "another sim on ROS_DOMAIN_ID" in two.log()
    assert code == 2, run.log()  # a configuration error, found before anything is started
    assert f"ROS_DOMAIN_ID {domain}" in run.log() and "/sim" in run.log(), run.log()
    assert "recording to" not in run.log() and not (tmp_path / "bag").exists()  # no bag begun, no node started
    assert not (tmp_path / "bag_logs").exists()


@pytest.mark.slow
def test_a_run_that_stops_moving_ends_at_its_deadline_naming_what_is_missing(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    ids = [e.instr_id for e in tiny.episodes[:2]]
    command = evaluate_command(
        str(tiny.root),
        str(tiny.checkpoint),
        str(tmp_path / "bag"),
        "--mode",
        GREEDY,
        "--instr-ids",
        *ids,
        "--max-steps",
        "2",
        "--step-timeout",
        "1",
    )
    logs = tmp_path / "bag_logs"
    with node_process("evaluate", command, node_env, tmp_path, new_session=True) as run:
        agent = _wait_child(run, "selfmon_ros.agent_node")
        _wait_text(logs / "agent.log", "/chosen_viewpoint advertised", run)
        os.kill(agent, signal.SIGSTOP)  # the first step waits on the agent (or the sim waits for one)...
        _wait_text(logs / "sim.log", ("started", "waiting agent"), run)
        time.sleep(0.5)  # the recorder hears the sim's publishers: start-up is over
        sim = _wait_child(run, "selfmon_ros.sim_node")
        os.kill(sim, signal.SIGSTOP)  # ...and the sim never times it out: only the deadline ends the run
        os.kill(agent, signal.SIGCONT)
        try:
            code = run.process.wait(timeout=60.0)
        finally:
            with contextlib.suppress(ProcessLookupError):  # the evaluator stopped it (SIGKILL after SIGINT)
                os.kill(sim, signal.SIGCONT)
    log = run.log()
    assert code == 1, log
    assert "deadline (16 s = episodes x (max_steps + 1) x step_timeout + 10 s" in log, log
    assert "2 of 2 episodes without a result" in log and all(i in log for i in ids), log


# ------------------------------------------------------------------ chaos


@pytest.mark.slow
def test_chaos_kills_restarts_and_typing_under_evaluate_lose_no_episode(tmp_path: Path, node_env) -> None:
    """120 episodes, 4 at a time, under evaluate while agent and sim are killed at random and a person types."""
    from graph_sim.synthetic.generate import SyntheticConfig, generate

    config = SyntheticConfig(
        scale=0.1, dim=16, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=40
    )
    root = tmp_path / "dataset"
    generate(root, config, progress=False)
    import torch

    from graph_sim import formats
    from graph_sim.panorama import ORIENTATION_DIM
    from selfmon_ros.agent.checkpoint import save_checkpoint
    from selfmon_ros.agent.config import AgentConfig
    from selfmon_ros.agent.model import SelfMonitoringAgent
    from selfmon_ros.agent.vocab import Vocabulary

    train = formats.expand_instructions(formats.load_episodes(root / "R2R_train.json"))
    vocab = Vocabulary.build([e.instruction for e in train])
    cfg = AgentConfig.preset("compact", feature_dim=config.dim + ORIENTATION_DIM, max_steps=5)
    torch.manual_seed(1)
    checkpoint = save_checkpoint(
        tmp_path / "agent.pt", cfg, vocab, SelfMonitoringAgent(cfg, len(vocab)).eval(), iteration=0
    )
    episodes = formats.expand_instructions(formats.load_episodes(root / "R2R_val_unseen.json"))[:120]
    assert len(episodes) == 120
    ids = [e.instr_id for e in episodes]
    bag = tmp_path / "bag"
    command = evaluate_command(
        str(root),
        str(checkpoint),
        str(bag),
        "--mode",
        PROGRESS,
        "--agent-threads",
        "1",
        "--step-timeout",
        "1.5",
        "--concurrent-episodes",
        "4",
        "--instr-ids",
        *ids,
    )
    rng = random.Random(3)
    with node_process("evaluate", command, node_env, tmp_path, new_session=True) as run:
        run.wait_log("ROS_DOMAIN_ID")
        domain = _domain_of(run.log())
        kills: dict[str, int] = {"selfmon_ros.agent_node": 0, "selfmon_ros.sim_node": 0}
        typed = 0
        with person(domain) as someone:
            next_event = None  # the chaos begins once the agent runs: idle, the 120 episodes take seconds
            while run.process.poll() is None:
                someone.executor.spin_once(timeout_sec=0.05)
                if next_event is None:
                    if _child(run.process.pid, "selfmon_ros.agent_node") is None:
                        continue
                    next_event = time.monotonic()
                if time.monotonic() < next_event:
                    continue
                next_event = time.monotonic() + rng.uniform(0.4, 1.0)
                action = rng.choice(["kill agent", "kill sim", "type", "type"])
                if action == "type":
                    someone.type(f"walk past the {rng.choice(['sofa', 'bed', 'table'])} and stop")
                    typed += 1
                    continue
                module = "selfmon_ros.agent_node" if action == "kill agent" else "selfmon_ros.sim_node"
                pid = _child(run.process.pid, module)
                if pid is not None and kills[module] < 3:  # evaluate restarts each node up to 5 times
                    os.kill(pid, signal.SIGKILL)
                    kills[module] += 1
            code = run.process.wait(timeout=RUN_TIMEOUT_S)
    log = run.log()
    assert code in (0, 1), log  # 1: episodes of a killed agent time out, and say so
    if code == 1:
        assert re.search(r"error: \d+ of 120 episodes ended timeout \(\d+\)", log), log
    assert "Traceback" not in log
    from selfmon_ros.bag import read_bag

    results = [json.loads(m.decode().data) for m in read_bag(bag).on(messages.TOPIC_EPISODE_RESULT)]
    recorded = [r["instr_id"] for r in results if r["instr_id"] in ids]
    assert sorted(recorded) == sorted(ids), "every dataset episode recorded exactly once"
    assert all(r["status"] in episode_messages.EPISODE_STATUSES for r in results)
    statuses = {status: sum(r["status"] == status for r in results) for status in episode_messages.EPISODE_STATUSES}
    print(f"chaos: exit {code}, kills {kills}, typed {typed}, statuses of all results {statuses}")
    assert sum(kills.values()) >= 3 and typed >= 3, (kills, typed)
    leftovers = [pid for pid in _all_pids() if _runs_node(pid, str(checkpoint)) or _runs_node(pid, str(root))]
    assert not leftovers, f"orphan processes: {leftovers}"


def _wait_child(run, module: str) -> int:
    deadline = time.monotonic() + START_TIMEOUT_S
    while (pid := _child(run.process.pid, module)) is None:
        assert run.process.poll() is None and time.monotonic() < deadline, run.log()
        time.sleep(0.01)
    return pid


def _wait_text(path: Path, texts: str | tuple[str, ...], run) -> None:
    """Until ``path`` holds one of ``texts``."""
    texts = (texts,) if isinstance(texts, str) else texts
    deadline = time.monotonic() + START_TIMEOUT_S
    while not (path.is_file() and any(text in path.read_text(errors="replace") for text in texts)):
        assert run.process.poll() is None and time.monotonic() < deadline, run.log()
        time.sleep(0.01)


def _child(parent: int, module: str) -> int | None:
    try:
        children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
    except FileNotFoundError:
        return None
    for child in children:
        try:
            if module in Path(f"/proc/{child}/cmdline").read_bytes().decode(errors="replace"):
                return int(child)
        except FileNotFoundError:
            continue
    return None


def _all_pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _runs_node(pid: int, text: str) -> bool:
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return False
    return text in command and ("selfmon_ros.sim_node" in command or "selfmon_ros.agent_node" in command)
