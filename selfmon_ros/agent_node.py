"""The ``agent`` node: the self-monitoring agent answering the sim's observations over ROS 2.

It subscribes ``/instruction`` (transient-local, so a late agent still gets the current
one) and the two halves of every step's observation (``/navigable`` and ``/observation``),
pairs the halves by their key ``"<instr_id>/<step>"``, and runs one decoder step of the
agent core (:class:`selfmon_ros.agent.stepper.EpisodeStepper`: co-grounding + progress
monitor, greedy or progress inference) per observation. Per answered step it publishes
``/chosen_viewpoint`` (a viewpoint id of the step's ``/navigable`` or ``STOP``), then,
when the decoder ran on the step, ``/progress`` (the monitor's estimate p in [-1, 1]
mapped to (p + 1) / 2 in [0, 1]) and ``/text_attention`` (one weight per instruction
token, keyed like the step).

Every ``/instruction`` starts a new episode from wherever the sim stands: the decoder
state is dropped and the next observation is the episode's first step. Nothing a
publisher sends can stop the node: a malformed message (wrong array length, NaN or inf,
a key that does not parse, halves that disagree, features of the wrong width), an empty
instruction, and a stale key (a step already answered, an episode other than the one of
the last instruction) are logged with the reason and dropped. Words outside the
checkpoint's vocabulary are encoded as ``<unk>`` and named in a warning; an instruction
longer than ``max_words`` tokens is truncated with a warning.

The agent advertises ``/chosen_viewpoint`` -- which is what makes a sim consider it
connected (``wait_for_agent``) -- only once its ``/navigable`` and ``/observation`` readers
have matched a publisher each: DDS drops volatile messages from a writer the reader has not
matched yet, so a sim that saw the agent before the agent saw the sim could publish a
first step the agent never receives.

Parameters are read once at start (``--ros-args --params-file config/agent.yaml``); see
:data:`PARAMETERS`.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import torch
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.publisher import Publisher
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, String

from graph_sim.formats import FormatError
from selfmon_ros import messages
from selfmon_ros.node_main import EXIT_CONFIG_ERROR, run_node  # noqa: F401  (exit status of main)
from selfmon_ros.agent.checkpoint import load_agent
from selfmon_ros.agent.inference import GREEDY, PROGRESS
from selfmon_ros.agent.stepper import ActionSet, Decision, EpisodeStepper, StepperError, report_warnings
from selfmon_ros.messages import STOP_NAME, MessageError, NavigableFields
from selfmon_ros.ros_messages import (
    array_msg,
    features_from_msg,
    navigable_from_msg,
    qos_profile,
    string_msg,
)

NODE_NAME = "agent"
NODE_MODES = (GREEDY, PROGRESS)
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "data" / "compact_synthetic.pt"
# Halves waiting for their other half; a sim publishes both at once, so only a broken or
# foreign publisher leaves more than one or two keys open.
MAX_OPEN_KEYS = 8
# How long a step 0 that arrived ahead of its instruction is kept for it (the sim waits at
# most 1 s for the instruction's acknowledgement before publishing step 0).
PARKED_KEY_LIFETIME_S = 2.0
HEARING_CHECK_PERIOD_S = 0.05  # how often, until a sim is heard, the observation readers' matches are checked
MAX_LOGGED_CHARACTERS = 200  # of an instruction, in the log line that announces its episode
CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, ParameterException, RuntimeError)


def progress_to_unit(progress: float) -> float:
    """The monitor's tanh output p in [-1, 1] as a completeness fraction (p + 1) / 2 in [0, 1]."""
    return min(1.0, max(0.0, (float(progress) + 1.0) / 2.0))


# -- parameters --------------------------------------------------------------------------


@dataclass(frozen=True)
class ParameterSpec:
    default: Any
    description: str


PARAMETERS: dict[str, ParameterSpec] = {
    "checkpoint": ParameterSpec("", "agent checkpoint (a .pt written by `python -m selfmon_ros.agent train`); "
                                    f"empty = the shipped {DEFAULT_CHECKPOINT.parent.name}/{DEFAULT_CHECKPOINT.name}"),
    "mode": ParameterSpec(PROGRESS, "greedy (most probable action) | progress (progress inference: walk back "
                                    "when the monitor's estimate falls)"),
    "device": ParameterSpec("cpu", "torch device of the model: cpu, cuda, cuda:<n>"),
    "max_backtracks": ParameterSpec(-1, "progress inference: moves walked back per episode at most; "
                                        "-1 = the checkpoint's max_steps"),
    "threads": ParameterSpec(0, "torch intra-op threads; 0 = torch's default"),
}


@dataclass(frozen=True)
class AgentNodeConfig:
    """The node's parameters, validated."""

    checkpoint: str
    mode: str
    device: str
    max_backtracks: int
    threads: int

    def __post_init__(self) -> None:
        if self.mode not in NODE_MODES:
            raise ValueError(f"parameter 'mode' must be one of {NODE_MODES}, got {self.mode!r}")
        if self.max_backtracks < -1:
            raise ValueError(f"parameter 'max_backtracks' must be >= 0, or -1 for max_steps, got {self.max_backtracks}")
        if self.threads < 0:
            raise ValueError(f"parameter 'threads' must be >= 0, got {self.threads}")

    def checkpoint_path(self) -> Path:
        """The checkpoint to load; a missing shipped default is an error that names its path."""
        if self.checkpoint:
            path = Path(self.checkpoint).expanduser()
            if not path.is_file():
                raise FileNotFoundError(f"parameter 'checkpoint': no such file: {path}")
            return path
        if not DEFAULT_CHECKPOINT.is_file():
            raise FileNotFoundError(
                f"parameter 'checkpoint' is not set and the shipped default checkpoint is missing: "
                f"{DEFAULT_CHECKPOINT} (set -p checkpoint:=<file.pt>)"
            )
        return DEFAULT_CHECKPOINT

    def torch_device(self) -> torch.device:
        try:
            device = torch.device(self.device)
        except RuntimeError as error:
            raise ValueError(f"parameter 'device': {error}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"parameter 'device' is {self.device!r}, but torch sees no CUDA device")
        return device


def declare_parameters(node: Node) -> AgentNodeConfig:
    values = {}
    for name, spec in PARAMETERS.items():
        descriptor = ParameterDescriptor(description=spec.description, read_only=True)
        values[name] = node.declare_parameter(name, spec.default, descriptor).value
    return AgentNodeConfig(**values)


def load_stepper(config: AgentNodeConfig) -> tuple[EpisodeStepper, Path, str]:
    """The stepper of the configured checkpoint, and a line describing it for the log."""
    if config.threads:
        torch.set_num_threads(config.threads)
    path = config.checkpoint_path()
    model, checkpoint = load_agent(path, config.torch_device())
    cfg = checkpoint.config
    stepper = EpisodeStepper(model, checkpoint.vocab, cfg, config.mode,
                             None if config.max_backtracks < 0 else config.max_backtracks)
    summary = (f"checkpoint {path} (arch {cfg.arch}, iteration {checkpoint.iteration}, {len(checkpoint.vocab)} words, "
               f"feature_dim {cfg.feature_dim}, max_steps {cfg.max_steps}); mode {config.mode}"
               + (f", max_backtracks {stepper.max_backtracks}" if config.mode == PROGRESS else "")
               + f", device {config.device}; at most {stepper.max_moves} moves per episode")
    return stepper, path, summary


# -- the node ----------------------------------------------------------------------------


@dataclass
class _Halves:
    navigable: NavigableFields | None = None
    features: np.ndarray | None = None


class AgentNode(Node):
    """One agent: answers every complete observation of the episode of the latest instruction."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            self.config = declare_parameters(self)
            self.stepper, self.checkpoint_path, summary = load_stepper(self.config)
        except BaseException:
            self.destroy_node()
            raise
        self._chosen_pub: Publisher | None = None  # created by _advertise_when_heard
        self._progress_pub = self.create_publisher(Float32, messages.TOPIC_PROGRESS, qos_profile(messages.TOPIC_PROGRESS))
        self._attention_pub = self.create_publisher(Float32MultiArray, messages.TOPIC_TEXT_ATTENTION,
                                                    qos_profile(messages.TOPIC_TEXT_ATTENTION))
        self.create_subscription(String, messages.TOPIC_INSTRUCTION, self._on_instruction,
                                 qos_profile(messages.TOPIC_INSTRUCTION))
        self._navigable_sub = self.create_subscription(JointState, messages.TOPIC_NAVIGABLE, self._on_navigable,
                                                       qos_profile(messages.TOPIC_NAVIGABLE))
        self._observation_sub = self.create_subscription(Float32MultiArray, messages.TOPIC_OBSERVATION,
                                                         self._on_observation, qos_profile(messages.TOPIC_OBSERVATION))
        self._hearing_timer = self.create_timer(HEARING_CHECK_PERIOD_S, self._advertise_when_heard)

        self._open: OrderedDict[str, _Halves] = OrderedDict()
        self._instruction: str | None = None
        self._episode_id: str | None = None  # instr_id of the keys since the last instruction
        self._answered_step = -1  # last step answered in this episode
        # A step 0 that arrived ahead of its instruction: (monotonic time, key, navigable, features).
        self._parked: tuple[float, str, NavigableFields, np.ndarray] | None = None
        self._info(f"ready: {summary}")
        if not self.stepper.model.has_progress_monitor:
            self._warn(f"the model has no progress monitor: nothing is published on {messages.TOPIC_PROGRESS}")

    def _advertise_when_heard(self) -> None:
        """Create the /chosen_viewpoint publisher once both observation readers hear a publisher."""
        if self._navigable_sub.get_publisher_count() and self._observation_sub.get_publisher_count():
            self._advertise()

    def _advertise(self) -> Publisher:
        if self._chosen_pub is None:
            self._chosen_pub = self.create_publisher(String, messages.TOPIC_CHOSEN_VIEWPOINT,
                                                     qos_profile(messages.TOPIC_CHOSEN_VIEWPOINT))
            self._hearing_timer.cancel()
            self._info(f"hearing {messages.TOPIC_NAVIGABLE} and {messages.TOPIC_OBSERVATION}: "
                       f"{messages.TOPIC_CHOSEN_VIEWPOINT} advertised")
        return self._chosen_pub

    # -- logging (rclpy fixes a call site's severity at its first call: one site per level)
    def _info(self, text: str) -> None:
        self.get_logger().info(text)

    def _warn(self, text: str) -> None:
        self.get_logger().warning(text)

    def _error(self, text: str) -> None:
        self.get_logger().error(text)

    def _debug(self, text: str) -> None:
        self.get_logger().debug(text)

    # -- instruction -----------------------------------------------------------------------
    def _on_instruction(self, message: String) -> None:
        text = message.data
        if not text.strip():
            self._error(f"topic {messages.TOPIC_INSTRUCTION}, field 'data': empty instruction ignored "
                        f"(the current episode goes on)")
            return
        if text == self._instruction and self._answered_step < 0:
            # The same text again before any step (a human's instruction heard directly and
            # relayed by the sim): the episode has not begun, nothing to reset.
            self._debug(f"{messages.TOPIC_INSTRUCTION} repeated before the first step: ignored")
            return
        interrupted = self._episode_id if self.stepper.active and self._answered_step >= 0 else None
        report = self.stepper.start(text)
        # Open halves are kept: one may be the new episode's step 0, the other half to come;
        # halves of the old episode are refused as stale once paired (or evicted unpaired).
        self._instruction, self._episode_id, self._answered_step = text, None, -1
        reset = f" (episode {interrupted} interrupted)" if interrupted is not None else ""
        shown = text if len(text) <= MAX_LOGGED_CHARACTERS else text[:MAX_LOGGED_CHARACTERS] + "..."
        self._info(f"new episode{reset}: {report.token_count} tokens: {shown!r}")
        for line in report_warnings(report, self.stepper.cfg.max_words):
            self._warn(f"{messages.TOPIC_INSTRUCTION}: {line}")
        parked, self._parked = self._parked, None
        if parked is not None:
            parked_at, key, navigable, features = parked
            if time.monotonic() - parked_at <= PARKED_KEY_LIFETIME_S:
                self._act(key, navigable, features)
            else:
                self._error(f"dropped key {key!r}: no {messages.TOPIC_INSTRUCTION} within "
                            f"{PARKED_KEY_LIFETIME_S:g} s of it")

    # -- observation halves ---------------------------------------------------------------
    def _on_navigable(self, message: JointState) -> None:
        try:
            fields = navigable_from_msg(message)
        except MessageError as error:
            self._error(f"dropped: {error}")
            return
        self._half(fields.key).navigable = fields
        self._try_pair(fields.key)

    def _on_observation(self, message: Float32MultiArray) -> None:
        try:
            key, matrix = features_from_msg(message)
        except MessageError as error:
            self._error(f"dropped: {error}")
            return
        self._half(key).features = matrix
        self._try_pair(key)

    def _half(self, key: str) -> _Halves:
        if key not in self._open:
            self._open[key] = _Halves()
            while len(self._open) > MAX_OPEN_KEYS:
                dropped, _ = self._open.popitem(last=False)
                self._error(f"dropped key {dropped!r}: its other half did not arrive "
                            f"before {MAX_OPEN_KEYS} newer keys")
        return self._open[key]

    def _try_pair(self, key: str) -> None:
        halves = self._open[key]
        if halves.navigable is None or halves.features is None:
            return
        del self._open[key]
        try:
            messages.check_pair(halves.navigable, key, halves.features)
        except MessageError as error:
            self._error(f"dropped: {error}")
            return
        self._act(key, halves.navigable, halves.features)

    # -- acting ---------------------------------------------------------------------------
    def _act(self, key: str, navigable: NavigableFields, features: np.ndarray) -> None:
        instr_id, step = messages.parse_key(key, messages.TOPIC_NAVIGABLE, "header.frame_id")
        if self._instruction is None:
            self._park_or_drop(key, navigable, features, f"no {messages.TOPIC_INSTRUCTION} received yet")
            return
        if self._episode_id is None:
            self._episode_id = instr_id
        elif instr_id != self._episode_id:
            self._park_or_drop(key, navigable, features,
                               f"stale: of episode {instr_id!r}, but the last {messages.TOPIC_INSTRUCTION} "
                               f"began episode {self._episode_id!r}")
            return
        elif step <= self._answered_step:
            self._park_or_drop(key, navigable, features, f"stale: step {self._answered_step} of episode "
                               f"{instr_id!r} is answered already")
            return
        observed = ActionSet(navigable.names, navigable.headings, navigable.elevations, navigable.distances, features)
        try:
            decision = self.stepper.step(observed)
        except StepperError as error:
            self._error(f"dropped key {key!r}: {error}")
            return
        self._answered_step = step
        self._publish(key, decision)

    def _park_or_drop(self, key: str, navigable: NavigableFields, features: np.ndarray, reason: str) -> None:
        """A step 0 may precede its instruction (a new sim whose instruction reader match lagged): keep it."""
        if messages.parse_key(key, messages.TOPIC_NAVIGABLE, "header.frame_id")[1] == 0:
            self._parked = (time.monotonic(), key, navigable, features)
            self._warn(f"key {key!r} held until the next {messages.TOPIC_INSTRUCTION}: {reason}")
        else:
            self._error(f"dropped key {key!r}: {reason}")

    def _publish(self, key: str, decision: Decision) -> None:
        choice = STOP_NAME if decision.viewpoint is None else decision.viewpoint
        self._advertise().publish(string_msg(choice))  # a step can only come from a publisher we hear
        if decision.progress is not None:
            self._progress_pub.publish(Float32(data=progress_to_unit(decision.progress)))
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
