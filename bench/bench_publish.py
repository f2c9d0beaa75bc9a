#!/usr/bin/env python3
"""Benchmark what one rclpy publish costs, by number of reader processes, over loopback DDS.

The sim and the agent publish about ten messages per step; this says how much of a
publish is the message's conversion and serialisation (which publishing pre-serialised
bytes would save) and how much is delivery to each reader. For the step's three kinds of
message (a ``PoseStamped`` on ``/agent_pose``, a ``JointState`` of 7 actions on
``/navigable``, a 7 x ``--feature-dim`` ``Float32MultiArray`` on ``/observation``, each
built by the nodes' own message code and published with its topic's QoS, on the
project's loopback profile) it times ``--messages`` publishes of the message object and
of its serialised bytes, with 0, 1 and 2 reader processes subscribed, and
``serialize_message`` alone. Prints µs per call, best of ``--repeats`` interleaved rounds.

    .venv/bin/python bench/bench_publish.py [--messages 2000] [--repeats 3] [--feature-dim 132]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from selfmon_ros.ros_env import apply_loopback_env  # noqa: E402

READER_MATCH_TIMEOUT_S = 20.0  # for the reader processes to start and be discovered
READER_LIFETIME_S = 300.0  # a reader exits by itself after this, whatever happens here
SPIN_EVERY = 10  # publishes between two non-blocking spins of the publisher's node


def _topics() -> dict:
    """kind -> (the topic whose QoS it is published with, its message type)."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float32MultiArray

    from selfmon_ros import messages

    return {
        "PoseStamped": (messages.TOPIC_AGENT_POSE, PoseStamped),
        "JointState": (messages.TOPIC_NAVIGABLE, JointState),
        "Float32MultiArray": (messages.TOPIC_OBSERVATION, Float32MultiArray),
    }


def read(prefix: str) -> int:
    """A reader process: subscribes to the three topics until stdin closes (or READER_LIFETIME_S)."""
    import selectors

    import rclpy

    from selfmon_ros.ros_messages import qos_profile

    rclpy.init()
    node = rclpy.create_node("bench_publish_reader")
    for kind, (topic, msg_type) in _topics().items():
        node.create_subscription(msg_type, f"/{prefix}_{kind}", lambda _message: None, qos_profile(topic))
    watch = selectors.DefaultSelector()
    watch.register(sys.stdin, selectors.EVENT_READ)
    deadline = time.monotonic() + READER_LIFETIME_S
    while time.monotonic() < deadline and not watch.select(timeout=0):
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def sample_messages(feature_dim: int) -> dict:
    """One message of each kind, shaped like a step of the synthetic benchmark."""
    import numpy as np
    from builtin_interfaces.msg import Time

    from selfmon_ros import markers, messages
    from selfmon_ros.ros_messages import array_msg, navigable_msg

    stamp = Time(sec=1, nanosec=2)
    key = messages.make_key("20000000_0", 3)
    names = [messages.STOP_NAME] + [uuid.UUID(int=i).hex for i in range(1, 7)]
    values = np.full(len(names), 0.5)
    values[0] = 0.0  # STOP's columns
    features = np.full((len(names), feature_dim), 0.25, dtype=np.float32)
    features[0] = 0.0  # STOP's row
    return {
        "PoseStamped": markers.pose_msg(np.array([1.0, 2.0, 0.5]), 0.7, stamp),
        "JointState": navigable_msg(messages.check_navigable(key, names, values, values, values), stamp),
        "Float32MultiArray": array_msg(messages.flatten_features(key, features)),
    }


def time_publishes(publisher, payload, count: int, node) -> float:
    import rclpy

    start = time.perf_counter()
    for i in range(count):
        publisher.publish(payload)
        if i % SPIN_EVERY == 0:
            rclpy.spin_once(node, timeout_sec=0)  # what a node's executor does between callbacks
    return (time.perf_counter() - start) / count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=2000, help="timed publishes per cell and round")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds; the best is reported")
    parser.add_argument("--feature-dim", type=int, default=132, help="F of the observation-like array")
    parser.add_argument("--read", metavar="PREFIX", help=argparse.SUPPRESS)  # run as a reader process
    args = parser.parse_args()
    apply_loopback_env()
    if args.read:
        return read(args.read)

    import rclpy
    from rclpy.serialization import serialize_message

    from selfmon_ros.ros_messages import qos_profile

    samples = sample_messages(args.feature_dim)
    raw = {kind: serialize_message(message) for kind, message in samples.items()}
    rclpy.init()
    node = rclpy.create_node("bench_publish")
    results: dict[tuple[int, str, str], float] = {}
    try:
        for readers in (0, 1, 2):
            prefix = f"bench_publish_{os.getpid()}_{readers}"
            publishers = {
                kind: node.create_publisher(msg_type, f"/{prefix}_{kind}", qos_profile(topic))
                for kind, (topic, msg_type) in _topics().items()
            }
            command = [sys.executable, str(Path(__file__).resolve()), "--read", prefix]
            children = [subprocess.Popen(command, stdin=subprocess.PIPE) for _ in range(readers)]
            try:
                deadline = time.monotonic() + READER_MATCH_TIMEOUT_S
                while any(p.get_subscription_count() < readers for p in publishers.values()):
                    if time.monotonic() > deadline or any(child.poll() is not None for child in children):
                        raise RuntimeError(
                            f"{readers} reader process(es) not matched within {READER_MATCH_TIMEOUT_S} s"
                        )
                    rclpy.spin_once(node, timeout_sec=0.05)
                for _ in range(args.repeats):
                    for kind in samples:
                        for form, payload in (("message", samples[kind]), ("bytes", raw[kind])):
                            seconds = time_publishes(publishers[kind], payload, args.messages, node)
                            cell = (readers, kind, form)
                            results[cell] = min(results.get(cell, float("inf")), seconds)
            finally:
                for child in children:
                    child.stdin.close()  # the reader's signal to exit
                for child in children:
                    try:
                        child.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        child.kill()
                        child.wait()
                for publisher in publishers.values():
                    node.destroy_publisher(publisher)
        serialise = {}
        for kind, message in samples.items():
            start = time.perf_counter()
            for _ in range(args.messages):
                serialize_message(message)
            serialise[kind] = (time.perf_counter() - start) / args.messages
    finally:
        node.destroy_node()
        rclpy.shutdown()

    print(
        f"µs per publish, best of {args.repeats} rounds of {args.messages}; each topic's QoS, loopback profile; "
        f"observation-like array 7 x {args.feature_dim}\n"
    )
    print(
        "| message | bytes | serialize_message | "
        + " | ".join(f"{r} reader(s): message / bytes" for r in (0, 1, 2))
        + " |"
    )
    print("|---|---:|---:|" + "---:|" * 3)
    for kind in samples:
        cells = " | ".join(
            f"{results[(r, kind, 'message')] * 1e6:.1f} / {results[(r, kind, 'bytes')] * 1e6:.1f}" for r in (0, 1, 2)
        )
        print(f"| {kind} | {len(raw[kind])} | {serialise[kind] * 1e6:.1f} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
