"""The features node as a process over real DDS, with random ResNet-152 weights and generated images.

This process plays the robot: it announces an episode and publishes each step's
``/agent_pose``, ``/navigable`` and 36 view images, as msg_docs/panorama_views.md says, and
sends stale, foreign and malformed images among them. Each ``/observation`` must carry the
step's key and equal the rows the sim builds (``graph_sim.panorama.candidate_features``)
from the features :mod:`selfmon_ros.camera` computes in this process for the same images;
nothing refused may produce or change one. Views are 72 x 96 pixels, resized to 64.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray

import fixtures
from agent_processes import START_TIMEOUT_S, assert_clean_exit, node_process, ros_node, spin_until
from fixtures import STAR
from graph_sim.panorama import N_VIEWS, candidate_features, navigable
from selfmon_ros import camera, markers, messages
from selfmon_ros.features_node import view_image_msg
from selfmon_ros.node_main import publisher, subscriber
from selfmon_ros.ros_messages import features_from_msg, navigable_msg

IMAGE_SIZE = 64
HEIGHT, WIDTH = 72, 96
ASSEMBLY_TIMEOUT_S = 4.0
QUIET_PERIOD_S = 1.0
TOPIC = messages.TOPIC_PANORAMA_VIEWS
EPISODE = "ep_1"
CONFIG_ERROR_EXIT = 2


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return camera.save_random_weights(tmp_path_factory.mktemp("weights") / "resnet152_random.pth", seed=1)


def features_command(*parameters: str) -> list[str]:
    arguments = [argument for parameter in parameters for argument in ("-p", parameter)]
    return [sys.executable, "-m", "selfmon_ros.features_node", "--ros-args", *arguments]


@dataclass
class Robot:
    """Publishes what a robot with a camera publishes; records /observation and the node's /diagnostics."""

    node: Node
    executor: SingleThreadedExecutor
    observations: list[tuple[str, np.ndarray]] = field(default_factory=list)
    reports: list[dict[str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.announcement = publisher(self.node, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION)
        self.pose = publisher(self.node, PoseStamped, messages.TOPIC_AGENT_POSE)
        self.navigable = publisher(self.node, JointState, messages.TOPIC_NAVIGABLE)
        self.views = publisher(self.node, Image, TOPIC)
        subscriber(self.node, Float32MultiArray, messages.TOPIC_OBSERVATION, self._on_observation)
        subscriber(self.node, DiagnosticArray, messages.TOPIC_DIAGNOSTICS, self._on_diagnostics)

    def _on_observation(self, message: Float32MultiArray) -> None:
        self.observations.append(features_from_msg(message))

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        for status in message.status:
            if status.name == "selfmon_ros: features":
                self.reports.append({value.key: value.value for value in status.values})

    def spin(self) -> None:
        self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.spin()

    def wait(self, condition: Callable[[], bool], what: str, timeout_s: float = START_TIMEOUT_S) -> None:
        assert spin_until(self.executor, condition, timeout_s), f"no {what} within {timeout_s} s"

    def image(self, key: str, view: int, rgb: np.ndarray) -> Image:
        return view_image_msg(key, view, rgb, self.node.get_clock().now().to_msg())


@dataclass
class Step:
    """One step as the robot sends it, and the /observation the sim would publish for the same view features."""

    key: str
    pose: PoseStamped
    navigable: JointState
    views: np.ndarray  # (36, H, W, 3) uint8 RGB
    expected: np.ndarray


def make_step(
    robot: Robot, encoder: camera.PanoramaEncoder, step: int, heading: float, seed: int, episode: str = EPISODE
) -> Step:
    key = messages.make_key(episode, step)
    scan = fixtures.make_scan(STAR)
    candidates = navigable(scan, "c", heading)  # the sim's candidates, views and orientation codes
    stamp = robot.node.get_clock().now().to_msg()
    views = np.random.default_rng(seed).integers(0, 256, (N_VIEWS, HEIGHT, WIDTH, 3), dtype=np.uint8)
    expected = candidate_features(encoder.encode(views), candidates)
    return Step(
        key,
        markers.pose_msg(scan.position("c"), heading, stamp),
        navigable_msg(messages.navigable_fields(key, candidates), stamp),
        views,
        expected,
    )


def assert_observation(observation: tuple[str, np.ndarray], step: Step) -> None:
    key, matrix = observation
    assert key == step.key
    assert matrix.shape == step.expected.shape == (8, camera.FEATURE_DIM + 128)  # STOP + the hub's 7 neighbours
    scale = np.abs(step.expected).max()
    np.testing.assert_allclose(matrix, step.expected, rtol=0, atol=1e-6 * scale)
    np.testing.assert_array_equal(matrix[:, camera.FEATURE_DIM :], step.expected[:, camera.FEATURE_DIM :])


@pytest.mark.ros
def test_observations_are_keyed_to_the_images_step_and_equal_the_core_s_rows(
    weights_file: Path, node_env, tmp_path: Path
) -> None:
    torch.set_num_threads(1)
    encoder = camera.PanoramaEncoder(camera.load_weights(weights_file), IMAGE_SIZE)
    parameters = (
        f"weights_file:={weights_file}",
        f"image_size:={IMAGE_SIZE}",
        "threads:=1",
        f"assembly_timeout:={ASSEMBLY_TIMEOUT_S}",
    )
    with (
        node_process("features", features_command(*parameters), node_env, tmp_path) as features,
        ros_node("features_test_robot") as (node, executor),
    ):
        robot = Robot(node, executor)
        features.wait_log("ready: ResNet-152 weights", spin=robot.spin)
        robot.wait(
            lambda: (
                all(p.get_subscription_count() for p in (robot.announcement, robot.pose, robot.navigable, robot.views))
                and node.count_publishers(messages.TOPIC_OBSERVATION) > 0
            ),
            "discovery of the features node",
        )

        def expect(text: str) -> None:
            features.wait_log(text, spin=robot.spin)

        robot.announcement.publish(KeyValue(key=EPISODE, value="walk to the hub and stop"))
        expect(f"episode '{EPISODE}'")
        rgb = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
        robot.views.publish(robot.image("other_9/3", 0, rgb))  # foreign: not the announced episode
        expect("of episode 'other_9', but the last /episode_instruction announced 'ep_1'")
        mono = robot.image(f"{EPISODE}/0", 1, rgb)
        mono.encoding = "mono8"
        robot.views.publish(mono)
        expect("field 'encoding': 'mono8' is not one of rgb8")
        untagged = robot.image(f"{EPISODE}/0", 2, rgb)
        untagged.header.frame_id = f"{EPISODE}/0"
        robot.views.publish(untagged)
        expect("expected '<instr_id>/<step>#<view>', got 'ep_1/0'")
        short = robot.image(f"{EPISODE}/0", 3, rgb)
        short.data = bytes(len(short.data) - 1)
        robot.views.publish(short)
        expect(f"{HEIGHT * WIDTH * 3 - 1} bytes, expected step x height")
        rejected = 4

        # Step 0: pose, /navigable, then the views, among them a second view 5 and a view of another size.
        first = make_step(robot, encoder, 0, heading=0.4, seed=10)
        robot.pose.publish(first.pose)
        robot.navigable.publish(first.navigable)
        for view in range(N_VIEWS):
            robot.views.publish(robot.image(first.key, view, first.views[view]))
            if view == 5:
                robot.views.publish(robot.image(first.key, 5, rgb))
                robot.views.publish(robot.image(first.key, 6, np.zeros((40, 40, 3), dtype=np.uint8)))
        expect("view 5 of the step came already (the first is kept)")
        expect(f"40 x 40 pixels, but the step's views are {WIDTH} x {HEIGHT}")
        rejected += 2
        robot.wait(lambda: len(robot.observations) == 1, f"/observation of {first.key}")
        assert_observation(robot.observations[0], first)

        # The published step again: stale, whatever the topic.
        robot.views.publish(robot.image(first.key, 3, first.views[3]))
        robot.navigable.publish(first.navigable)
        expect(f"dropped /navigable '{first.key}': stale")
        rejected += 2

        # Step 1, turned: the views first, the pose last. World-frame views: other rows per candidate.
        second = make_step(robot, encoder, 1, heading=2.8, seed=11)
        for view in range(N_VIEWS):
            robot.views.publish(robot.image(second.key, view, second.views[view]))
        robot.navigable.publish(second.navigable)
        robot.spin_for(0.3)
        assert len(robot.observations) == 1  # no pose stamped like its /navigable yet
        robot.pose.publish(second.pose)
        robot.wait(lambda: len(robot.observations) == 2, f"/observation of {second.key}")
        assert_observation(robot.observations[1], second)

        # Step 2 lacks a view: dropped after assembly_timeout, without an observation.
        third = make_step(robot, encoder, 2, heading=math.pi, seed=12)
        robot.pose.publish(third.pose)
        robot.navigable.publish(third.navigable)
        for view in range(N_VIEWS - 1):
            robot.views.publish(robot.image(third.key, view, third.views[view]))
        expect("dropped step 'ep_1/2': incomplete after assembly_timeout = 4 s (1 of 36 views missing)")

        # A new episode whose step 0 comes before its announcement: gathered, published once announced.
        fourth = make_step(robot, encoder, 0, heading=1.0, seed=13, episode="ep_2")
        robot.pose.publish(fourth.pose)
        robot.navigable.publish(fourth.navigable)
        for view in range(N_VIEWS):
            robot.views.publish(robot.image(fourth.key, view, fourth.views[view]))
        expect("step 'ep_2/0' gathered until its /episode_instruction: the last one announced 'ep_1'")
        robot.spin_for(QUIET_PERIOD_S)
        assert len(robot.observations) == 2
        robot.announcement.publish(KeyValue(key="ep_2", value="walk on"))
        robot.wait(lambda: len(robot.observations) == 3, f"/observation of {fourth.key}")
        assert_observation(robot.observations[2], fourth)
        robot.spin_for(QUIET_PERIOD_S)
        assert [key for key, _ in robot.observations] == [first.key, second.key, fourth.key]

        def reported() -> bool:
            last = robot.reports[-1] if robot.reports else {}
            return (last.get("messages_rejected"), last.get("observations_published"), last.get("steps_dropped")) == (
                str(rejected), "3", "1"
            )  # fmt: skip

        robot.wait(reported, "/diagnostics with the counts", timeout_s=5.0)
        assert float(robot.reports[-1]["step_latency_p50_ms"]) > 0
        assert robot.reports[-1]["image_size"] == str(IMAGE_SIZE) and robot.reports[-1]["threads"] == "1"
        assert_clean_exit(features, features.interrupt())


@pytest.mark.ros
def test_a_missing_or_mismatched_weights_file_stops_the_node_at_start(node_env, tmp_path: Path) -> None:
    partial = tmp_path / "partial.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, partial)
    cases = [
        ((), "features: error: parameter 'weights_file' is required"),
        ((f"weights_file:={tmp_path / 'nowhere.pth'}",), f"parameter 'weights_file': {tmp_path / 'nowhere.pth'}: "),
        ((f"weights_file:={partial}",), f"parameter 'weights_file': {partial}: key 'bn1.weight' is missing"),
    ]
    for parameters, message in cases:
        result = subprocess.run(
            features_command(*parameters), env=node_env, capture_output=True, text=True, timeout=START_TIMEOUT_S
        )
        assert result.returncode == CONFIG_ERROR_EXIT, result.stdout + result.stderr
        assert message in result.stderr and "Traceback" not in result.stderr, result.stderr
