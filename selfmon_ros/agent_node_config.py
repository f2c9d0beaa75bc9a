"""The agent node's parameters, validated (:class:`AgentNodeConfig`), and the stepper they load at start.

Each parameter's meaning and default is its description in :data:`PARAMETERS`; the node is in
:mod:`selfmon_ros.agent_node`. Also the two ROS-free helpers it applies: freed memory handed back
between episodes, and the monitor's output in the unit of /progress.
"""

from __future__ import annotations

import ctypes
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from rclpy.exceptions import ParameterException

from graph_sim.formats import FormatError
from selfmon_ros import messages
from selfmon_ros.agent.checkpoint import load_agent
from selfmon_ros.agent.checkpoint_header import DEFAULT_CHECKPOINT, checkpoint_file
from selfmon_ros.agent.config import WEIGHT_PRECISIONS, AgentConfig
from selfmon_ros.agent.folded import ProjectionCache, check_precision
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.modes import GREEDY, PROGRESS, ROLLBACK, ROLLBACK_WIDTH
from selfmon_ros.agent.stepper import EpisodeStepper
from selfmon_ros.agent.vocab import Vocabulary
from selfmon_ros.messages import Limits, check_minimums
from selfmon_ros.node_main import RECORDERS, UNRECORDED_TOPICS, ParameterSpec, minimums

NODE_MODES = (GREEDY, PROGRESS, ROLLBACK)
# What a bad parameter or checkpoint raises at start: the node exits 2 with the message, no traceback.
CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, ParameterException, RuntimeError)


def release_free_memory() -> None:
    """glibc's ``malloc_trim``: hand freed heap pages back, so a long-running node's RSS stays flat."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


try:
    _LIBC: ctypes.CDLL | None = ctypes.CDLL("libc.so.6") if sys.platform == "linux" else None
except OSError:
    _LIBC = None


def progress_to_unit(progress: float) -> float:
    """The monitor's tanh output p in [-1, 1] as a completeness fraction (p + 1) / 2 in [0, 1]."""
    return min(1.0, max(0.0, (float(progress) + 1.0) / 2.0))


# -- parameters --------------------------------------------------------------------------


PARAMETERS: dict[str, ParameterSpec] = {
    "checkpoint": ParameterSpec(
        "",
        "agent checkpoint (a .pt written by `python -m selfmon_ros.agent train`); "
        f"empty = the shipped {DEFAULT_CHECKPOINT.parent.name}/{DEFAULT_CHECKPOINT.name}",
    ),
    "mode": ParameterSpec(
        PROGRESS,
        "greedy (most probable action) | progress (progress inference: walk back when the monitor's estimate "
        "falls) | rollback (the released code's progress inference: try the candidates, take the first that "
        "raises the estimate, else the best); settable at run time, applies from the next episode",
        read_only=False,
    ),
    "device": ParameterSpec("cpu", "torch device of the model: cpu, cuda, cuda:<n>"),
    "max_backtracks": ParameterSpec(
        -1,
        "progress inference: moves walked back per episode at most; -1 = the checkpoint's max_steps; "
        "settable at run time, applies from the next episode",
        minimum=-1,
        read_only=False,
    ),
    "progress_margin": ParameterSpec(
        0.0,
        "progress inference: walk back only when the monitor's estimate falls by more than this (0 = any fall)",
        minimum=0.0,
    ),
    "rollback_width": ParameterSpec(
        ROLLBACK_WIDTH,
        f"rollback: candidates weighed per viewpoint (default {ROLLBACK_WIDTH}, the released code's beam size)",
        minimum=1,
    ),
    "threads": ParameterSpec(0, "torch intra-op threads; 0 = torch's default", minimum=0),
    "weight_precision": ParameterSpec(
        "",
        "how the decoder stores its weights: float32, or float16 / int8 (CPU only: fewer bytes read per step, "
        "a faster step at a new viewpoint, at some rounding); empty = the checkpoint's weight_precision",
    ),
    "cache_mb": ParameterSpec(
        2.0,
        "megabytes of the projection cache (g(v) and tables of viewpoints seen, reused "
        "on revisits); bounds the node's memory; 0 = bounded only by its 4096 "
        "viewpoints, as in-process inference, whose results it then equals bit for bit",
        minimum=0.0,
    ),
    "max_candidates": ParameterSpec(
        Limits.max_candidates,
        "navigable candidates per step; a larger /navigable or /observation is refused unread",
        minimum=1,
    ),
    "max_feature_values": ParameterSpec(
        Limits.max_feature_values, "values per candidate feature row; a wider /observation is refused unread", minimum=1
    ),
    "max_instruction_characters": ParameterSpec(
        Limits.max_instruction_characters, "a longer /episode_instruction is refused", minimum=1
    ),
    "concurrent_episodes": ParameterSpec(
        1,
        f"announced episodes answered at once (1..{messages.MAX_BATCHED_EPISODES}; the sim's "
        "concurrent_episodes); past it an ended episode is forgotten first, else the one least recently announced "
        "or answered: with 1, a new announcement ends the previous episode",
        minimum=1,
    ),
    "recorders": RECORDERS,
    "unrecorded_topics": UNRECORDED_TOPICS,
}


@dataclass(frozen=True)
class AgentNodeConfig:
    """The node's parameters, validated."""

    checkpoint: str
    mode: str
    device: str
    max_backtracks: int
    threads: int
    progress_margin: float = 0.0
    rollback_width: int = ROLLBACK_WIDTH
    cache_mb: float = 2.0
    weight_precision: str = ""
    max_candidates: int = Limits.max_candidates
    max_feature_values: int = Limits.max_feature_values
    max_instruction_characters: int = Limits.max_instruction_characters
    concurrent_episodes: int = 1
    recorders: int = 0
    unrecorded_topics: tuple[str, ...] = ()

    @property
    def limits(self) -> Limits:
        return Limits(self.max_candidates, self.max_feature_values, self.max_instruction_characters)

    def __post_init__(self) -> None:
        self.limits  # noqa: B018  (validates the limits)
        messages.check_unrecorded(self.unrecorded_topics, "parameter 'unrecorded_topics'")
        if self.concurrent_episodes > messages.MAX_BATCHED_EPISODES:
            raise ValueError(
                f"parameter 'concurrent_episodes' must be at most {messages.MAX_BATCHED_EPISODES} (the depth of "
                f"{messages.TOPIC_EPISODE_INSTRUCTION}'s history), got {self.concurrent_episodes}"
            )
        if self.mode not in NODE_MODES:
            raise ValueError(f"parameter 'mode' must be one of {NODE_MODES}, got {self.mode!r}")
        precision = self.weight_precision
        if precision not in ("", *WEIGHT_PRECISIONS):
            raise ValueError(f"parameter 'weight_precision' must be '' or one of {WEIGHT_PRECISIONS}: {precision!r}")
        if self.max_backtracks < -1:
            raise ValueError(f"parameter 'max_backtracks' must be >= 0, or -1 for max_steps, got {self.max_backtracks}")
        check_minimums(self, **minimums(PARAMETERS))

    def checkpoint_path(self) -> Path:
        """The checkpoint to load; a missing shipped default is an error that names its path."""
        return checkpoint_file(self.checkpoint)

    def torch_device(self) -> torch.device:
        try:
            device = torch.device(self.device)
        except RuntimeError as error:
            raise ValueError(f"parameter 'device': {error}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"parameter 'device' is {self.device!r}, but torch sees no CUDA device")
        return device


def make_stepper(
    model: SelfMonitoringAgent,
    vocab: Vocabulary,
    cfg: AgentConfig,
    config: AgentNodeConfig,
    cache: ProjectionCache | None = None,
) -> EpisodeStepper:
    """A stepper of the node's parameters (one per running episode; they share ``cache`` when given)."""
    return EpisodeStepper(
        model,
        vocab,
        cfg,
        config.mode,
        None if config.max_backtracks < 0 else config.max_backtracks,
        cache_bytes=int(config.cache_mb * 2**20) if config.cache_mb else None,
        progress_margin=config.progress_margin,
        cache=cache,
        rollback_width=config.rollback_width,
    )


LoadedStepper = tuple[EpisodeStepper, Path, str]  # the stepper, its checkpoint, a line describing it


def load_stepper(config: AgentNodeConfig) -> LoadedStepper:
    """The stepper of the configured checkpoint, and a line describing it for the log."""
    if config.threads:
        torch.set_num_threads(config.threads)
    path = config.checkpoint_path()
    device = config.torch_device()
    model, checkpoint = load_agent(path, device)
    cfg = checkpoint.config
    if config.weight_precision:
        cfg = cfg.replace(weight_precision=config.weight_precision)
    try:  # the checkpoint's own precision too, on the configured device
        check_precision(device, cfg.weight_precision)
    except ValueError as error:
        raise ValueError(f"parameter 'weight_precision': {error}") from None
    stepper = make_stepper(model, checkpoint.vocab, cfg, config)
    summary = (
        f"checkpoint {path} (arch {cfg.arch}, iteration {checkpoint.iteration}, {len(checkpoint.vocab)} words, "
        f"feature_dim {cfg.feature_dim}, max_steps {cfg.max_steps}); mode {config.mode}"
        + (f", max_backtracks {stepper.max_backtracks}" if config.mode == PROGRESS else "")
        + (f", rollback width {config.rollback_width}" if config.mode == ROLLBACK else "")
        + f", device {config.device}, {cfg.weight_precision} weights; at most {stepper.max_moves} moves per episode"
    )
    return stepper, path, summary
