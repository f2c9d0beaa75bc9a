"""Greedy decoding and progress inference, once, batched, fed observations from outside.

:class:`Decoder` holds a batch of walks (one per encoded instruction) and answers
:meth:`Decoder.step` with each walk's decisions. It never looks at a world: the caller
observes (``run_inference`` from the graph, the ROS stepper from messages, a batch of
one) and moves. Both therefore take the same decisions from the same observations.
On a GPU, ``run_inference``'s greedy walks step in :mod:`selfmon_ros.agent.device_greedy`
instead, with the world on the device (tested against this core).

* ``greedy``: the most probable action; after ``max_steps`` moves the answer is STOP
  without another decoder step.
* ``progress`` (Ma et al. 2019, section 3.3): greedy, but when the monitor's estimate at a
  new viewpoint is below the one at the viewpoint before by more than ``progress_margin``
  (0: any fall; the text's rule) and backtracks remain, walk
  back there, restore its decoder state and take its next most probable untried action
  (STOP included). A move is accepted when progress did not fall or the budget is spent;
  at most ``max_steps`` accepted moves, then STOP (``max_steps``, after a decoder step).
  A backtrack's answer holds two decisions: the walk back and the one taken on arrival.
* ``rollback``: progress inference as the paper's released code runs it, a beam of
  ``rollback_width`` candidates constrained to one viewpoint that rolls back
  (:mod:`selfmon_ros.agent.rollback`); the agent walks to each candidate it evaluates.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from graph_sim.panorama import STOP
from selfmon_ros.agent import folded
from selfmon_ros.agent.batching import collate_feature_arrays
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.folded import ProjectionCache
from selfmon_ros.agent.model import CandidateTable, DecoderState, Encoded, SelfMonitoringAgent, StepOutput

# The modes live torch-free in agent.modes; they are part of this module's interface too.
from selfmon_ros.agent.modes import BEAM as BEAM
from selfmon_ros.agent.modes import GREEDY as GREEDY
from selfmon_ros.agent.modes import MODES as MODES
from selfmon_ros.agent.modes import PROGRESS as PROGRESS
from selfmon_ros.agent.modes import ROLLBACK as ROLLBACK
from selfmon_ros.agent.modes import ROLLBACK_WIDTH as ROLLBACK_WIDTH
from selfmon_ros.agent.modes import WALK_MODES as WALK_MODES
from selfmon_ros.agent.modes import check_decoding
from selfmon_ros.agent.modes import max_moves as max_moves

EVENT_MOVE, EVENT_STOP, EVENT_BACKTRACK, EVENT_MAX_STEPS = "move", "stop", "backtrack", "max_steps"

Projected = Tensor | CandidateTable  # what ProjectionCache.lookup gives: g(v), or g(v) with its weight products


@dataclass(frozen=True)
class View:
    """One observation as the decoder reads it."""

    key: Hashable  # projection-cache key: identifies the candidate features
    viewpoint: str | None  # where it was taken (None where the caller does not know the id)
    targets: tuple[str, ...]  # candidate viewpoint ids: action k moves to targets[k - 1]
    features: np.ndarray  # (K + 1, F), row 0 = STOP


@dataclass(frozen=True)
class Evaluation:
    """One row of a decoder step, on the CPU."""

    log_probs: np.ndarray  # (W,) float64, -inf at padding
    progress: float | None  # the monitor's p in [-1, 1]
    text_attention: np.ndarray  # (L,) float32, trimmed to the instruction's tokens


@dataclass(frozen=True)
class Decision:
    """One decision of one walk."""

    event: str  # move | stop | backtrack | max_steps
    action: int | None  # index into ``at.targets`` + 1 (0 = STOP); None for backtrack and max_steps
    target: str | None  # the viewpoint moved to (move, backtrack); None when the walk stays
    depth: int  # accepted moves before the viewpoint decided at
    at: View  # the view decided at (after a walk back: that of the viewpoint walked back to)
    evaluation: Evaluation | None  # of the step it was decided from; None: the step limit, no step
    evaluated: bool  # a decoder step ran for this decision (not for the one after a walk back)
    rank: int | None = None  # progress, rollback: the action's rank by probability at ``at``
    previous_progress: float | None = None  # backtrack: the estimate it fell below (rollback: did not rise above)


@dataclass
class Readings:
    """A batched decoder step's CPU copies: what decisions and records read (no tensors)."""

    log_probs: np.ndarray  # (N, W) float64
    progress: np.ndarray | None  # (N,) float64
    text_attention: np.ndarray  # (N, L)

    def evaluation(self, row: int, length: int) -> Evaluation:
        progress = None if self.progress is None else float(self.progress[row])
        return Evaluation(self.log_probs[row], progress, self.text_attention[row, :length])


@dataclass
class StepRows(Readings):
    """A batched decoder step: its readings, and the output and table the next step starts from."""

    output: StepOutput
    table: Projected

    def readings(self) -> Readings:
        """The CPU copies alone (beam search keeps them for the final path, not the step's tensors)."""
        return Readings(self.log_probs, self.progress, self.text_attention)

    def row(self, row: int) -> StepRows:
        """Row ``row`` alone (views into this batch, not copies)."""
        rows = slice(row, row + 1)
        output, table = rows_of(self.output, self.table, lambda t: t[rows], lambda t: t[rows])
        return StepRows(
            log_probs=self.log_probs[rows],
            progress=None if self.progress is None else self.progress[rows],
            text_attention=self.text_attention[rows],
            output=output,
            table=table,
        )


def evaluate(
    model: SelfMonitoringAgent,
    cfg: AgentConfig,
    cache: ProjectionCache,
    encoded: Encoded,
    state: DecoderState,
    views: Sequence[View],
) -> StepRows:
    """One decoder step of ``encoded``'s rows at ``views`` (g(v) through the cache)."""
    device = state.h.device
    counts = np.fromiter((len(v.features) for v in views), dtype=np.int64, count=len(views))
    mask = torch.from_numpy(np.arange(counts.max())[None, :] < counts[:, None]).to(device)

    def features_of(rows: Sequence[int]) -> Tensor:  # collated only for the views the cache lacks
        arrays = [views[r].features for r in rows]
        return collate_feature_arrays(arrays, cfg.feature_dim, cfg.use_vision, width=mask.shape[1])[0].to(device)

    table = cache.lookup([v.key for v in views], features_of, mask)
    if isinstance(table, CandidateTable):
        out = folded.step(model, encoded, state, table, mask, cache.precision)
    else:
        out = model.step(encoded, state, table, mask)
    log_probs = torch.log_softmax(out.logits.double(), dim=1).cpu().numpy()
    progress = None if out.progress is None else out.progress.double().cpu().numpy()
    return StepRows(
        log_probs=log_probs, progress=progress, text_attention=out.text_attention.cpu().numpy(), output=out, table=table
    )


def ranked_actions(log_probs: np.ndarray) -> list[int]:
    """Valid actions by descending probability (ties: lower index first)."""
    order = np.argsort(-log_probs, kind="stable")
    return [int(a) for a in order if np.isfinite(log_probs[a])]


def rows_of(
    output: StepOutput, table: Projected, pick: Callable[[Tensor], Tensor], pick_actions: Callable[[Tensor], Tensor]
) -> tuple[StepOutput, Projected]:
    """The same rows of every tensor of one step: ``pick`` on per-row tensors, ``pick_actions`` on per-action ones."""
    picked = StepOutput(
        pick_actions(output.logits),
        None if output.progress is None else pick(output.progress),
        pick(output.text_attention),
        pick_actions(output.visual_attention),
        DecoderState(*(None if t is None else pick(t) for t in output.state)),
    )
    if isinstance(table, CandidateTable):
        return picked, CandidateTable(*(pick_actions(t) for t in table))
    return picked, pick_actions(table)


def take_rows(output: StepOutput, table: Projected, index: Tensor) -> tuple[StepOutput, Projected]:
    """Rows ``index`` of one batched step, copied (beam search forks parents into children)."""
    return rows_of(output, table, lambda t: t.index_select(0, index), lambda t: t.index_select(0, index))


def single_row(output: StepOutput, table: Projected, row: int, width: int) -> tuple[StepOutput, Projected]:
    """Row ``row`` of a step, trimmed to its ``width`` actions and copied out of the batch (which is then freed)."""
    rows = slice(row, row + 1)
    return rows_of(output, table, lambda t: t[rows].clone(), lambda t: t[rows, :width].clone())


def _pad_cat(tensors: Sequence[Tensor], fill: float) -> Tensor:
    """Join single rows of different widths (dim 1) into one batch, padding with ``fill``."""
    width = max(t.shape[1] for t in tensors)
    first = tensors[0]
    joined = first.new_full((sum(t.shape[0] for t in tensors), width, *first.shape[2:]), fill)
    row = 0
    for tensor in tensors:  # one copy each (a pad then a cat copied twice, in 0.6x more time)
        joined[row : row + tensor.shape[0], : tensor.shape[1]] = tensor
        row += tensor.shape[0]
    return joined


def _join_states(states: Sequence[DecoderState]) -> DecoderState:
    """Decoder states of separate rows as one batch (the gates only when every row has them)."""
    gates = [s.prev_action_gates for s in states]
    return DecoderState(
        torch.cat([s.h for s in states]),
        torch.cat([s.c for s in states]),
        torch.cat([s.prev_action for s in states]),
        None if any(g is None for g in gates) else torch.cat(gates),
    )


def join_rows(rows: Sequence[tuple[StepOutput, Projected]]) -> tuple[StepOutput, Projected]:
    """Stack stored single-row step outputs and their g(v) into one batch for ``model.advance``.

    Rows kept from different steps may hold a table or a plain g(v) tensor (the cache
    builds tables only for revisited viewpoints); a mixed batch is joined as g(v) tensors.
    """
    outputs = [r[0] for r in rows]
    joined = StepOutput(
        _pad_cat([o.logits for o in outputs], -math.inf),
        None if outputs[0].progress is None else torch.cat([o.progress for o in outputs]),
        torch.cat([o.text_attention for o in outputs]),
        _pad_cat([o.visual_attention for o in outputs], 0.0),
        _join_states([o.state for o in outputs]),
    )
    tables = [r[1] for r in rows]
    if all(isinstance(t, CandidateTable) for t in tables):
        fields = range(len(CandidateTable._fields))
        return joined, CandidateTable(*(_pad_cat([t[k] for t in tables], 0.0) for k in fields))
    return joined, _pad_cat([t.projected if isinstance(t, CandidateTable) else t for t in tables], 0.0)


def choice(
    action: int, view: View, depth: int, evaluation: Evaluation, evaluated: bool = True, rank: int | None = None
) -> Decision:
    """The decision to take ``action`` at ``view``: STOP, or a move to its target."""
    if action == STOP:
        return Decision(EVENT_STOP, STOP, None, depth, view, evaluation, evaluated, rank)
    return Decision(EVENT_MOVE, action, view.targets[action - 1], depth, view, evaluation, evaluated, rank)


@dataclass(eq=False)
class _Node:
    """A viewpoint progress inference accepted, with the decoder output to resume from."""

    view: View
    depth: int
    evaluation: Evaluation
    step_row: tuple[StepOutput, Projected]
    ranked: list[int]  # actions by descending probability
    parent: _Node | None = None
    tried: int = 0  # how many of ``ranked`` were taken from here so far


@dataclass
class _Plan:
    """One :meth:`Decoder.step` before the model runs: the answers so far and the walks to step."""

    rows: list[int]
    views: list[View]
    answers: list[list[Decision]]
    stepped: list[int]  # positions in ``rows`` that need a decoder step

    @property
    def stepped_views(self) -> list[View]:
        return [self.views[k] for k in self.stepped]


@dataclass(eq=False)
class Walk:
    """Where one instruction's decoding stands."""

    depth: int = 0  # accepted moves before the viewpoint the next step shows
    finished: bool = False
    backtracks: int = 0
    current: _Node | None = None  # progress: the last accepted viewpoint
    rollbacks: int = 0  # rollback: viewpoints where no candidate raised the estimate


class Decoder:
    """Decodes a batch of instructions, one :meth:`step` per round of observations."""

    def __init__(
        self,
        model: SelfMonitoringAgent,
        cfg: AgentConfig,
        mode: str,
        cache: ProjectionCache,
        max_backtracks: int | None = None,
        progress_margin: float = 0.0,
        rollback_width: int = ROLLBACK_WIDTH,
    ) -> None:
        self.max_backtracks = cfg.max_steps if max_backtracks is None else max_backtracks
        monitored = model.has_progress_monitor
        check_decoding(mode, monitored, self.max_backtracks, progress_margin, rollback_width, WALK_MODES, "stepping")
        self.progress_margin = progress_margin
        self.model, self.cfg, self.mode, self.cache = model, cfg, mode, cache
        self.walks: list[Walk] = []
        self.rollback_width = rollback_width
        self._rollback = None
        if mode == ROLLBACK:
            from selfmon_ros.agent.rollback import RollbackSearch  # it builds on this module

            self._rollback = RollbackSearch(self, rollback_width)

    @property
    def max_moves(self) -> int:
        """The most moves one walk can make (progress inference walks back and forth)."""
        return max_moves(self.cfg.max_steps, self.mode, self.max_backtracks, self.rollback_width)

    def begin(self, encoded: Encoded) -> None:
        """Start one walk per row of ``encoded`` (forgetting the previous batch)."""
        self.encoded = encoded
        self.lengths = encoded.mask.sum(dim=1).tolist()
        self.walks = [Walk() for _ in self.lengths]
        self.state = self.model.initial_state(encoded)
        self.state_rows = list(range(len(self.walks)))  # the walk of each row of ``state``
        if self._rollback is not None:
            self._rollback.begin()

    def step(self, rows: Sequence[int], views: Sequence[View]) -> list[list[Decision]]:
        """The decisions of walks ``rows``, each observing its view (the pose its last decision led to)."""
        if self._rollback is not None:
            self._check(rows)
            return self._rollback.step(list(rows), views)
        plan = self._plan(rows, views)
        if plan.stepped:
            encoded, state = self._inputs(plan)
            self._finish(plan, evaluate(self.model, self.cfg, self.cache, encoded, state, plan.stepped_views))
        return plan.answers

    def _check(self, rows: Sequence[int]) -> None:
        for row in rows:
            if self.walks[row].finished:
                raise ValueError(f"walk {row} already ended")

    def _plan(self, rows: Sequence[int], views: Sequence[View]) -> _Plan:
        """What a step decides without the model (the step limit) and which walks need a decoder step."""
        self._check(rows)
        plan = _Plan(list(rows), list(views), [[] for _ in rows], [])
        for k, row in enumerate(plan.rows):
            walk = self.walks[row]
            if self.mode == GREEDY and walk.depth >= self.cfg.max_steps:
                walk.finished = True
                plan.answers[k].append(Decision(EVENT_MAX_STEPS, None, None, walk.depth, views[k], None, False))
            else:
                plan.stepped.append(k)
        return plan

    def _inputs(self, plan: _Plan) -> tuple[Encoded, DecoderState]:
        """The encoded instructions and decoder states of the walks ``plan`` steps."""
        stepped_rows = [plan.rows[k] for k in plan.stepped]
        device = self.state.h.device
        state = self.state
        if stepped_rows != self.state_rows:
            position = {row: p for p, row in enumerate(self.state_rows)}
            state = state.select(torch.tensor([position[r] for r in stepped_rows], dtype=torch.long, device=device))
        return self.encoded.select(torch.tensor(stepped_rows, dtype=torch.long, device=device)), state

    def _finish(self, plan: _Plan, batch: StepRows) -> None:
        """Decide from the decoder step of ``plan``'s stepped walks (its rows, in their order)."""
        if self.mode == GREEDY:
            self._greedy(plan.rows, plan.views, plan.stepped, batch, plan.answers)
        else:
            self._progress(plan.rows, plan.views, plan.stepped, batch, plan.answers)

    def _greedy(self, rows, views, stepped, batch: StepRows, answers: list[list[Decision]]) -> None:
        chosen = batch.output.logits.argmax(dim=1)
        self.state = self.model.advance(batch.output, batch.table, chosen)
        self.state_rows = [rows[k] for k in stepped]
        for position, (k, action) in enumerate(zip(stepped, chosen.tolist(), strict=True)):
            walk = self.walks[rows[k]]
            answers[k].append(choice(action, views[k], walk.depth, batch.evaluation(position, self.lengths[rows[k]])))
            if action == STOP:
                walk.finished = True
            else:
                walk.depth += 1

    def _progress(self, rows, views, stepped, batch: StepRows, answers: list[list[Decision]]) -> None:
        deciding = []
        for position, k in enumerate(stepped):
            walk, view = self.walks[rows[k]], views[k]
            evaluation = batch.evaluation(position, self.lengths[rows[k]])
            parent = walk.current
            if (
                parent is not None
                and evaluation.progress < parent.evaluation.progress - self.progress_margin
                and walk.backtracks < self.max_backtracks
            ):
                walk.backtracks += 1
                back = Decision(EVENT_BACKTRACK, None, parent.view.viewpoint, walk.depth, view, evaluation, True)
                answers[k].append(replace(back, previous_progress=parent.evaluation.progress))
                deciding.append(k)
                continue
            width = len(view.targets) + 1
            step_row = single_row(batch.output, batch.table, position, width)
            walk.current = _Node(view, walk.depth, evaluation, step_row, ranked_actions(evaluation.log_probs), parent)
            if walk.depth >= self.cfg.max_steps:
                walk.finished = True
                answers[k].append(Decision(EVENT_MAX_STEPS, None, None, walk.depth, view, evaluation, True))
                continue
            deciding.append(k)

        moves, moving_rows = [], []
        for k in deciding:
            walk = self.walks[rows[k]]
            node = walk.current
            rank, action = node.tried, node.ranked[node.tried]
            node.tried += 1
            answers[k].append(choice(action, node.view, node.depth, node.evaluation, not answers[k], rank))
            if action == STOP:
                walk.finished = True
                continue
            walk.depth = node.depth + 1
            moves.append((node.step_row, action))
            moving_rows.append(rows[k])
        if moves:
            joined, table = join_rows([m[0] for m in moves])
            chosen = torch.tensor([m[1] for m in moves], dtype=torch.long, device=self.state.h.device)
            self.state = self.model.advance(joined, table, chosen)
            self.state_rows = moving_rows


def _join_encoded(parts: Sequence[Encoded]) -> Encoded:
    """Instructions encoded apart, as one batch: padded to the longest (zeros, mask False), as a batch encodes them."""
    parts = [part.materialized() for part in parts]
    fields = []
    for name in Encoded._fields:
        tensors = [getattr(part, name) for part in parts]
        if any(t is None for t in tensors):
            fields.append(None)
        elif name in ("h", "c"):
            fields.append(torch.cat(tensors))
        else:
            fields.append(_pad_cat(tensors, False if tensors[0].dtype == torch.bool else 0.0))
    return Encoded(*fields)


def step_decoders(decoders: Sequence[Decoder], views: Sequence[View]) -> list[list[Decision]]:
    """The decisions of walk 0 of each decoder at its view, their decoder steps run as one batch.

    For a caller with one decoder per episode (the ROS agent's concurrent episodes): the
    same decisions as each decoder's own :meth:`Decoder.step`, up to the last bits that
    batching changes (as between batch sizes of ``run_inference``). Decoders must share
    the model and the cache; ``rollback`` decoders step on their own.
    """
    answers: list[list[Decision] | None] = [None] * len(decoders)
    batched: list[tuple[int, Decoder, _Plan]] = []
    for i, (decoder, view) in enumerate(zip(decoders, views, strict=True)):
        if (
            decoder._rollback is not None
            or decoder.model is not decoders[0].model
            or decoder.cache is not decoders[0].cache
        ):
            answers[i] = decoder.step([0], [view])[0]
            continue
        plan = decoder._plan([0], [view])
        answers[i] = plan.answers[0]  # filled in by _finish below
        if plan.stepped:
            batched.append((i, decoder, plan))
    if len(batched) == 1:
        _, decoder, plan = batched[0]
        encoded, state = decoder._inputs(plan)
        decoder._finish(plan, evaluate(decoder.model, decoder.cfg, decoder.cache, encoded, state, plan.stepped_views))
    elif batched:
        inputs = [decoder._inputs(plan) for _, decoder, plan in batched]
        state = _join_states([state for _, state in inputs])
        first = batched[0][1]
        step_views = [plan.stepped_views[0] for _, _, plan in batched]
        batch = evaluate(first.model, first.cfg, first.cache, _join_encoded([e for e, _ in inputs]), state, step_views)
        for position, (_, decoder, plan) in enumerate(batched):
            decoder._finish(plan, batch.row(position))
    return answers  # type: ignore[return-value]
