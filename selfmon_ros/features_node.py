"""The ``features`` node: a camera's panorama of each step -> that step's ``/observation`` rows.

It gathers a step's 36 view images from ``/panorama_views`` (``header.frame_id`` =
``<instr_id>/<step>#<view>``), the step's ``/navigable`` and the ``/agent_pose`` stamped like
it, computes the views' ResNet-152 pool5 features (:mod:`selfmon_ros.camera`) and publishes
the step's ``/observation``, the matrix the sim publishes from a features TSV. Only the
announced episode's steps are assembled, each at most once, in order; whatever is stale,
foreign or malformed is logged and counted and changes nothing. Contract:
msg_docs/panorama_views.md; parameters: :data:`PARAMETERS`.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
import torch
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Header

from graph_sim.panorama import N_VIEWS
from selfmon_ros import camera, episode_messages, markers, messages
from selfmon_ros.diagnostics import REPORT_PERIOD_S, NodeStats, diagnostic_msg
from selfmon_ros.messages import Limits, MessageError, NavigableFields, check_minimums, quote
from selfmon_ros.node_main import ParameterSpec, declare_parameters, minimums, publisher, run_node, subscriber
from selfmon_ros.ros_messages import array_msg, navigable_from_msg, read_or_reject

NODE_NAME = "features"
TOPIC_VIEWS = messages.TOPIC_PANORAMA_VIEWS
POSES_KEPT = 8  # recent /agent_pose messages, matched to steps by stamp
# Step 0 of an episode not announced yet is gathered meanwhile (its announcement may still
# be on its way), for at most this many such keys.
MAX_PARKED_STEPS = 2
EXPIRY_CHECK_PERIOD_S = 0.1
CONFIG_ERRORS = (FileNotFoundError, ValueError, ParameterException)  # camera.WeightsError is a ValueError


# -- parameters --------------------------------------------------------------------------


PARAMETERS: dict[str, ParameterSpec] = {
    "weights_file": ParameterSpec(
        "",
        "required: ResNet-152 weights, a torchvision state_dict file "
        "(torch.save(torchvision.models.resnet152(weights=...).state_dict(), path)); read at start, never downloaded",
    ),
    "image_size": ParameterSpec(
        camera.DEFAULT_IMAGE_SIZE,
        "pixels of the shorter side each view is resized to (aspect kept) before the network",
        minimum=camera.MIN_IMAGE_SIZE,
    ),
    "threads": ParameterSpec(0, "torch intra-op threads; 0 = torch's default", minimum=0),
    "batch_size": ParameterSpec(N_VIEWS, "views per forward pass of the network (fewer use less memory)", minimum=1),
    "assembly_timeout": ParameterSpec(
        10.0,
        "seconds (> 0) from a step's first message until all of it (36 views, /navigable, its /agent_pose) "
        "is in; then the step is dropped",
        minimum=0.0,
    ),
    "max_image_side": ParameterSpec(
        2048, "pixels; a view image with a longer side is refused before its pixels are read", minimum=1
    ),
    "max_candidates": ParameterSpec(
        Limits.max_candidates, "navigable candidates per step; a larger /navigable is refused unread", minimum=1
    ),
    "max_instruction_characters": ParameterSpec(
        Limits.max_instruction_characters, "a longer /episode_instruction is refused", minimum=1
    ),
}


@dataclass(frozen=True)
class FeaturesConfig:
    """The node's parameters, validated."""

    weights_file: str
    image_size: int = camera.DEFAULT_IMAGE_SIZE
    threads: int = 0
    batch_size: int = N_VIEWS
    assembly_timeout: float = 10.0
    max_image_side: int = 2048
    max_candidates: int = Limits.max_candidates
    max_instruction_characters: int = Limits.max_instruction_characters

    def __post_init__(self) -> None:
        check_minimums(self, **minimums(PARAMETERS))
        if not self.weights_file:
            raise ValueError(f"parameter 'weights_file' is required: {camera.MAKE_WEIGHTS_HINT}")
        if not self.assembly_timeout > 0.0:
            raise ValueError(f"parameter 'assembly_timeout' must be > 0 seconds, got {self.assembly_timeout}")

    @property
    def limits(self) -> Limits:
        return Limits(max_candidates=self.max_candidates, max_instruction_characters=self.max_instruction_characters)


def load_encoder(config: FeaturesConfig) -> camera.PanoramaEncoder:
    """The network of the configured weights file; a missing or mismatched file is an error naming it."""
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        model = camera.load_weights(config.weights_file)
    except (FileNotFoundError, camera.WeightsError) as error:
        raise type(error)(f"parameter 'weights_file': {error}") from None
    return camera.PanoramaEncoder(model, config.image_size, config.batch_size)


def view_image_msg(key: str, view: int, rgb: np.ndarray, stamp: Time) -> Image:
    """What a camera publishes on ``/panorama_views`` for view ``view`` of step ``key``: rgb8, unpadded rows."""
    pixels = np.ascontiguousarray(rgb, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {pixels.shape}")
    height, width, _ = pixels.shape
    return Image(
        header=Header(stamp=stamp, frame_id=camera.view_tag(key, view)),
        height=height,
        width=width,
        encoding="rgb8",
        is_bigendian=0,
        step=width * 3,
        data=pixels.tobytes(),
    )


# -- the node ----------------------------------------------------------------------------


@dataclass
class _Step:
    """What has arrived of one step: its views (the first of each index), its /navigable."""

    key: str
    instr_id: str
    step: int
    opened: float  # time.monotonic() of its first message
    views: dict[int, np.ndarray] = field(default_factory=dict)
    navigable: NavigableFields | None = None

    def missing(self, poses: Sequence[tuple[tuple[int, int], float]]) -> str:
        parts = [f"{N_VIEWS - len(self.views)} of {N_VIEWS} views"] if len(self.views) < N_VIEWS else []
        if self.navigable is None:
            parts.append(messages.TOPIC_NAVIGABLE)
        elif all(stamp != self.navigable.stamp for stamp, _ in poses):
            sec, nanosec = self.navigable.stamp
            parts.append(f"{messages.TOPIC_AGENT_POSE} stamped {sec}.{nanosec:09d} like its {messages.TOPIC_NAVIGABLE}")
        return ", ".join(parts) or "nothing"


class FeaturesNode(Node):
    """Turns each step's camera views into the step's ``/observation``, in order, each step once."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            self.config = FeaturesConfig(**declare_parameters(self, PARAMETERS))
            self.encoder = load_encoder(self.config)
        except BaseException:
            self.destroy_node()
            raise
        self.limits = self.config.limits
        self.stats = NodeStats("observations_published", "steps_dropped", "messages_rejected")
        self._observation_pub = publisher(self, Float32MultiArray, messages.TOPIC_OBSERVATION)
        self._diagnostics_pub = publisher(self, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
        self._episode: str | None = None  # instr_id of the last announcement
        self._published_upto = -1  # the last step of the episode whose observation went out
        self._newest = -1  # the newest step of the episode gathered: older ones are stale
        self._steps: dict[str, _Step] = {}  # the step being gathered (and parked step-0 keys)
        self._poses: deque[tuple[tuple[int, int], float]] = deque(maxlen=POSES_KEPT)  # (stamp, heading)
        subscriber(self, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, self._on_announcement)
        subscriber(self, PoseStamped, messages.TOPIC_AGENT_POSE, self._on_pose)
        subscriber(self, JointState, messages.TOPIC_NAVIGABLE, self._on_navigable)
        subscriber(self, Image, TOPIC_VIEWS, self._on_view)
        self.create_timer(EXPIRY_CHECK_PERIOD_S, self._expire)
        self.create_timer(REPORT_PERIOD_S, self._report)
        config = self.config
        self.get_logger().info(
            f"ready: ResNet-152 weights {config.weights_file} ({camera.parameter_count(self.encoder.model):,} "
            f"parameters), image_size {config.image_size}, {torch.get_num_threads()} threads, batch_size "
            f"{config.batch_size}; {TOPIC_VIEWS} + {messages.TOPIC_NAVIGABLE} + {messages.TOPIC_AGENT_POSE} -> "
            f"{messages.TOPIC_OBSERVATION}"
        )

    # -- logging (rclpy fixes a call site's severity at its first call: one site per level)
    def _reject(self, text: str) -> None:
        """A message refused (logged with the reason, counted on /diagnostics); nothing else changes."""
        self.stats.counts["messages_rejected"] += 1
        self.get_logger().error(text)

    def _drop(self, step: _Step, reason: str) -> None:
        """A step given up before its observation: logged with what it lacked, counted."""
        del self._steps[step.key]
        self.stats.counts["steps_dropped"] += 1
        self.get_logger().warning(f"dropped step {step.key!r}: {reason}")

    # -- inputs ---------------------------------------------------------------------------
    def _on_announcement(self, message: KeyValue) -> None:
        announced = episode_messages.announcement_or_reject(message.key, message.value, self.limits, self._reject)
        if announced is None:
            return
        first = messages.make_key(announced.instr_id, 0)
        self._episode, self._published_upto = announced.instr_id, -1
        self._newest = 0 if first in self._steps else -1
        for step in list(self._steps.values()):
            if step.key != first:
                self._drop(step, f"episode {announced.instr_id!r} announced")
        self.get_logger().info(f"episode {announced.instr_id!r}: steps of other episodes are refused")
        if first in self._steps:
            self._try_publish(self._steps[first])

    def _on_pose(self, message: PoseStamped) -> None:
        pose = markers.pose_or_reject(message, self._reject)
        if pose is None:
            return
        _, heading = pose
        self._poses.append(((message.header.stamp.sec, message.header.stamp.nanosec), heading))
        for step in list(self._steps.values()):
            self._try_publish(step)

    def _on_navigable(self, message: JointState) -> None:
        fields = read_or_reject(navigable_from_msg, message, self.limits, self._reject)
        if fields is None:
            return
        step = self._gather(fields.key, messages.TOPIC_NAVIGABLE)
        if step is None:
            return
        if step.navigable is not None:
            self._reject(
                f"dropped {messages.TOPIC_NAVIGABLE} {fields.key!r}: a second one for the step (the first is kept)"
            )
            return
        step.navigable = fields
        self._try_publish(step)

    def _on_view(self, message: Image) -> None:
        try:
            image = camera.check_view_image(
                message.header.frame_id,
                message.encoding,
                message.height,
                message.width,
                message.step,
                message.data,
                TOPIC_VIEWS,
                self.config.max_image_side,
            )
        except MessageError as error:
            self._reject(f"dropped: {error}")
            return
        step = self._gather(image.key, TOPIC_VIEWS)
        if step is None:
            return
        where = f"{TOPIC_VIEWS} {camera.view_tag(image.key, image.view)!r}"
        if image.view in step.views:
            self._reject(f"dropped {where}: view {image.view} of the step came already (the first is kept)")
            return
        if step.views:
            size = next(iter(step.views.values())).shape[:2]
            if image.rgb.shape[:2] != size:
                height, width = image.rgb.shape[:2]
                self._reject(
                    f"dropped {where}: {width} x {height} pixels, but the step's views are {size[1]} x {size[0]}"
                )
                return
        step.views[image.view] = image.rgb
        self._try_publish(step)

    def _gather(self, key: str, topic: str) -> _Step | None:
        """Where a valid message of ``key`` goes, or None (logged) when the key is stale or foreign."""
        if key in self._steps:
            return self._steps[key]
        instr_id, number = messages.parse_key(key, topic, "key")
        if instr_id == self._episode:
            if number <= self._published_upto or number < self._newest:
                self._reject(
                    f"dropped {topic} {quote(key)}: stale, episode {instr_id!r} is at step "
                    f"{max(self._newest, self._published_upto + 1)}"
                    + (" (published already)" if number <= self._published_upto else "")
                )
                return None
            for older in [s for s in self._steps.values() if s.instr_id == instr_id]:
                self._drop(older, f"step {number} of the episode began ({older.missing(self._poses)} missing)")
            self._newest = number
        elif number == 0:  # an episode whose announcement may still be on its way
            parked = [s for s in self._steps.values() if s.instr_id != self._episode]
            while len(parked) >= MAX_PARKED_STEPS:
                self._drop(parked.pop(0), f"more than {MAX_PARKED_STEPS} unannounced episodes began")
            self.get_logger().warning(
                f"step {quote(key)} gathered until its {messages.TOPIC_EPISODE_INSTRUCTION}: the last one announced "
                + ("no episode" if self._episode is None else repr(self._episode))
            )
        else:
            announced = "no episode" if self._episode is None else repr(self._episode)
            self._reject(
                f"dropped {topic} {quote(key)}: of episode {quote(instr_id)}, but the last "
                f"{messages.TOPIC_EPISODE_INSTRUCTION} announced {announced}"
            )
            return None
        self._steps[key] = _Step(key, instr_id, number, time.monotonic())
        return self._steps[key]

    # -- the observation ------------------------------------------------------------------
    def _heading_at(self, stamp: tuple[int, int]) -> float | None:
        for pose_stamp, heading in reversed(self._poses):
            if pose_stamp == stamp:
                return heading
        return None

    def _try_publish(self, step: _Step) -> None:
        """Publish the step's observation once all of it is in and its episode is the announced one."""
        if step.instr_id != self._episode or step.navigable is None or len(step.views) < N_VIEWS:
            return
        heading = self._heading_at(step.navigable.stamp)
        if heading is None:
            return
        del self._steps[step.key]
        self._published_upto = max(self._published_upto, step.step)
        started = time.perf_counter()
        try:
            panorama = self.encoder.encode(camera.stack_views(step.views))
            self.stats.step(time.perf_counter() - started)
            rows = camera.observation_rows(panorama, step.navigable.actions, heading)
            fields = messages.flatten_features(step.key, rows)
        except (ValueError, RuntimeError) as error:  # non-finite features, torch out of memory: no observation
            self.stats.counts["steps_dropped"] += 1
            self.get_logger().error(f"dropped step {step.key!r}: {error}")
            return
        self._observation_pub.publish(array_msg(fields))
        self.stats.counts["observations_published"] += 1
        self.get_logger().debug(f"{step.key}: {rows.shape[0]} x {rows.shape[1]} published")

    def _expire(self) -> None:
        now = time.monotonic()
        for step in list(self._steps.values()):
            if now - step.opened > self.config.assembly_timeout:
                timeout = self.config.assembly_timeout
                self._drop(
                    step, f"incomplete after assembly_timeout = {timeout:g} s ({step.missing(self._poses)} missing)"
                )

    def _report(self) -> None:
        """``/diagnostics``: the network's time per panorama, counts, the weights and what is being gathered."""
        gathering = [f"{s.key} ({len(s.views)}/{N_VIEWS} views)" for s in self._steps.values()]
        summary = f"gathering {', '.join(gathering)}" if gathering else "idle"
        extra = {
            "weights_file": str(Path(self.config.weights_file)),
            "image_size": str(self.config.image_size),
            "threads": str(torch.get_num_threads()),
        }
        stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(diagnostic_msg(NODE_NAME, self.stats, summary, extra, stamp))


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run selfmon_ros features --ros-args -p weights_file:=resnet152.pth``."""
    return run_node(NODE_NAME, FeaturesNode, rclpy.spin, CONFIG_ERRORS, args)


if __name__ == "__main__":
    sys.exit(main())
