"""The decoding core driven one observation at a time, for a caller without the world.

:class:`EpisodeStepper` is :class:`selfmon_ros.agent.decoding.Decoder` with a batch of
one: the ROS agent node feeds it each observation as it arrives and sends back the
decision by viewpoint id. Fed the observations ``run_inference`` makes, it walks the same
trajectories, bit for bit. What it adds is what a caller without the world needs:

* After a walk back (``progress``, ``rollback``) the core has already chosen the next
  action at the viewpoint walked back to; the stepper holds it until that viewpoint's
  observation arrives and checks that its target is navigable there.
* Walking back needs the previous viewpoint's id. Every viewpoint but the start was
  reached by choosing its id; the start is recognised at its neighbour as the candidate
  straight behind (relative heading pi, negated elevation) at exactly the distance just
  moved, which is how :mod:`graph_sim.panorama` places the viewpoint the agent came from.
* The projection-cache key is a digest of the candidate features (a function of the
  pose, ``run_inference``'s key): all a caller without the world can compute.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence

from graph_sim.panorama import STOP, ActionSet
from graph_sim.tokens import tokenize
from graph_sim.world import wrap_angle
from selfmon_ros.agent import decoding
from selfmon_ros.agent.batching import encode_instructions
from selfmon_ros.agent.config import FLOAT32, AgentConfig
from selfmon_ros.agent.decoding import EVENT_BACKTRACK, ROLLBACK_WIDTH, View
from selfmon_ros.agent.folded import ProjectionCache
from selfmon_ros.agent.model import Encoded, SelfMonitoringAgent
from selfmon_ros.agent.vocab import PAD_ID, Vocabulary

POSE_DIGEST_BYTES = 16
# How far the start viewpoint, seen from its neighbour, may lie from "straight behind at the
# distance just moved": the geometry is exact up to float rounding (atan2 of negated
# offsets, the norm of a negated vector), so this only absorbs the last bits.
BACK_ANGLE_TOLERANCE_RAD = 1e-6
BACK_DISTANCE_TOLERANCE_M = 1e-6


class StepperError(ValueError):
    """An observation the stepper cannot act on (the message says why)."""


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
    # The policy's probability of each action of this observation (its names' order); None without one.
    probabilities: np.ndarray | None = None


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
        progress_margin: float = 0.0,
        cache: ProjectionCache | None = None,
        rollback_width: int = ROLLBACK_WIDTH,
    ) -> None:
        self.model = model.eval()
        self.vocab = vocab
        self.cfg = cfg
        self.mode = mode
        self.device = next(model.parameters()).device
        # Shared by the steppers of a node's concurrent episodes: its keys are pure functions of the view.
        self.cache = (
            cache
            if cache is not None
            else ProjectionCache(model, max_entries=cache_poses, max_bytes=cache_bytes, precision=cfg.weight_precision)
        )
        self.decoder = decoding.Decoder(model, cfg, mode, self.cache, max_backtracks, progress_margin, rollback_width)
        self._started = False
        self._unencoded: tuple[torch.Tensor, torch.Tensor] | None = None  # (ids, lengths) until the first step
        self._held: decoding.Decision | None = None  # chosen on a walk back, answered on arrival
        self._arriving: str | None = None  # the viewpoint the last decision moved to (None: the start)
        self._last_move = (0.0, 0.0)  # (distance, relative elevation) of the last forward move

    @property
    def max_backtracks(self) -> int:
        return self.decoder.max_backtracks

    @property
    def max_moves(self) -> int:
        """The most moves one episode can make (progress inference walks back and forth)."""
        return self.decoder.max_moves

    @property
    def active(self) -> bool:
        """An instruction is loaded and the episode has not ended."""
        return self._started and (
            self._held is not None or self._unencoded is not None or not self.decoder.walks[0].finished
        )

    def start(self, instruction: str) -> InstructionReport:
        """Take ``instruction`` and forget the previous episode.

        The encoder runs at the first step, so that the instructions of episodes starting
        together are encoded as one batch (:func:`encode_started`).
        """
        if not instruction.strip():
            raise StepperError("the instruction is empty")
        tokens = tokenize(instruction)
        unknown = tuple(dict.fromkeys(t for t in tokens if t not in self.vocab))
        ids, lengths, truncated = encode_instructions(self.vocab, [instruction], self.cfg.max_words)
        self._unencoded = (ids, lengths)
        self._started, self._held, self._arriving = True, None, None
        attention_length = int(lengths[0]) if self.cfg.use_language else 1  # the language-blind attend to <eos>
        return InstructionReport(len(tokens), int(lengths[0]) - 1, unknown, bool(truncated), attention_length)

    def _begin(self, encoded: Encoded) -> None:
        self.decoder.begin(encoded)
        self._unencoded = None

    def step(self, observed: ActionSet) -> Decision:
        """The decision for the observation of the pose the previous decision led to."""
        held = self._prepare(observed)
        if held is not None:
            return self._answer(held, observed)
        with torch.no_grad():
            decisions = self.decoder.step([0], [self._view(observed)])[0]
        return self._conclude(decisions, observed)

    def _prepare(self, observed: ActionSet) -> decoding.Decision | None:
        """Check ``observed``; the decision held since a walk back, if the core decided already."""
        if not self._started:
            raise StepperError("no instruction yet")
        if not self.active:
            raise StepperError("the episode already ended (the last decision was STOP)")
        self.check_features(observed)
        encode_started([self])  # unless it was encoded with others
        held, self._held = self._held, None  # back where a walk back led: the core decided already
        return held

    def check_features(self, observed: ActionSet) -> None:
        """Raise :class:`StepperError` unless ``observed`` has features of the checkpoint's width.

        A node checks this before it takes a pair of halves, so that a foreign publisher's
        features of another width never stand in for the sim's.
        """
        if observed.features is None:
            raise StepperError("the action set has no features (only the /navigable half)")
        if observed.features.shape[1] != self.cfg.feature_dim:
            raise StepperError(
                f"candidate features have {observed.features.shape[1]} columns, "
                f"the checkpoint's model expects feature_dim = {self.cfg.feature_dim}"
            )

    def _view(self, observed: ActionSet) -> View:
        return View(pose_key(observed.features), self._arriving, observed.names[1:], observed.features)

    def _conclude(self, decisions: list[decoding.Decision], observed: ActionSet) -> Decision:
        if decisions[0].event == EVENT_BACKTRACK:
            self._held = decisions[1]
        return self._answer(decisions[0], observed)

    def _answer(self, decision: decoding.Decision, observed: ActionSet) -> Decision:
        """The core's decision as an index into ``observed`` and a viewpoint id."""
        evaluation = decision.evaluation if decision.evaluated else None
        progress = None if evaluation is None else evaluation.progress
        attention = None if evaluation is None else evaluation.text_attention.astype(np.float32)
        shown = self._probabilities(decision, observed)
        if decision.event == EVENT_BACKTRACK:
            back = self._way_back(decision.target, observed)
            return Decision(back, observed.names[back], EVENT_BACKTRACK, progress, attention, shown)
        if decision.target is None:
            return Decision(STOP, None, decision.event, progress, attention, shown)
        if decision.target not in observed.names[1:]:
            raise StepperError(
                f"viewpoint {decision.target!r}, chosen at depth {decision.depth}, is not navigable here "
                f"(the observation is not of the viewpoint the agent walked back to)"
            )
        here = observed.names.index(decision.target, 1)
        self._arriving = decision.target
        self._last_move = (float(observed.distances[here]), float(observed.rel_elevations[here]))
        return Decision(here, decision.target, decision.event, progress, attention, shown)

    @staticmethod
    def _probabilities(decision: decoding.Decision, observed: ActionSet) -> np.ndarray | None:
        """The policy at the viewpoint decided at, in ``observed``'s order (after a walk back the
        view is the same viewpoint's, seen from another heading)."""
        if decision.evaluation is None:
            return None
        names = (observed.names[0], *decision.at.targets)
        by_name = dict(zip(names, np.exp(decision.evaluation.log_probs[: len(names)]), strict=True))
        return np.array([by_name.get(name, 0.0) for name in observed.names])

    def _way_back(self, viewpoint: str | None, observed: ActionSet) -> int:
        """Index in ``observed`` of ``viewpoint``, the one the agent just left (None: the start)."""
        if viewpoint is not None:
            if viewpoint not in observed.names[1:]:
                raise StepperError(f"cannot walk back: viewpoint {viewpoint!r} is not navigable here")
            return observed.names.index(viewpoint, 1)
        distance, elevation = self._last_move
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


def step_episodes(
    steppers: Sequence[EpisodeStepper], observations: Sequence[ActionSet]
) -> list[Decision | StepperError]:
    """Each stepper's decision for its observation, their decoder steps run as one batch.

    For a node with several episodes at once (a stepper each, one model and cache): the
    same decisions as :meth:`EpisodeStepper.step` one by one (see
    :func:`selfmon_ros.agent.decoding.step_decoders`). An observation a stepper cannot act
    on gets its :class:`StepperError` in its place; the others are decided all the same.
    """
    encode_started(steppers)
    results: list[Decision | StepperError | None] = [None] * len(steppers)
    pending: list[tuple[int, EpisodeStepper, ActionSet]] = []
    for i, (stepper, observed) in enumerate(zip(steppers, observations, strict=True)):
        try:
            held = stepper._prepare(observed)
            if held is None:
                pending.append((i, stepper, observed))
            else:
                results[i] = stepper._answer(held, observed)
        except StepperError as error:
            results[i] = error
    with torch.no_grad():
        views = [stepper._view(observed) for _, stepper, observed in pending]
        decided = decoding.step_decoders([stepper.decoder for _, stepper, _ in pending], views)
    for (i, stepper, observed), decisions in zip(pending, decided, strict=True):
        try:
            results[i] = stepper._conclude(decisions, observed)
        except StepperError as error:
            results[i] = error
    return results  # type: ignore[return-value]


def encode_started(steppers: Sequence[EpisodeStepper]) -> None:
    """Encode the instructions of the steppers started and not yet stepped, as one batch.

    One encoder call for the episodes a node starts together instead of one each: the same
    encodings up to the last bits that batching changes (as between batch sizes of
    ``run_inference``). Only steppers that share the model and the cache (a node's do), with
    float32 weights, are encoded together; otherwise each alone (int8 scales each call's
    inputs together: an encoding would depend on the others in the call).
    """
    started = [stepper for stepper in dict.fromkeys(steppers) if stepper._unencoded is not None]
    if not started:
        return
    first = started[0]
    shared = all(s.model is first.model and s.cache is first.cache for s in started)
    together = shared and first.cache.precision == FLOAT32
    for group in [started] if together else [[stepper] for stepper in started]:
        ids = pad_sequence([stepper._unencoded[0][0] for stepper in group], batch_first=True, padding_value=PAD_ID)
        lengths = torch.cat([stepper._unencoded[1] for stepper in group])
        device = group[0].device
        with torch.no_grad():
            encoded = group[0].cache.encode(ids.to(device), lengths.to(device))
        for row, stepper in enumerate(group):
            stepper._begin(encoded.instruction(row))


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
