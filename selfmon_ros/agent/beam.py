"""State-factored beam search over a world: the ``beam`` mode of :func:`selfmon_ros.agent.inference.run_inference`.

A path's score sums, over every viewpoint u it decides at (the STOP one included),
``log pi(a_u | u) + log((p_u + 1) / 2)``: the paper's "action probability x normalised
progress" as a product over the path (without a monitor only the action term: Fried et
al.'s follower search). Every step evaluates all live beams of all instructions as one
batch; per instruction the ``beam_size`` best proposals survive, at most one per target
viewpoint (and one STOP per viewpoint). A STOP proposal finishes its path; a beam at
``max_steps`` moves may only stop; the best finished path is the result. With one beam
this is greedy decoding. ``beam_early_stop`` drops a beam at or below its instruction's
best finished score: no term is above zero, so it could never win.

The R2R leaderboard charges beam search for every viewpoint it observed (paper Table 1):
the leaderboard trajectory walks, along shortest paths, to each expanded viewpoint in
order, then back to the start and along the final path (unless the walk already ends with
it): same NE and SR as the final path, larger OSR and length.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.panorama import STOP
from selfmon_ros.agent.batching import pad_rows
from selfmon_ros.agent.decoding import EVENT_MOVE, EVENT_STOP, Decision, Readings, View, evaluate, take_rows

if TYPE_CHECKING:
    from selfmon_ros.agent.inference import Headings, WorldDecoder

# (p + 1) / 2 is clamped here before the log: tanh can saturate to exactly -1 in float32,
# and a -inf term would make every path through that viewpoint tie at -inf.
PROGRESS_FLOOR = 1e-6


class BeamResult(NamedTuple):
    """One instruction's search: its final path, the walk that visits what it expanded, and the decisions."""

    final: list[TrajectoryStep]
    walked: list[TrajectoryStep]
    decisions: list[Decision]  # one per viewpoint of the final path, its STOP last
    expanded: list[tuple[int, str]]  # (depth, viewpoint) in evaluation order
    score: float


def beam_search(decoder: WorldDecoder, chunk: Sequence[InstructionEpisode], beam_size: int) -> list[BeamResult]:
    """Search every instruction of ``chunk`` with ``beam_size`` beams, observing through ``decoder``."""
    cfg, device = decoder.cfg, decoder.device
    encoded, lengths = decoder.encode(chunk)
    searches = [_BeamSearch(e, length) for e, length in zip(chunk, lengths, strict=True)]
    ids = _TargetIds()
    live = [_BeamNode((e.path[0], float(e.heading), 0.0), 0, 0.0, i) for i, e in enumerate(chunk)]
    state = decoder.model.initial_state(encoded)
    for depth in range(cfg.max_steps + 1):  # every live beam has made ``depth`` moves
        if not live:
            break
        rows = [n.episode for n in live]
        seen = [decoder.view(chunk[n.episode].scan, n.pose) for n in live]
        index = torch.tensor(rows, dtype=torch.long, device=device)
        batch = evaluate(decoder.model, cfg, decoder.cache, encoded.select(index), state, [v for _, v in seen])
        progress_term = (
            np.zeros(len(live))
            if batch.progress is None
            else np.log(np.maximum((batch.progress + 1.0) / 2.0, PROGRESS_FLOOR))
        )
        proposals = np.array([n.score for n in live])[:, None] + progress_term[:, None] + batch.log_probs
        if depth == cfg.max_steps:
            proposals[:, 1:] = -np.inf  # out of moves: the only choice left is STOP
        readings = batch.readings()  # kept by the nodes for the final path; the step's tensors are not
        for row, node in enumerate(live):
            node.view, node.readings, node.row = seen[row][1], readings, row
            searches[node.episode].expanded.append((node.depth, node.pose[0]))

        children: list[_BeamNode] = []
        parent_rows: list[int] = []
        chosen: list[int] = []
        width = proposals.shape[1]
        surviving = _surviving_proposals(proposals, rows, [ids.of(v) for _, v in seen], beam_size)
        kept_rows, kept_actions = np.divmod(surviving, width)
        for row, action, score in zip(
            kept_rows.tolist(), kept_actions.tolist(), proposals.ravel()[surviving].tolist(), strict=True
        ):
            parent = live[row]
            if action == STOP:
                searches[parent.episode].finish(score, parent)
                continue
            if cfg.beam_early_stop and score <= searches[parent.episode].best:
                continue  # can only fall further, and a tie comes later than the finished path it ties with
            cand = seen[row][0][action - 1]
            children.append(
                _BeamNode((cand.viewpoint, cand.heading, 0.0), parent.depth + 1, score, parent.episode, parent, action)
            )
            parent_rows.append(row)
            chosen.append(action)
        if children:
            index = torch.tensor(parent_rows, dtype=torch.long, device=device)
            parents_out, parents_table = take_rows(batch.output, batch.table, index)
            state = decoder.model.advance(
                parents_out, parents_table, torch.tensor(chosen, dtype=torch.long, device=device)
            )
        live = children
    return [s.result(decoder.headings_of(chunk[i].scan)) for i, s in enumerate(searches)]


class _TargetIds:
    """Integer ids of viewpoints, and per view the ids of [its own viewpoint (STOP), its targets]."""

    def __init__(self) -> None:
        self._ids: dict[str | None, int] = {}
        self._of_view: dict[Hashable, np.ndarray] = {}

    def of(self, view: View) -> np.ndarray:
        known = self._of_view.get(view.key)
        if known is None:
            names = (view.viewpoint, *view.targets)
            known = self._of_view[view.key] = np.array([self._ids.setdefault(n, len(self._ids)) for n in names])
        return known


def _surviving_proposals(
    proposals: np.ndarray, episodes: Sequence[int], target_ids: Sequence[np.ndarray], beam_size: int
) -> np.ndarray:
    """Flat indices (row * width + action) of the proposals that survive a beam-search step.

    Per episode (its rows contiguous in ``episodes``), best first, ties to the better-ranked
    row and then the lower action: at most ``beam_size`` finite proposals, one per target
    viewpoint and one STOP per viewpoint (state factoring: a better proposal claims it first).
    """
    rows, width = proposals.shape
    flat = proposals.ravel()
    finite = np.flatnonzero(np.isfinite(flat))
    row_of = finite // width
    episodes = np.asarray(episodes)
    run = np.cumsum(np.concatenate(([0], episodes[1:] != episodes[:-1])))[row_of]  # the episode's run of rows
    ranked = np.lexsort((finite, -flat[finite], run))
    order, sorted_run = finite[ranked], run[ranked]
    targets = pad_rows(list(target_ids), fill=-1, width=width)[0].ravel()
    stop = (order % width == STOP).astype(np.int64)
    claim = (sorted_run * (targets.max() + 2) + targets[order] + 1) * 2 + stop
    _, first = np.unique(claim, return_index=True)
    kept = np.sort(first)  # first claims, in ranked order
    kept_run = sorted_run[kept]
    rank = np.arange(len(kept)) - np.searchsorted(kept_run, kept_run)
    return order[kept[rank < beam_size]]


@dataclass(eq=False, slots=True)
class _BeamNode:
    """A beam: the viewpoint it stands at, its score so far and how it got there."""

    pose: TrajectoryStep
    depth: int
    score: float  # accumulated log score of the decisions that led here
    episode: int
    parent: _BeamNode | None = None
    action: int = STOP  # the action the parent took to get here
    view: View | None = None  # where it was expanded, for records
    readings: Readings | None = None  # the batched step it was expanded in, and its row there
    row: int = 0


@dataclass(eq=False)
class _BeamSearch:
    episode: InstructionEpisode
    length: int  # the instruction's tokens, the text attention's width in records
    expanded: list[tuple[int, str]] = field(default_factory=list)  # (depth, viewpoint) in evaluation order
    finished: list[tuple[float, _BeamNode]] = field(default_factory=list)  # (score, node that stopped)
    best: float = -math.inf  # the best finished score so far (beam_early_stop)

    def finish(self, score: float, node: _BeamNode) -> None:
        self.finished.append((score, node))
        self.best = max(self.best, score)

    def result(self, headings: Headings) -> BeamResult:
        # max() keeps the first of equal scores: the earliest, best-ranked finished path
        score, last = max(self.finished, key=lambda item: item[0])
        chain: list[_BeamNode] = []
        node: _BeamNode | None = last
        while node is not None:
            chain.append(node)
            node = node.parent
        chain.reverse()
        final = [n.pose for n in chain]
        decisions = []
        for position, n in enumerate(chain):
            action = chain[position + 1].action if position + 1 < len(chain) else STOP
            event = EVENT_STOP if action == STOP else EVENT_MOVE
            evaluation = n.readings.evaluation(n.row, self.length)  # a node on a final path was expanded
            decisions.append(Decision(event, action, None, n.depth, n.view, evaluation, True))
        return BeamResult(final, self.walk(headings, final), decisions, self.expanded, score)

    def walk(self, headings: Headings, final: list[TrajectoryStep]) -> list[TrajectoryStep]:
        """Visit the expanded viewpoints in order, then end with the final path.

        Unless the walk already ends with it (as with one beam), the agent returns to the
        start along a shortest path and follows the final path once more.
        """
        start = self.episode.path[0]
        walked: list[TrajectoryStep] = [(start, float(self.episode.heading), 0.0)]
        here = start
        for _, viewpoint in self.expanded[1:]:
            walked.extend(headings.walk(here, viewpoint))
            here = viewpoint
        if [p[0] for p in walked[-len(final) :]] != [p[0] for p in final]:
            walked.extend(headings.walk(here, start))
            walked.extend(final[1:])
        return walked
