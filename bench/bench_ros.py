#!/usr/bin/env python3
"""Benchmark the ROS pipeline: per-step round trip sim -> agent -> sim over loopback DDS.

Runs ``evaluate`` (the sim and the agent as processes, every topic recorded to a bag) on
``--episodes`` episodes, then reads the bag. A step's round trip is measured at the
recorder, from the receipt of the later of its two halves (``/navigable``,
``/observation``) to the receipt of the ``/chosen_viewpoint`` answering it: DDS delivery
to the agent, message checks, one decoder step and delivery back. The agent's decoding
alone is then timed in-process by replaying the recorded observations through
:class:`EpisodeStepper` (same checkpoint, mode and thread count; its choices must be the
recorded ones). Prints median / p90 / max of both, episodes per second of the run, and
the bag's bytes per step.

Two references put the round trip in context, measured in the same run:

* the transport floor: a separate echo process (loopback DDS only, like the run) that
  republishes every ``Float32MultiArray`` it receives; this process publishes
  ``--echo-messages`` messages one at a time and times publish -> echo received, for a
  16 x 2176 matrix (R2R ResNet features plus orientation) and for the run's own
  observation size (median K + 1 of the bag x its F);
* episodes per second in-process: the same checkpoint decodes the same episodes with
  :func:`selfmon_ros.agent.inference.run_inference` (same mode, batch size 1, same
  threads), against the ROS run's episodes per second.

The final table checks the target "round trip p50 <= 3 x transport floor + one decoder step".

View features follow ``evaluate``: ``--feature-source`` if given, else the checkpoint's
``view_features``; the in-process reference reads the source and file the bag records.

    .venv/bin/python bench/bench_ros.py [--checkpoint FILE] [--dataset DIR] [--split val_unseen]
        [--feature-source SOURCE] [--episodes 20] [--mode progress] [--threads 1]
"""

from __future__ import annotations

import argparse
import array
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import torch  # noqa: E402

from graph_sim.features import FEATURE_SOURCES  # noqa: E402
from graph_sim.panorama import ActionSet  # noqa: E402
from selfmon_ros import episode_messages, messages  # noqa: E402
from selfmon_ros.agent.checkpoint import checkpoint_file, load_agent  # noqa: E402
from selfmon_ros.agent.inference import run_inference  # noqa: E402
from selfmon_ros.agent.modes import WALK_MODES  # noqa: E402
from selfmon_ros.agent.stepper import EpisodeStepper  # noqa: E402
from selfmon_ros.agent.train import EVAL_BATCH_SIZE  # noqa: E402
from selfmon_ros.bag import BagContents, read_bag  # noqa: E402
from selfmon_ros.ros_env import apply_loopback_env, loopback_env  # noqa: E402
from selfmon_ros.run_setup import CUSTOM_PREFIX, recorded_paths, select_episodes  # noqa: E402

PERCENTILES = (50, 90, 100)
MS = 1e3

REFERENCE_SHAPE = (16, 2176)  # 15 candidates + STOP x (2048 ResNet-152 + 128 orientation): the R2R size
ECHO_WARMUP = 10  # messages sent and answered before timing: the first ones pay for discovery and allocation
ECHO_MATCH_TIMEOUT_S = 20.0  # for the echo process to start and discover this one
ECHO_REPLY_TIMEOUT_S = 2.0  # per message; a lost reply fails the bench rather than hanging it
ECHO_LIFETIME_S = 120.0  # the echo process exits by itself after this, whatever happens here
REPLAYED_TOPICS = (
    messages.TOPIC_EPISODE_INSTRUCTION,
    messages.TOPIC_CHOSEN_VIEWPOINT,
    messages.TOPIC_NAVIGABLE,
    messages.TOPIC_OBSERVATION,
)
INPROCESS_BATCH = EVAL_BATCH_SIZE  # agent eval's default batch
TARGET_FLOOR_FACTOR = 3.0  # target: round trip p50 <= this x transport floor p50 + one decoder step p50

# The echo process: republishes every message of argv[1] on argv[2], unchanged, until
# stdin closes or ECHO_LIFETIME_S passes. Started with loopback_env(), so it only talks on 127.0.0.1.
ECHO_SOURCE = """
import select, sys, time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy
from std_msgs.msg import Float32MultiArray
source, target, lifetime = sys.argv[1], sys.argv[2], float(sys.argv[3])
rclpy.init()
node = rclpy.create_node("bench_echo")
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
publisher = node.create_publisher(Float32MultiArray, target, qos)
node.create_subscription(Float32MultiArray, source, publisher.publish, qos)
deadline = time.monotonic() + lifetime
while rclpy.ok() and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
    if select.select([sys.stdin], [], [], 0)[0] and not sys.stdin.read(1):
        break
node.destroy_node()
rclpy.shutdown()
"""


def round_trips(contents: BagContents) -> list[float]:
    """Seconds from each step's complete observation to the choice that answers it, at the recorder.

    Steps are matched by key, so this holds with concurrent episodes too.
    """
    arrived: dict[str, dict[str, int]] = {}
    waiting: dict[str, int] = {}  # complete, unanswered steps: key -> receive time of the later half
    trips = []
    for message in contents.messages:
        if message.topic in (messages.TOPIC_NAVIGABLE, messages.TOPIC_OBSERVATION):
            decoded = message.decode()
            key = decoded.header.frame_id if message.topic == messages.TOPIC_NAVIGABLE else decoded.layout.dim[0].label
            halves = arrived.setdefault(key, {})
            halves[message.topic] = message.timestamp
            if len(halves) == 2:
                waiting[key] = max(arrived.pop(key).values())
        elif message.topic == messages.TOPIC_CHOSEN_VIEWPOINT:
            complete = waiting.pop(message.decode().key, None)
            if complete is not None:
                trips.append((message.timestamp - complete) / 1e9)
    if not trips:  # a run with step batches: a batch's round trip is each of its steps'
        sent = {}
        for message in contents.messages:
            if message.topic in (messages.TOPIC_NAVIGABLE_BATCH, messages.TOPIC_OBSERVATION_BATCH):
                decoded = message.decode()
                key = decoded.name if message.topic == messages.TOPIC_NAVIGABLE_BATCH else decoded.header.frame_id
                sent[key] = max(sent.get(key, 0), message.timestamp)
            elif message.topic == messages.TOPIC_CHOSEN_BATCH:
                decoded = message.decode()
                if decoded.name in sent:
                    trips += [(message.timestamp - sent.pop(decoded.name)) / 1e9] * len(decoded.values)
    return trips  # a choice that reached the recorder before the later half of its step is not measured


def replay(contents: BagContents, stepper: EpisodeStepper) -> tuple[list[float], int, int]:
    """Decoder seconds per recorded step, and how many replayed choices equal / differ from the recorded ones.

    Grouped by key, not taken in bag order: the recorder's readers deliver the topics of one
    moment in any order (a step 0 may be recorded before its announcement).
    """
    instructions: dict[str, str] = {}  # in order of announcement
    halves: dict[str, dict[int, dict[str, object]]] = {}
    chosen: dict[str, str] = {}
    for message in contents.messages:
        decoded = message.decode() if message.topic in REPLAYED_TOPICS else None
        if message.topic == messages.TOPIC_EPISODE_INSTRUCTION:
            instructions.setdefault(decoded.key, decoded.value)
        elif message.topic == messages.TOPIC_CHOSEN_VIEWPOINT:
            chosen[decoded.key] = decoded.value
        elif message.topic == messages.TOPIC_NAVIGABLE:
            instr_id, step = messages.parse_key(decoded.header.frame_id, message.topic, "header.frame_id")
            halves.setdefault(instr_id, {}).setdefault(step, {})["navigable"] = decoded
        elif message.topic == messages.TOPIC_OBSERVATION:
            instr_id, step = messages.parse_key(decoded.layout.dim[0].label, message.topic, "layout.dim[0].label")
            rows, columns = decoded.layout.dim[0].size, decoded.layout.dim[1].size
            matrix = np.asarray(decoded.data, dtype=np.float32).reshape(rows, columns)
            halves.setdefault(instr_id, {}).setdefault(step, {})["features"] = matrix
    seconds: list[float] = []
    same = different = 0
    for instr_id, instruction in instructions.items():
        stepper.start(instruction)
        for step, pair in sorted(halves.get(instr_id, {}).items()):
            nav = pair["navigable"]
            angles = (np.asarray(nav.position), np.asarray(nav.velocity), np.asarray(nav.effort))
            observed = ActionSet(tuple(nav.name), *angles, pair["features"])
            start = time.perf_counter()
            decision = stepper.step(observed)
            seconds.append(time.perf_counter() - start)
            answer = decision.viewpoint or messages.STOP_NAME
            if chosen.get(messages.make_key(instr_id, step)) == answer:
                same += 1
            else:
                different += 1
    return seconds, same, different


def echo_round_trips(shapes: list[tuple[int, int]], count: int) -> dict[tuple[int, int], list[float]]:
    """Seconds from publishing a ``shape`` matrix to receiving it back from a separate echo process.

    One message in flight at a time; each is told apart by its ``layout.dim[0].label``.
    Bounded: the echo process must be discovered within ECHO_MATCH_TIMEOUT_S, each reply
    must come within ECHO_REPLY_TIMEOUT_S, and the echo process is ended on the way out.
    """
    apply_loopback_env()  # this process too: rclpy reads the DDS settings at init
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    unique = f"bench_echo_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    request, reply = f"/{unique}/request", f"/{unique}/reply"
    echo = subprocess.Popen(
        [sys.executable, "-c", ECHO_SOURCE, request, reply, str(ECHO_LIFETIME_S)],
        env=loopback_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("bench_ros", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        received: dict[str, float] = {}
        node.create_subscription(
            Float32MultiArray, reply, lambda m: received.setdefault(m.layout.dim[0].label, time.perf_counter()), qos
        )
        publisher = node.create_publisher(Float32MultiArray, request, qos)

        def wait_until(done, timeout: float, what: str) -> None:
            deadline = time.monotonic() + timeout
            while not done():
                if echo.poll() is not None:
                    raise RuntimeError(
                        f"echo process exited ({echo.returncode}) while waiting for {what}: "
                        f"{echo.stderr.read()[-2000:]}"
                    )
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no {what} within {timeout:g} s")
                executor.spin_once(timeout_sec=0.001)

        wait_until(
            lambda: publisher.get_subscription_count() > 0 and node.count_publishers(reply) > 0,
            ECHO_MATCH_TIMEOUT_S,
            "echo process discovered",
        )
        results: dict[tuple[int, int], list[float]] = {}
        for rows, columns in shapes:
            message = Float32MultiArray()
            message.layout.dim = [
                MultiArrayDimension(label="", size=rows, stride=rows * columns),
                MultiArrayDimension(label="feature", size=columns, stride=columns),
            ]
            message.data = array.array("f", np.random.default_rng(0).random(rows * columns, dtype=np.float32).tobytes())
            trips = []
            for index in range(ECHO_WARMUP + count):
                label = f"{rows}x{columns}/{index}"
                message.layout.dim[0].label = label
                sent = time.perf_counter()
                publisher.publish(message)
                wait_until(lambda: label in received, ECHO_REPLY_TIMEOUT_S, f"echo of message {label}")
                if index >= ECHO_WARMUP:
                    trips.append(received.pop(label) - sent)
            results[(rows, columns)] = trips
        return results
    finally:
        rclpy.shutdown(context=context)
        if echo.poll() is None:
            echo.stdin.close()  # the echo's signal to exit
            try:
                echo.wait(timeout=5)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()


def observation_shape(contents: BagContents) -> tuple[int, int]:
    """Median K + 1 and the F of the run's ``/observation`` messages."""
    layouts = [m.decode().layout.dim for m in contents.on(messages.TOPIC_OBSERVATION)]
    rows = int(np.median([dims[0].size for dims in layouts]))
    columns = {dims[1].size for dims in layouts}
    if len(columns) != 1:
        raise ValueError(f"/observation: feature widths differ within the run: {sorted(columns)}")
    return rows, columns.pop()


def in_process(
    args: argparse.Namespace,
    checkpoint: Path,
    contents: BagContents,
    ros_paths: dict[str, list[str]],
    batch_size: int = 1,
) -> tuple[float, int, int]:
    """Episodes per second of ``run_inference`` on the run's episodes, and how many walked the same / another path.

    The dataset, feature source and features file are the ones the bag records, so both
    runs see the same features. Timed from the decoding call to its return (a features
    file is read lazily, as the sim reads it); loading the world, the features (computing
    them, for geometry) and the model is not timed, as the ROS figure does not time process
    start either.
    """
    paths = recorded_paths(contents.custom_data)
    if paths is None:
        raise ValueError(f"{contents.path}: no dataset recorded in the bag's metadata")
    selection = select_episodes(paths, None, args.episodes)
    world = selection.paths.load_world(selection.selected)
    store = selection.paths.open_features(selection.selected)
    model, loaded = load_agent(checkpoint)
    try:
        started = time.perf_counter()
        result = run_inference(
            model, loaded.vocab, world, store.get, selection.selected, args.mode, loaded.config, batch_size=batch_size
        )
        seconds = time.perf_counter() - started
    finally:
        store.close()
    walked = {e.instr_id: [step[0] for step in e.leaderboard] for e in result.episodes}
    same = sum(walked.get(instr_id) == path for instr_id, path in ros_paths.items())
    return len(result.episodes) / seconds, same, len(ros_paths) - same


def run_rate(contents: BagContents) -> float:
    """Episodes per second of a run, from its first announcement to its last result (at the recorder)."""
    first = contents.on(messages.TOPIC_EPISODE_INSTRUCTION)[0].timestamp
    last = contents.on(messages.TOPIC_EPISODE_RESULT)[-1].timestamp
    return len(contents.on(messages.TOPIC_EPISODE_RESULT)) / ((last - first) / 1e9)


def summary(values: list[float]) -> str:
    points = np.percentile(np.asarray(values) * MS, PERCENTILES)
    return " / ".join(f"{p:.2f}" for p in points)


def evaluate_wall(
    args: argparse.Namespace, checkpoint: Path, count: int, batches: bool, bag: Path
) -> tuple[float, subprocess.CompletedProcess[str]]:
    """Wall seconds of one ``evaluate`` run (``count`` episodes at once), process start included."""
    command = [sys.executable, "-m", "selfmon_ros.evaluate", "--checkpoint", str(checkpoint), "--mode", args.mode]
    command += ["--agent-threads", str(args.threads), "--max-episodes", str(args.episodes), "--split", args.split]
    command += ["--bag", str(bag), "--concurrent-episodes", str(count), "--quiet"]
    command += ["--step-batches"] if batches else []
    if args.dataset is not None:
        command += ["--dataset", str(args.dataset)]
    if args.feature_source is not None:
        command += ["--feature-source", args.feature_source]
    started = time.perf_counter()
    run = subprocess.run(command, env=loopback_env(), capture_output=True, text=True)
    return time.perf_counter() - started, run


def agent_eval_wall(args: argparse.Namespace, checkpoint: Path, batch_size: int, out: Path) -> float:
    """Wall seconds of ``python -m selfmon_ros.agent eval`` on the split, process start included."""
    command = [sys.executable, "-m", "selfmon_ros.agent", "eval", str(checkpoint), "--split", args.split]
    command += ["--mode", args.mode, "--batch-size", str(batch_size), "--out", str(out)]
    if args.dataset is not None:
        command += ["--dataset", str(args.dataset)]
    environment = dict(loopback_env(), OMP_NUM_THREADS=str(args.threads))
    started = time.perf_counter()
    subprocess.run(command, env=environment, capture_output=True, text=True, check=True)
    return time.perf_counter() - started


def whole_process_table(
    args: argparse.Namespace, checkpoint: Path, episodes: int, sweep: dict[tuple[int, bool], tuple]
) -> dict[str, Any]:
    """Each evaluate run's wall time against ``agent eval``'s, both whole processes, on the same episodes.

    With ``--repeats R``, R interleaved rounds (agent eval at batch 1 and at its default batch,
    then each concurrent run again; N = 1 only in the sweep's round): the medians, their
    ratios, and the range of the ratios of one round's runs.
    """
    batches = (1, INPROCESS_BATCH)
    agent: dict[int, list[float]] = {batch: [] for batch in batches}
    walls = {config: [wall] for config, (_, wall, _) in sweep.items()}
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.repeats):
            for batch in batches:
                agent[batch].append(agent_eval_wall(args, checkpoint, batch, Path(tmp) / f"{batch}_{round_}"))
            for count, step_batches in sweep:
                if round_ == 0 or count == 1:
                    continue
                bag = Path(tmp) / f"bag_{count}_{step_batches}_{round_}"
                wall, run = evaluate_wall(args, checkpoint, count, step_batches, bag)
                if run.returncode != 0:
                    raise RuntimeError(f"evaluate failed:\n{run.stderr}")
                walls[count, step_batches].append(wall)
    median = {batch: float(np.median(values)) for batch, values in agent.items()}
    spread = {batch: f"{min(values):.2f}-{max(values):.2f}" for batch, values in agent.items()}
    print(
        f"\nwhole process, {episodes} episodes, {args.repeats} round(s): agent eval batch 1 {median[1]:.2f} s "
        f"({spread[1]}), batch {INPROCESS_BATCH} {median[INPROCESS_BATCH]:.2f} s ({spread[INPROCESS_BATCH]}) "
        f"({args.threads} torch thread(s))\n"
    )
    print(
        f"| evaluate run | wall s, median (range) | episodes/s | / agent eval batch 1 | "
        f"/ agent eval batch {INPROCESS_BATCH} | ratio to batch {INPROCESS_BATCH} within a round, range |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    figures: dict[str, Any] = {f"agent_eval_batch_{batch}_s": agent[batch] for batch in batches}
    for (count, step_batches), values in walls.items():
        label = f"N = {count}{', step batches' if step_batches else ''}"
        wall = float(np.median(values))
        paired = [agent[INPROCESS_BATCH][i] / value for i, value in enumerate(values)]
        ratios = f"{median[1] / wall:.2f} | {median[INPROCESS_BATCH] / wall:.2f}"
        within = f"{min(paired):.2f}-{max(paired):.2f}"
        walled = f"{wall:.2f} ({min(values):.2f}-{max(values):.2f})"
        print(f"| {label} | {walled} | {episodes / wall:.1f} | {ratios} | {within} |")
        figures[f"evaluate_N{count}{'_batches' if step_batches else ''}_s"] = values
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="", help="agent checkpoint (default: the shipped one)")
    parser.add_argument(
        "--dataset", type=Path, default=None, help="dataset directory (default: the synthetic benchmark)"
    )
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument(
        "--feature-source",
        choices=FEATURE_SOURCES,
        default=None,
        help="view features (graph_sim.features; default: the checkpoint's view_features)",
    )
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--mode", choices=WALK_MODES, default="progress")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the agent and of the replay")
    parser.add_argument("--echo-messages", type=int, default=200, help="timed messages per transport-floor size")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument(
        "--concurrent-episodes",
        type=int,
        nargs="+",
        default=[1],
        help="also run evaluate with the sim serving this many episodes at once (a throughput table; 1 always runs)",
    )
    parser.add_argument(
        "--whole-process",
        action="store_true",
        help="also time `agent eval` as a process (batch 1 and its default batch) on the whole split, against "
        "each evaluate run's wall time (--episodes must then cover the split)",
    )
    parser.add_argument(
        "--repeats", type=int, default=1, help="--whole-process: interleaved rounds of every timed process"
    )
    parser.add_argument(
        "--step-batches",
        action="store_true",
        help="also run each --concurrent-episodes count above 1 with evaluate --step-batches",
    )
    args = parser.parse_args()

    checkpoint = checkpoint_file(args.checkpoint)
    counts = sorted(set(args.concurrent_episodes) | {1})  # 1 first: the baseline, and the one replayed below
    runs = [(count, False) for count in counts if count <= messages.MAX_CONCURRENT_EPISODES]
    runs += [(count, True) for count in counts if args.step_batches and count > 1]
    sweep: dict[tuple[int, bool], tuple[BagContents, float, int]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for count, batches in runs:
            bag = Path(tmp) / f"bag_{count}{'_batches' if batches else ''}"
            wall, run = evaluate_wall(args, checkpoint, count, batches, bag)
            if run.returncode != 0:
                print(run.stderr, file=sys.stderr)
                return run.returncode
            sweep[count, batches] = (read_bag(bag), wall, sum(p.stat().st_size for p in bag.iterdir()))
    contents, wall, size = sweep[1, False]
    trips = round_trips(contents)
    episodes = len(contents.on(messages.TOPIC_EPISODE_RESULT))
    torch.set_num_threads(args.threads)
    model, loaded = load_agent(checkpoint)
    stepper = EpisodeStepper(model, loaded.vocab, loaded.config, args.mode)
    decoding, same, different = replay(contents, stepper)
    figures = {
        "episodes": episodes,
        "steps": len(contents.on(messages.TOPIC_CHOSEN_VIEWPOINT)),
        "round_trips": len(trips),
        "mode": args.mode,
        "threads": args.threads,
        "feature_source": contents.custom_data.get(CUSTOM_PREFIX + "feature_source", ""),
        "round_trip_ms_p50_p90_max": [float(x) for x in np.percentile(np.asarray(trips) * MS, PERCENTILES)],
        "decoder_ms_p50_p90_max": [float(x) for x in np.percentile(np.asarray(decoding) * MS, PERCENTILES)],
        "episodes_per_s": run_rate(contents),
        "evaluate_wall_s": wall,
        "bag_bytes_per_step": size / max(1, len(trips)),
        "replayed_choices_equal": same,
        "replayed_choices_different": different,
    }
    choices = len(contents.on(messages.TOPIC_CHOSEN_VIEWPOINT))
    print(
        f"{episodes} episodes, {choices} steps, {len(trips)} round trips measured "
        f"({args.mode}, {args.threads} torch thread(s)), "
        f"checkpoint {checkpoint.name}, {figures['feature_source'] or 'unrecorded'} features"
    )
    print(f"round trip at the recorder, ms (p50 / p90 / max): {summary(trips)}")
    print(f"decoder step in-process, ms (p50 / p90 / max):    {summary(decoding)}")
    print(
        f"episodes/s (first instruction to last result): {figures['episodes_per_s']:.1f}; "
        f"evaluate wall time {wall:.1f} s (process start included)"
    )
    print(
        f"bag: {figures['bag_bytes_per_step']:.0f} bytes per step; replayed choices equal to the recorded ones: "
        f"{same} of {same + different}"
    )

    run_shape = observation_shape(contents)
    floors = echo_round_trips([REFERENCE_SHAPE, run_shape], args.echo_messages)
    ros_paths = {
        r["instr_id"]: [step[0] for step in r["trajectory"]]
        for r in (
            episode_messages.parse_episode_result(m.decode().data) for m in contents.on(messages.TOPIC_EPISODE_RESULT)
        )
    }
    local_rate, same_paths, other_paths = in_process(args, checkpoint, contents, ros_paths)

    def p50_p90(values: list[float]) -> tuple[float, float]:
        return tuple(float(x) for x in np.percentile(np.asarray(values) * MS, (50, 90)))

    trip, step = p50_p90(trips), p50_p90(decoding)
    rows = [("ROS round trip (recorder)", trip), ("decoder step in-process", step)]
    for shape in (REFERENCE_SHAPE, run_shape):
        rows.append((f"transport floor {shape[0]}x{shape[1]} (echo)", p50_p90(floors[shape])))
    print(
        f"\ntransport floor: {args.echo_messages} messages per size, one in flight, after {ECHO_WARMUP} untimed; "
        f"run's observation size = median K+1 {run_shape[0]} x F {run_shape[1]}"
    )
    print(
        f"in-process run_inference ({args.mode}, batch 1, {args.threads} thread(s)): paths equal to the ROS run's "
        f"{same_paths} of {same_paths + other_paths}\n"
    )
    print("| measurement | p50 | p90 |")
    print("|---|---|---|")
    for name, (p50, p90) in rows:
        print(f"| {name}, ms | {p50:.3f} | {p90:.3f} |")
    checks = {}
    for shape in (run_shape, REFERENCE_SHAPE):
        floor = p50_p90(floors[shape])[0]
        bound = TARGET_FLOOR_FACTOR * floor + step[0]
        checks[f"{shape[0]}x{shape[1]}"] = {"bound_ms": bound, "pass": trip[0] <= bound}
        verdict = "PASS" if trip[0] <= bound else "FAIL"
        print(
            f"| target p50 <= {TARGET_FLOOR_FACTOR:g} x floor({shape[0]}x{shape[1]}) + step: "
            f"{trip[0]:.3f} <= {TARGET_FLOOR_FACTOR:g} x {floor:.3f} + {step[0]:.3f} = {bound:.3f} | {verdict} | |"
        )
    ratio = figures["episodes_per_s"] / local_rate
    print(
        f"| episodes/s: ROS {figures['episodes_per_s']:.1f} vs in-process {local_rate:.1f} | ratio ROS/in-process "
        f"{ratio:.2f} | |"
    )
    batched_rate = in_process(args, checkpoint, contents, ros_paths, batch_size=INPROCESS_BATCH)[0]
    print(
        f"\nconcurrent episodes: the same {episodes} episodes; in-process run_inference batch 1: {local_rate:.1f} "
        f"episodes/s, batch {INPROCESS_BATCH}: {batched_rate:.1f} episodes/s (decoding call only)\n"
    )
    print(
        "| concurrent episodes | evaluate wall s (process start included) | episodes/s (first instruction to last "
        "result) | x N = 1 | / in-process batch 1 | / in-process batched | round trip p50 ms | paths equal N = 1 |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---|")
    concurrency = {}
    for (count, batches), (run_contents, run_wall, _) in sweep.items():
        rate = run_rate(run_contents)
        paths = {
            r["instr_id"]: [step[0] for step in r["trajectory"]]
            for r in (
                episode_messages.parse_episode_result(m.decode().data)
                for m in run_contents.on(messages.TOPIC_EPISODE_RESULT)
            )
        }
        equal = paths == ros_paths
        trip_p50 = float(np.percentile(np.asarray(round_trips(run_contents)) * MS, 50))
        concurrency[f"{count}{' batches' if batches else ''}"] = {
            "wall_s": run_wall,
            "episodes_per_s": rate,
            "round_trip_p50_ms": trip_p50,
            "paths_equal": equal,
        }
        ratios = " | ".join(f"{rate / base:.2f}" for base in (figures["episodes_per_s"], local_rate, batched_rate))
        label = f"{count}, step batches" if batches else str(count)
        print(f"| {label} | {run_wall:.1f} | {rate:.1f} | {ratios} | {trip_p50:.2f} | {'yes' if equal else 'NO'} |")
    figures.update(
        {
            "concurrent_episodes": concurrency,
            "in_process_batched_episodes_per_s": batched_rate,
            "observation_shape": list(run_shape),
            "transport_floor_ms_p50_p90": {f"{r}x{c}": list(p50_p90(v)) for (r, c), v in floors.items()},
            "target_checks": checks,
            "in_process_episodes_per_s": local_rate,
            "ros_over_in_process": ratio,
            "in_process_paths_equal": same_paths,
            "in_process_paths_different": other_paths,
        }
    )
    if args.whole_process:
        figures["whole_process"] = whole_process_table(args, checkpoint, episodes, sweep)
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0 if different == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
