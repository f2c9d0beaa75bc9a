"""Progress inference as the paper's released code runs it: a beam constrained to one viewpoint that rolls back.

Ma et al.'s code (``progress_inference`` in ``tasks/R2R-pano/agents/pano_agent.py``, run with
``--progress_inference 1 --beam_size 5``) keeps ``width`` beams that all stand where the agent
stands, X:

* Candidates: each beam q proposes X's ``width`` most probable actions a, scored
  S_q + log pi(a | X); the ``width`` best (ties: better action, then better beam) are the
  next beams and their scores the next S (at the start S = [0], one beam). All beams share
  X, so the candidates are a prefix of X's actions by probability: all ``width`` of them at
  the start, often fewer later, where S holds the best sums over earlier viewpoints' ranks.
* Each distinct candidate is evaluated where it leads (STOP: at X after stopping), giving
  the monitor's estimate p. In probability order the first with p above the estimate T of
  the last viewpoint taken is taken (T = p); if none is above, the agent rolls back: it
  takes the candidate with the highest p (the first of equals), and T falls to that p.
  T starts at -inf, so the first candidate at the start is always taken; taking STOP ends
  the walk, and after ``max_steps`` moves taken it ends without one, as greedy decoding.

The released code evaluates all candidates at once by teleporting. Here the agent walks:
to each candidate in turn (STOP is evaluated at X's observation, without moving), back to X
when the estimate did not rise, and after a rollback back once more and on to the chosen
candidate (unless it stands there), which is evaluated again on arrival. The decisions are
the released code's; the walked trajectory holds every excursion (the released code logs
only those before the chosen candidate of a rollback). With ``width`` 1 this is greedy
decoding. README, "The agent", compares it with the text's rule (mode ``progress``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import torch

from graph_sim.panorama import STOP
from selfmon_ros.agent.decoding import (
    EVENT_BACKTRACK,
    EVENT_MAX_STEPS,
    Decision,
    Evaluation,
    Projected,
    View,
    choice,
    evaluate,
    join_rows,
    ranked_actions,
    single_row,
)
from selfmon_ros.agent.model import StepOutput

if TYPE_CHECKING:
    from selfmon_ros.agent.decoding import Decoder


@dataclass(eq=False)
class _Stand:
    """A viewpoint the walk evaluated, with the decoder output to go on from."""

    view: View
    depth: int  # moves taken before it
    evaluation: Evaluation
    step_row: tuple[StepOutput, Projected]


@dataclass(eq=False)
class _Search:
    """Where one walk's search stands."""

    sums: list[float] = field(default_factory=lambda: [0.0])  # S, best first
    threshold: float = -math.inf  # T: the estimate of the last viewpoint taken
    node: _Stand | None = None  # X: where the candidates lead from (None: the start is not evaluated yet)
    trials: list[int] = field(default_factory=list)  # X's distinct candidates, most probable first
    next: int = 0  # how many of ``trials`` were tried
    tried: list[tuple[int, float, _Stand | None]] = field(default_factory=list)  # (action, p, where; STOP: None)
    away: _Stand | None = None  # the candidate the agent stands at (None: at X)
    chosen: bool = False  # a rollback chose a candidate: the next observation is where it leads


class RollbackSearch:
    """The ``rollback`` mode of a :class:`~selfmon_ros.agent.decoding.Decoder`: every walk's search.

    It answers :meth:`Decoder.step` with the decoder's walks, state and cache; its answers
    have the shapes of progress inference's (a walk back is followed by the decision taken
    on arrival), and every observation but one after a walk back is a decoder step (a STOP
    candidate is one more, at X's observation).
    """

    def __init__(self, decoder: Decoder, width: int) -> None:
        self.decoder, self.width = decoder, width
        self.searches: list[_Search] = []

    def begin(self) -> None:
        self.searches = [_Search() for _ in self.decoder.walks]

    def step(self, rows: list[int], views: Sequence[View]) -> list[list[Decision]]:
        d = self.decoder
        self._answers: list[list[Decision]] = [[] for _ in rows]
        self._moves: list[tuple[int, tuple[StepOutput, Projected], int]] = []  # (walk, row to advance, action)
        self._stops: list[tuple[int, int]] = []  # (position in rows, walk) whose STOP candidate awaits its step
        device = d.state.h.device
        state = d.state
        if rows != d.state_rows:
            position = {row: p for p, row in enumerate(d.state_rows)}
            state = state.select(torch.tensor([position[r] for r in rows], dtype=torch.long, device=device))
        index = torch.tensor(rows, dtype=torch.long, device=device)
        batch = evaluate(d.model, d.cfg, d.cache, d.encoded.select(index), state, views)
        for k, (row, view) in enumerate(zip(rows, views, strict=True)):
            search = self.searches[row]
            depth = 0 if search.node is None else search.node.depth + 1
            stand = _Stand(
                view,
                depth,
                batch.evaluation(k, d.lengths[row]),
                single_row(batch.output, batch.table, k, len(view.targets) + 1),
            )
            if search.node is None or search.chosen:
                search.chosen = False
                self._take(k, row, stand)
            else:
                self._judge(k, row, search.trials[search.next - 1], stand.evaluation.progress, stand)
        while self._stops:  # STOP candidates: a step at X after stopping there
            waiting, self._stops = self._stops, []
            nodes = [self.searches[row].node for _, row in waiting]
            joined, table = join_rows([n.step_row for n in nodes])
            stopped = d.model.advance(joined, table, torch.zeros(len(nodes), dtype=torch.long, device=device))
            index = torch.tensor([row for _, row in waiting], dtype=torch.long, device=device)
            after = evaluate(d.model, d.cfg, d.cache, d.encoded.select(index), stopped, [n.view for n in nodes])
            for p, (k, row) in enumerate(waiting):
                self._judge(k, row, STOP, float(after.progress[p]), None)
        if self._moves:
            joined, table = join_rows([m[1] for m in self._moves])
            chosen = torch.tensor([m[2] for m in self._moves], dtype=torch.long, device=device)
            d.state = d.model.advance(joined, table, chosen)
        d.state_rows = [row for row, _, _ in self._moves]
        return self._answers

    def _candidates(self, sums: list[float], log_probs) -> tuple[list[int], list[float]]:
        """X's distinct candidate actions in probability order, and the next beams' scores S."""
        ranked = ranked_actions(log_probs)[: self.width]
        proposals = [(total + float(log_probs[a]), rank) for rank, a in enumerate(ranked) for total in sums]
        best = sorted(proposals, key=lambda proposal: -proposal[0])[: self.width]  # stable: ties keep rank, beam
        return [ranked[rank] for rank in dict.fromkeys(rank for _, rank in best)], [score for score, _ in best]

    def _take(self, k: int, row: int, stand: _Stand) -> None:
        """Go on from ``stand`` (where the agent now stands): the end at the step limit, or its first candidate."""
        search, walk = self.searches[row], self.decoder.walks[row]
        if stand.depth > 0:  # the start sets no threshold: its first candidate is always taken
            search.threshold = stand.evaluation.progress
        search.node, search.away, walk.depth = stand, None, stand.depth
        if stand.depth >= self.decoder.cfg.max_steps:
            walk.finished = True
            answer = self._answers[k]
            answer.append(Decision(EVENT_MAX_STEPS, None, None, stand.depth, stand.view, stand.evaluation, not answer))
            return
        search.trials, search.sums = self._candidates(search.sums, stand.evaluation.log_probs)
        search.next, search.tried = 0, []
        self._try_next(k, row)

    def _judge(self, k: int, row: int, action: int, progress: float, stand: _Stand | None) -> None:
        """A candidate's estimate is in: take it if it rose above T, else try the next one."""
        search = self.searches[row]
        if stand is not None:
            search.away = stand
        if progress > search.threshold:
            if action == STOP:
                self._stop(k, row, search.next - 1)
            else:
                self._take(k, row, stand)
            return
        search.tried.append((action, progress, stand))
        self._try_next(k, row)

    def _try_next(self, k: int, row: int) -> None:
        """Move to X's next candidate (or evaluate STOP); with none left, roll back to the best one."""
        search, walk = self.searches[row], self.decoder.walks[row]
        if search.next < len(search.trials):
            action = search.trials[search.next]
            search.next += 1
            if action == STOP:
                self._stops.append((k, row))
            else:
                self._move(k, row, action, search.next - 1)
            return
        walk.rollbacks += 1
        action, _, stand = max(search.tried, key=lambda t: t[1])  # max keeps the first of equal estimates
        if stand is not None and stand is search.away:
            self._take(k, row, stand)  # the agent stands there
        elif action == STOP:
            self._stop(k, row, search.trials.index(STOP))
        else:
            search.chosen = True
            self._move(k, row, action, search.trials.index(action))

    def _walk_back(self, k: int, row: int) -> None:
        search = self.searches[row]
        away, answer = search.away, self._answers[k]
        if away is None:
            return
        self.decoder.walks[row].backtracks += 1
        back = Decision(
            EVENT_BACKTRACK, None, search.node.view.viewpoint, away.depth, away.view, away.evaluation, not answer
        )
        answer.append(replace(back, previous_progress=search.threshold))
        search.away = None

    def _move(self, k: int, row: int, action: int, rank: int) -> None:
        self._walk_back(k, row)
        node, answer = self.searches[row].node, self._answers[k]
        answer.append(choice(action, node.view, node.depth, node.evaluation, not answer, rank))
        self.decoder.walks[row].depth = node.depth + 1
        self._moves.append((row, node.step_row, action))

    def _stop(self, k: int, row: int, rank: int) -> None:
        self._walk_back(k, row)
        node, answer = self.searches[row].node, self._answers[k]
        answer.append(choice(STOP, node.view, node.depth, node.evaluation, not answer, rank))
        self.decoder.walks[row].finished = True
