"""Greedy and progress decoding driven one observation at a time (no simulator inside).

:func:`selfmon_ros.agent.inference.run_inference` steps a :class:`graph_sim.env.BatchEnv`
(greedy) or queries the world itself (progress inference), so it cannot be fed by an
outside simulator. :class:`EpisodeStepper` runs the same decoding for a caller that
receives observations one at a time (the ROS agent node): it holds the encoded
instruction and the decoder state, takes one action set at a time and returns the
decision. The computations are those of ``run_inference`` with one instruction per batch
(same model calls, same :class:`ProjectionCache` policy, same ranking and tie-breaking, via
the helpers of :mod:`selfmon_ros.agent.inference`), so fed the same observations it
walks the same trajectories, bit for bit.

* ``greedy``: the most probable action at every step; once ``max_steps`` moves are made
  the answer is STOP without another decoder step (``run_inference``'s environment ends
  the episode there).
* ``progress``: greedy, but when the progress estimate at a new viewpoint is lower than at
  the previous one (and backtracks remain), the decision is to walk back. The next
  observation is then the previous viewpoint again; the stepper does not run the decoder
  on it but resumes the decoder state it had there and takes the next most probable action
  it has not tried there (STOP included). See ``inference.py`` for the rule.

Walking back needs the previous viewpoint's id. Every viewpoint but the start was reached
by choosing its id; the start's id is recognised at its neighbour as the candidate that
lies straight behind (relative heading pi, the negated elevation) at exactly the distance
just moved, which is how :mod:`graph_sim.panorama` places the viewpoint the agent came from.

The pose key of the projection cache is a digest of the candidate feature matrix: the
features are a function of (scan, viewpoint, heading, elevation), ``run_inference``'s key,
and a digest is all a caller without the world can compute.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from graph_sim.env import Observation
from graph_sim.panorama import STOP, action_columns
from graph_sim.tokens import tokenize
from graph_sim.world import wrap_angle
from selfmon_ros.agent.batching import collate_feature_arrays, encode_instructions
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.inference import (
    EVENT_BACKTRACK,
    EVENT_MAX_STEPS,
    EVENT_MOVE,
    EVENT_STOP,
    GREEDY,
    PROGRESS,
    Projected,
    _join_rows,
    _ranked_actions,
    _single_row,
)
from selfmon_ros.agent.model import DecoderState, Encoded, ProjectionCache, SelfMonitoringAgent, StepOutput
from selfmon_ros.agent.vocab import Vocabulary

STEPPER_MODES = (GREEDY, PROGRESS)
STOP_LABEL = "STOP"  # names[0] of an action set built here (any text stands for STOP there)
POSE_DIGEST_BYTES = 16
# How far the start viewpoint, seen from its neighbour, may lie from "straight behind at the
# distance just moved": the geometry is exact up to float rounding (atan2 of negated
# offsets, the norm of a negated vector), so this only absorbs the last bits.
BACK_ANGLE_TOLERANCE_RAD = 1e-6
BACK_DISTANCE_TOLERANCE_M = 1e-6


class StepperError(ValueError):
    """An observation the stepper cannot act on (the message says why)."""


@dataclass(frozen=True)
class ActionSet:
    """One observation: STOP and the navigable candidates with their features.

    ``names[k]`` is the target of action k (``names[0]`` stands for STOP, whatever its
    text); the arrays have one entry per action, 0 for STOP.
    """

    names: tuple[str, ...]
    rel_headings: np.ndarray  # rad, (-pi, pi], + = right
    rel_elevations: np.ndarray  # rad, + = up
    distances: np.ndarray  # m
    features: np.ndarray  # (K + 1, F) float32, row 0 = STOP = zeros

    def __post_init__(self) -> None:
        count = len(self.names)
        if count < 1:
            raise StepperError("an action set needs at least STOP")
        for name in ("rel_headings", "rel_elevations", "distances"):
            if np.shape(getattr(self, name)) != (count,):
                raise StepperError(f"{name} has shape {np.shape(getattr(self, name))}, expected ({count},)")
        if self.features.ndim != 2 or self.features.shape[0] != count:
            raise StepperError(f"features have shape {self.features.shape}, expected ({count}, F)")

    @classmethod
    def from_observation(cls, observation: Observation, stop_name: str = STOP_LABEL) -> ActionSet:
        """The action set of a :class:`graph_sim.env.Observation` (what the sim publishes)."""
        cands = observation.candidates
        return cls((stop_name, *(c.viewpoint for c in cands)), *action_columns(cands), observation.features)


@dataclass(frozen=True)
class InstructionReport:
    """How an instruction was encoded: what a caller should tell its user about."""

    token_count: int  # tokens of the text (before truncation)
    kept_tokens: int  # tokens encoded (then <eos>)
    unknown_words: tuple[str, ...]  # distinct tokens not in the vocabulary (encoded as <unk>), in order
    truncated: bool
    attention_length: int  # length of the attention vector of every step (kept tokens + <eos>)


@dataclass(frozen=True)
class Decision:
    """The answer to one observation."""

    action: int  # index into the observation's action set; 0 = STOP
    viewpoint: str | None  # the target viewpoint id; None = STOP
    event: str  # move | stop | backtrack (a move back) | max_steps (a STOP forced by the step limit)
    progress: float | None  # the monitor's p in [-1, 1] at this observation; None if the decoder did not run
    text_attention: np.ndarray | None  # (attention_length,) weights; None if the decoder did not run


@dataclass(eq=False)
class _Node:
    """A viewpoint the progress search accepted, with the decoder output to resume from."""

    viewpoint: str | None  # None for the start (its id is not observed)
    depth: int
    names: tuple[str, ...]
    step_row: tuple[StepOutput, Projected]
    progress: float
    ranked: list[int]
    parent: _Node | None = None
    tried: int = 0


@dataclass
class _Episode:
    encoded: Encoded
    attention_length: int
    state: DecoderState
    moves: int = 0  # greedy: moves made
    finished: bool = False
    # progress inference
    current: _Node | None = None
    backtracks: int = 0
    returning: bool = False  # the last decision walked back to ``current``
    pending_depth: int = 0  # depth of the viewpoint the next observation shows
    pending_viewpoint: str | None = None
    last_move: tuple[float, float] = (0.0, 0.0)  # (distance, relative elevation) of the last forward move


def pose_key(features: np.ndarray) -> bytes:
    """Projection-cache key of an observation: a digest of its candidate features."""
    matrix = np.ascontiguousarray(features, dtype=np.float32)
    digest = hashlib.blake2b(matrix.tobytes(), digest_size=POSE_DIGEST_BYTES)
    digest.update(np.asarray(matrix.shape, dtype=np.int64).tobytes())
    return digest.digest()


class EpisodeStepper:
    """Decodes one instruction at a time, one observation per :meth:`step`.

    The projection cache lives as long as the stepper, across episodes, like
    ``run_inference``'s across the episodes of a run; ``cache_bytes`` bounds it for a
    long-running node.
    """

    def __init__(
        self,
        model: SelfMonitoringAgent,
        vocab: Vocabulary,
        cfg: AgentConfig,
        mode: str,
        max_backtracks: int | None = None,
        cache_poses: int = 4096,
        cache_bytes: int | None = None,
    ) -> None:
        if mode not in STEPPER_MODES:
            raise ValueError(f"unknown stepping mode {mode!r}; choose one of {STEPPER_MODES}")
        if mode == PROGRESS and not model.has_progress_monitor:
            raise ValueError("progress inference needs a progress monitor (arch 'selfmon' with progress_monitor=True)")
        self.max_backtracks = cfg.max_steps if max_backtracks is None else max_backtracks
        if self.max_backtracks < 0:
            raise ValueError(f"max_backtracks must be >= 0, got {self.max_backtracks}")
        self.model = model.eval()
        self.vocab = vocab
        self.cfg = cfg
        self.mode = mode
        self.device = next(model.parameters()).device
        self.cache = ProjectionCache(model, max_entries=cache_poses, max_bytes=cache_bytes)
        self._episode: _Episode | None = None

    @property
    def max_moves(self) -> int:
        """The most moves one episode can make (progress inference walks back and forth)."""
        return self.cfg.max_steps + (2 * self.max_backtracks if self.mode == PROGRESS else 0)

    @property
    def active(self) -> bool:
        """An instruction is loaded and the episode has not ended."""
        return self._episode is not None and not self._episode.finished

    def start(self, instruction: str) -> InstructionReport:
        """Encode ``instruction`` and forget the previous episode."""
        if not instruction.strip():
            raise StepperError("the instruction is empty")
        tokens = tokenize(instruction)
        unknown = tuple(dict.fromkeys(t for t in tokens if t not in self.vocab))
        with torch.no_grad():
            ids, lengths, truncated = encode_instructions(self.vocab, [instruction], self.cfg.max_words)
            encoded = self.model.encode(ids.to(self.device), lengths.to(self.device))
            attention_length = int(encoded.mask.sum())
            self._episode = _Episode(encoded, attention_length, self.model.initial_state(encoded))
        return InstructionReport(len(tokens), int(lengths[0]) - 1, unknown, bool(truncated), attention_length)

    def step(self, observed: ActionSet) -> Decision:
        """The decision for the observation of the pose the previous decision led to."""
        episode = self._episode
        if episode is None:
            raise StepperError("no instruction yet")
        if episode.finished:
            raise StepperError("the episode already ended (the last decision was STOP)")
        if observed.features.shape[1] != self.cfg.feature_dim:
            raise StepperError(
                f"candidate features have {observed.features.shape[1]} columns, "
                f"the checkpoint's model expects feature_dim = {self.cfg.feature_dim}"
            )
        with torch.no_grad():
            decision = self._greedy(episode, observed) if self.mode == GREEDY else self._progress(episode, observed)
        episode.finished = decision.viewpoint is None
        return decision

    # -- shared -------------------------------------------------------------------------
    def _evaluate(self, episode: _Episode, observed: ActionSet) -> tuple[StepOutput, Projected]:
        """One decoder step at the observed pose, as ``inference._Decoder.step`` runs it."""
        candidates, mask = collate_feature_arrays([observed.features], self.cfg.feature_dim, self.cfg.use_vision)
        mask = mask.to(self.device)
        table = self.cache.lookup([pose_key(observed.features)], candidates.to(self.device), mask)
        return self.model.step(episode.encoded, episode.state, table, mask), table

    def _attention(self, episode: _Episode, output: StepOutput) -> np.ndarray:
        return output.text_attention[0, : episode.attention_length].cpu().numpy().astype(np.float32)

    # -- greedy -------------------------------------------------------------------------
    def _greedy(self, episode: _Episode, observed: ActionSet) -> Decision:
        if episode.moves >= self.cfg.max_steps:
            return Decision(STOP, None, EVENT_MAX_STEPS, None, None)
        output, table = self._evaluate(episode, observed)
        chosen = output.logits.argmax(dim=1)
        episode.state = self.model.advance(output, table, chosen)
        action = int(chosen[0])
        progress = None if output.progress is None else float(output.progress.double()[0])
        attention = self._attention(episode, output)
        if action == STOP:
            return Decision(STOP, None, EVENT_STOP, progress, attention)
        episode.moves += 1
        return Decision(action, observed.names[action], EVENT_MOVE, progress, attention)

    # -- progress inference -------------------------------------------------------------
    def _progress(self, episode: _Episode, observed: ActionSet) -> Decision:
        if episode.returning:  # back at ``current``: resume its state, no decoder step
            episode.returning = False
            return self._decide(episode, episode.current, observed, None, None)
        output, table = self._evaluate(episode, observed)
        log_probs = torch.log_softmax(output.logits.double(), dim=1).cpu().numpy()
        progress = float(output.progress.double()[0])
        attention = self._attention(episode, output)
        parent = episode.current
        if parent is not None and progress < parent.progress and episode.backtracks < self.max_backtracks:
            episode.backtracks += 1
            episode.returning = True
            back = self._way_back(episode, parent, observed)
            return Decision(back, observed.names[back], EVENT_BACKTRACK, progress, attention)
        node = _Node(
            episode.pending_viewpoint,
            episode.pending_depth,
            observed.names,
            _single_row(output, table, 0, len(observed.names)),
            progress,
            _ranked_actions(log_probs[0]),
            parent=parent,
        )
        episode.current = node
        if node.depth >= self.cfg.max_steps:
            return Decision(STOP, None, EVENT_MAX_STEPS, progress, attention)
        return self._decide(episode, node, observed, progress, attention)

    def _decide(
        self, episode: _Episode, node: _Node, observed: ActionSet, progress: float | None, attention: np.ndarray | None
    ) -> Decision:
        """Take ``node``'s next untried action, standing at ``node`` (``observed`` is its current view)."""
        action = node.ranked[node.tried]
        node.tried += 1
        if action == STOP:
            return Decision(STOP, None, EVENT_STOP, progress, attention)
        target = node.names[action]
        if target not in observed.names[1:]:
            raise StepperError(
                f"viewpoint {target!r}, chosen at depth {node.depth}, is not navigable here "
                f"(the observation is not of the viewpoint the agent walked back to)"
            )
        joined, table = _join_rows([node.step_row])
        episode.state = self.model.advance(joined, table, torch.tensor([action], dtype=torch.long, device=self.device))
        here = observed.names.index(target, 1)
        episode.pending_depth = node.depth + 1
        episode.pending_viewpoint = target
        episode.last_move = (float(observed.distances[here]), float(observed.rel_elevations[here]))
        return Decision(here, target, EVENT_MOVE, progress, attention)

    def _way_back(self, episode: _Episode, parent: _Node, observed: ActionSet) -> int:
        """Index in ``observed`` of the viewpoint of ``parent`` (the one the agent just left)."""
        if parent.viewpoint is not None:
            if parent.viewpoint not in observed.names[1:]:
                raise StepperError(f"cannot walk back: viewpoint {parent.viewpoint!r} is not navigable here")
            return observed.names.index(parent.viewpoint, 1)
        distance, elevation = episode.last_move
        behind = np.abs(wrap_angle(np.asarray(observed.rel_headings[1:], dtype=np.float64) - math.pi))
        matches = np.flatnonzero(
            (behind < BACK_ANGLE_TOLERANCE_RAD)
            & (np.abs(np.asarray(observed.distances[1:]) - distance) < BACK_DISTANCE_TOLERANCE_M)
            & (np.abs(np.asarray(observed.rel_elevations[1:]) + elevation) < BACK_ANGLE_TOLERANCE_RAD)
        )
        if matches.size != 1:
            raise StepperError(
                f"cannot walk back to the start: {matches.size} candidates lie straight behind "
                f"at {distance:.6f} m (expected exactly one)"
            )
        return int(matches[0]) + 1


def report_warnings(report: InstructionReport, max_words: int) -> Sequence[str]:
    """Warnings about an encoded instruction (unknown words, truncation), for a log."""
    lines = []
    if report.unknown_words:
        lines.append(
            f"{len(report.unknown_words)} word(s) not in the vocabulary, encoded as <unk>: "
            + ", ".join(repr(w) for w in report.unknown_words)
        )
    if report.truncated:
        lines.append(
            f"{report.token_count} tokens, more than max_words - 1 = {max_words - 1}: "
            f"kept the first {report.kept_tokens}"
        )
    return lines
