"""Decoding a trained agent: greedy, progress inference and state-factored beam search.

All three modes (Ma et al. 2019, section 3.3) run a batch of instructions at once, in
eval mode, without randomness, so the same model and episodes give the same result.

* ``greedy`` -- the most probable action at every step, until STOP or ``max_steps``
  moves (what training validates with). Stepped through :class:`graph_sim.env.BatchEnv`.
* ``progress`` -- greedy, but after every move the progress monitor's estimate at the new
  viewpoint is compared with the one at the previous viewpoint. If it fell, the agent
  walks back, restores the decoder state it had there, and takes the next most probable
  action it has not tried there yet (STOP included, so a viewpoint whose every move looked
  worse ends the episode). A move is accepted when progress did not fall (``p_v >= p_u``),
  or when the episode has used up ``max_backtracks``. At most ``max_steps`` accepted
  moves, so an episode makes at most ``max_steps + max_backtracks`` forward moves and
  ``max_backtracks`` moves back. The final path is the chain of accepted moves; the
  leaderboard trajectory is what the agent physically walked, moves back included.
* ``beam`` -- beam search over paths with ``beam_size`` beams per instruction. The score
  of a path is accumulated in log space: every viewpoint u it decides at (the final one,
  where it chooses STOP, included) adds ``log pi(a_u | u) + log((p_u + 1) / 2)``, the
  log-probability of the action it took there plus the log of the progress estimate at u
  mapped to [0, 1] -- the paper's "action probability x normalised progress", as
  products over the path. (Without a progress monitor only the action term is used,
  i.e. Fried et al.'s follower search.) At every step all live beams of all instructions
  are evaluated as one batch; each beam proposes every valid action, and per instruction
  the ``beam_size`` best proposals survive. States are factored by viewpoint: of the
  proposals that move to the same viewpoint in one step only the best is kept (likewise
  one STOP per viewpoint), so no two beams expand the same viewpoint at once. A later
  step may enter a viewpoint again (with a different decoder state and fewer steps
  left; forbidding it would also stop one beam from being greedy decoding). A STOP
  proposal finishes its path; a beam at ``max_steps`` moves may only stop. The search
  ends when no beam is live, and the finished path with the best score is the result.
  With ``beam_size`` 1 this is exactly greedy decoding.

  Beam search observes many viewpoints, so the R2R leaderboard charges it for all of
  them (paper Table 1): the leaderboard trajectory walks, along shortest paths of the
  graph, from one expanded viewpoint to the next in the order they were expanded (best
  beam first within a step), then -- unless that walk already ends with the final path,
  as it does with one beam -- back to the start and along the final path. It therefore
  ends with the final path: same NE and SR as the final path, larger OSR and length.

Every mode returns, per instruction, both trajectories as ``[(viewpoint, heading,
elevation), ...]`` (R2R leaderboard layout; for greedy they are the same) and one record
per decision (viewpoint, candidate count, progress estimate, textual attention over the
instruction's tokens, chosen action and its probability) for JSONL logs.

g(v) and its products with the decoder's weights are computed once per pose with
:class:`selfmon_ros.agent.model.ProjectionCache`. The key is ``(scan, viewpoint,
heading, elevation)``, not ``(scan, viewpoint)``: the orientation half of a candidate
feature is relative to the agent's heading, which depends on where it came from.
Instructions are batched grouped by scan (results keep the input order) so that beams
and episodes in one house share cached poses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from graph_sim import formats
from graph_sim.env import BatchEnv, FeatureSource, Observation
from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.metrics import EpisodeMetrics, aggregate, score_walks
from graph_sim.panorama import STOP, Candidate, candidate_features, navigable
from graph_sim.world import Scan, World
from selfmon_ros.agent.batching import collate_candidates, collate_feature_arrays, encode_instructions
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import (
    CandidateTable,
    DecoderState,
    Encoded,
    ProjectionCache,
    SelfMonitoringAgent,
    StepOutput,
)
from selfmon_ros.agent.vocab import Vocabulary

GREEDY, PROGRESS, BEAM = "greedy", "progress", "beam"
MODES = (GREEDY, PROGRESS, BEAM)

# (p + 1) / 2 is clamped here before the log: tanh can saturate to exactly -1 in float32,
# and a -inf term would make every path through that viewpoint tie at -inf.
PROGRESS_FLOOR = 1e-6
# Poses kept between batches; the cache is emptied when a batch ends above this. A pose
# holds its candidate features, g(v) and, once revisited, g(v)'s products with the
# decoder's weights: (K + 1) x (F + P + 12H) floats at most.
DEFAULT_CACHE_POSES = 4096
RECORD_DECIMALS = 6  # rounding of floats in the JSONL records

EVENT_MOVE, EVENT_STOP, EVENT_BACKTRACK, EVENT_MAX_STEPS = "move", "stop", "backtrack", "max_steps"

Projected = Tensor | CandidateTable  # what ProjectionCache.lookup gives: g(v), or g(v) with its weight products


# --------------------------------------------------------------------------- results


@dataclass
class EpisodeResult:
    """What one instruction produced under one inference mode."""

    instr_id: str
    scan: str
    final: list[TrajectoryStep]  # the path the agent commits to; it stops at the last viewpoint
    leaderboard: list[TrajectoryStep]  # every viewpoint physically traversed, in order; ends where final ends
    records: list[dict[str, Any]]  # one per decision, JSON-ready
    expanded: list[tuple[int, str]]  # (moves so far, viewpoint) of every decoder step, in order
    backtracks: int = 0  # progress inference: moves rejected and walked back
    score: float | None = None  # beam search: accumulated log score of the final path

    @property
    def evaluations(self) -> int:
        """Decoder steps spent on this instruction."""
        return len(self.expanded)


@dataclass
class InferenceResult:
    """Per-instruction results in the order the episodes were given."""

    mode: str
    episodes: list[EpisodeResult]
    cache_hits: int = 0
    cache_misses: int = 0

    def final_trajectories(self) -> dict[str, list[TrajectoryStep]]:
        return {e.instr_id: e.final for e in self.episodes}

    def leaderboard_trajectories(self) -> dict[str, list[TrajectoryStep]]:
        return {e.instr_id: e.leaderboard for e in self.episodes}

    def records(self) -> Iterator[dict[str, Any]]:
        for episode in self.episodes:
            yield from episode.records


# --------------------------------------------------------------------------- entry points


def run_inference(
    model: SelfMonitoringAgent,
    vocab: Vocabulary,
    world: World,
    features: FeatureSource,
    episodes: Sequence[InstructionEpisode],
    mode: str,
    cfg: AgentConfig,
    batch_size: int | None = None,
    max_backtracks: int | None = None,
    cache_poses: int = DEFAULT_CACHE_POSES,
) -> InferenceResult:
    """Decode every episode with ``mode`` (``greedy`` | ``progress`` | ``beam``).

    ``features(scan, viewpoint)`` gives a (36, D) panorama (e.g. ``FeatureStore.get``).
    ``cfg`` supplies ``max_steps``, ``beam_size``, ``feature_dim`` and ``use_vision``;
    ``batch_size`` defaults to ``cfg.batch_size`` instructions per batch (beam search
    evaluates up to ``batch_size * beam_size`` rows per step); ``max_backtracks`` (progress
    inference only) defaults to ``cfg.max_steps``. The model is put in eval mode for the
    run and returned to its previous mode afterwards.
    """
    if mode not in MODES:
        raise ValueError(f"unknown inference mode {mode!r}; choose one of {MODES}")
    batch_size = cfg.batch_size if batch_size is None else batch_size
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    max_backtracks = cfg.max_steps if max_backtracks is None else max_backtracks
    if max_backtracks < 0:
        raise ValueError(f"max_backtracks must be >= 0, got {max_backtracks}")
    if mode == PROGRESS and not model.has_progress_monitor:
        raise ValueError("progress inference needs a progress monitor (arch 'selfmon' with progress_monitor=True)")

    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            decoder = _Decoder(model, vocab, world, features, cfg)
            results: list[EpisodeResult | None] = [None] * len(episodes)
            order = sorted(range(len(episodes)), key=lambda i: episodes[i].scan)  # stable: input order per scan
            for start in range(0, len(order), batch_size):
                chunk_index = order[start : start + batch_size]
                chunk = [episodes[i] for i in chunk_index]
                if mode == GREEDY:
                    chunk_results = decoder.greedy(chunk)
                elif mode == PROGRESS:
                    chunk_results = decoder.progress(chunk, max_backtracks)
                else:
                    chunk_results = decoder.beam(chunk, cfg.beam_size)
                for i, result in zip(chunk_index, chunk_results, strict=False):
                    results[i] = result
                if len(decoder.cache) > cache_poses:
                    decoder.clear()
    finally:
        model.train(was_training)
    return InferenceResult(mode, [r for r in results if r is not None], decoder.cache.hits, decoder.cache.misses)


def write_outputs(result: InferenceResult, out_dir: str | Path) -> dict[str, Path]:
    """Write ``<mode>_submission.json`` (leaderboard trajectories, what R2R's server
    scores), ``<mode>_final.json`` (final paths, same layout) and ``<mode>_records.jsonl``
    (one decision per line). Returns the paths by kind."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "submission": out_dir / f"{result.mode}_submission.json",
        "final": out_dir / f"{result.mode}_final.json",
        "records": out_dir / f"{result.mode}_records.jsonl",
    }
    formats.write_submission(paths["submission"], result.leaderboard_trajectories())
    formats.write_submission(paths["final"], result.final_trajectories())
    partial = paths["records"].with_name(paths["records"].name + ".partial")
    with open(partial, "w") as stream:
        for record in result.records():
            stream.write(json.dumps(record) + "\n")
    partial.replace(paths["records"])
    return paths


def evaluate_result(
    result: InferenceResult, world: World, episodes: Sequence[InstructionEpisode]
) -> dict[str, dict[str, float]]:
    """Mean graph_sim metrics of the final paths and of the leaderboard trajectories."""
    metrics = metrics_per_episode(result, world, episodes)
    return {kind: aggregate(list(per_episode.values())) for kind, per_episode in metrics.items()}


def metrics_per_episode(
    result: InferenceResult, world: World, episodes: Sequence[InstructionEpisode]
) -> dict[str, dict[str, EpisodeMetrics]]:
    """Per-instruction metrics, ``{"final": {...}, "leaderboard": {...}}``."""
    kinds = {"final": result.final_trajectories(), "leaderboard": result.leaderboard_trajectories()}
    return {kind: score_walks(trajectories, episodes, world) for kind, trajectories in kinds.items()}


# --------------------------------------------------------------------------- internals


@dataclass
class _StepView:
    """The CPU side of one batched decoder step: what decisions and records read.

    Search nodes keep this, not the step's tensors, so a finished step's batch (its
    candidate tables above all) is freed once its children's states are computed.
    """

    candidates: list[list[Candidate]]
    log_probs: np.ndarray  # (N, W) float64, -inf at padding
    progress: np.ndarray | None  # (N,) float64
    text_attention: np.ndarray  # (N, L)


def _single_row(output: StepOutput, table: Projected, row: int, width: int) -> tuple[StepOutput, Projected]:
    """Row ``row`` of a step, trimmed to its ``width`` actions and copied out of the batch."""
    index = torch.tensor([row], device=output.logits.device)
    single = StepOutput(
        output.logits[row : row + 1, :width].clone(),
        None if output.progress is None else output.progress[row : row + 1].clone(),
        output.text_attention[row : row + 1].clone(),
        output.visual_attention[row : row + 1, :width].clone(),
        output.state.select(index),
    )
    if isinstance(table, CandidateTable):
        return single, CandidateTable(*(t[row : row + 1, :width].clone() for t in table))
    return single, table[row : row + 1, :width].clone()


def _pad_cat(tensors: Sequence[Tensor], fill: float) -> Tensor:
    """Join single rows of different widths (dim 1) into one batch, padding with ``fill``."""
    width = max(t.shape[1] for t in tensors)
    padded = []
    for t in tensors:
        pad = [0, 0] * (t.dim() - 2) + [0, width - t.shape[1]]
        padded.append(F.pad(t, pad, value=fill))
    return torch.cat(padded, dim=0)


def _join_rows(rows: Sequence[tuple[StepOutput, Projected]]) -> tuple[StepOutput, Projected]:
    """Stack stored single-row step outputs and their g(v) into one batch for ``model.advance``.

    Rows kept from different steps may hold a table or a plain g(v) tensor (the cache
    builds tables only for revisited viewpoints); a mixed batch is joined as g(v) tensors.
    """
    outputs = [r[0] for r in rows]
    states = [o.state for o in outputs]
    gate_rows = [s.prev_action_gates for s in states]
    gates = None if any(g is None for g in gate_rows) else torch.cat(gate_rows)
    joined = StepOutput(
        _pad_cat([o.logits for o in outputs], -math.inf),
        None if outputs[0].progress is None else torch.cat([o.progress for o in outputs]),
        torch.cat([o.text_attention for o in outputs]),
        _pad_cat([o.visual_attention for o in outputs], 0.0),
        DecoderState(
            torch.cat([s.h for s in states]),
            torch.cat([s.c for s in states]),
            torch.cat([s.prev_action for s in states]),
            gates,
        ),
    )
    tables = [r[1] for r in rows]
    if all(isinstance(t, CandidateTable) for t in tables):
        fields = range(len(CandidateTable._fields))
        return joined, CandidateTable(*(_pad_cat([t[k] for t in tables], 0.0) for k in fields))
    return joined, _pad_cat([t.projected if isinstance(t, CandidateTable) else t for t in tables], 0.0)


def _take(output: StepOutput, table: Projected, index: Tensor) -> tuple[StepOutput, Projected]:
    """Rows ``index`` of one batched step (beam search forks parents into children)."""
    selected = StepOutput(
        output.logits.index_select(0, index),
        None if output.progress is None else output.progress.index_select(0, index),
        output.text_attention.index_select(0, index),
        output.visual_attention.index_select(0, index),
        output.state.select(index),
    )
    if isinstance(table, CandidateTable):
        return selected, CandidateTable(*(t.index_select(0, index) for t in table))
    return selected, table.index_select(0, index)


class _Headings:
    """World headings of graph moves, as the environment sets them after a move (memoised)."""

    def __init__(self, scan: Scan) -> None:
        self.scan = scan
        self._from: dict[str, dict[str, float]] = {}

    def __call__(self, here: str, there: str) -> float:
        table = self._from.get(here)
        if table is None:
            table = self._from[here] = {c.viewpoint: c.heading for c in navigable(self.scan, here, 0.0)}
        if there not in table:
            raise ValueError(f"scan {self.scan.name!r}: {there!r} is not navigable from {here!r}")
        return table[there]

    def walk(self, here: str, there: str) -> list[TrajectoryStep]:
        """Poses after each move of a shortest path ``here -> there`` (empty if already there)."""
        path = self.scan.shortest_path(here, there)
        return [(b, self(a, b), 0.0) for a, b in zip(path, path[1:], strict=False)]


class _Decoder:
    """The model, the world and the per-run projection cache shared by the three modes."""

    def __init__(
        self, model: SelfMonitoringAgent, vocab: Vocabulary, world: World, features: FeatureSource, cfg: AgentConfig
    ) -> None:
        self.model = model
        self.vocab = vocab
        self.world = world
        self.features = features
        self.cfg = cfg
        self.device = next(model.parameters()).device
        self.cache = ProjectionCache(model)
        # Candidates and features per pose key, kept as long as the projection cache keeps the pose.
        self.observed: dict[Hashable, tuple[list[Candidate], np.ndarray]] = {}
        self.headings: dict[str, _Headings] = {}

    def clear(self) -> None:
        """Forget cached poses (between batches, to bound memory)."""
        self.cache.clear()
        self.observed.clear()

    def headings_of(self, scan: str) -> _Headings:
        if scan not in self.headings:
            self.headings[scan] = _Headings(self.world[scan])
        return self.headings[scan]

    # -- shared pieces -------------------------------------------------------------------
    def encode(self, chunk: Sequence[InstructionEpisode]) -> tuple[Encoded, list[int]]:
        """Encoded instructions and each one's token count (for trimming attention)."""
        tokens, lengths, _ = encode_instructions(self.vocab, [e.instruction for e in chunk], self.cfg.max_words)
        # Not model.fold_instructions: its (B, L, 4H) word gates make the per-step row selection
        # of beam search cost more than the gate products they save.
        encoded = self.model.encode(tokens.to(self.device), lengths.to(self.device))
        return encoded, encoded.mask.sum(dim=1).tolist()

    def observe(self, scan: str, pose: TrajectoryStep) -> tuple[list[Candidate], np.ndarray]:
        """Candidates and their features at a pose, exactly as :class:`BatchEnv` computes them."""
        key = (scan, *pose)
        seen = self.observed.get(key)
        if seen is None:
            viewpoint, heading, elevation = pose
            cands = navigable(self.world[scan], viewpoint, heading, elevation)
            seen = self.observed[key] = (cands, candidate_features(np.asarray(self.features(scan, viewpoint)), cands))
        return seen

    def step(
        self,
        encoded: Encoded,
        rows: Sequence[int],
        state: DecoderState,
        keys: Sequence[Hashable],
        candidates: Tensor,
        mask: Tensor,
        cands: list[list[Candidate]],
    ) -> tuple[StepOutput, Projected, _StepView]:
        """One decoder step for ``rows`` of ``encoded`` at the poses named by ``keys``."""
        mask = mask.to(self.device)
        table = self.cache.lookup(list(keys), candidates.to(self.device), mask)
        index = torch.tensor(list(rows), dtype=torch.long, device=self.device)
        out = self.model.step(encoded.select(index), state, table, mask)
        log_probs = torch.log_softmax(out.logits.double(), dim=1).cpu().numpy()
        progress = None if out.progress is None else out.progress.double().cpu().numpy()
        return out, table, _StepView(cands, log_probs, progress, out.text_attention.cpu().numpy())

    def evaluate_poses(
        self,
        encoded: Encoded,
        rows: Sequence[int],
        state: DecoderState,
        scans: Sequence[str],
        poses: Sequence[TrajectoryStep],
    ) -> tuple[StepOutput, Projected, _StepView]:
        """:meth:`step` at poses the search chose, observed as :class:`BatchEnv` would."""
        observed = [self.observe(scan, pose) for scan, pose in zip(scans, poses, strict=False)]
        candidates, mask = collate_feature_arrays([o[1] for o in observed], self.cfg.feature_dim, self.cfg.use_vision)
        keys = [(scan, *pose) for scan, pose in zip(scans, poses, strict=False)]
        return self.step(encoded, rows, state, keys, candidates, mask, [o[0] for o in observed])

    @staticmethod
    def record(
        episode: InstructionEpisode,
        step: int,
        depth: int,
        viewpoint: str,
        ev: _StepView,
        row: int,
        length: int,
        action: int | None,
        event: str,
        **extra: Any,
    ) -> dict[str, Any]:
        """One JSON-ready decision record from row ``row`` of an evaluation."""
        cands = ev.candidates[row]
        progress = None if ev.progress is None else round(float(ev.progress[row]), RECORD_DECIMALS)
        probability = None if action is None else round(math.exp(ev.log_probs[row, action]), RECORD_DECIMALS)
        target = None if action is None else viewpoint if action == STOP else cands[action - 1].viewpoint
        return {
            "instr_id": episode.instr_id,
            "step": step,
            "depth": depth,
            "viewpoint": viewpoint,
            "candidates": len(cands),
            "progress": progress,
            "text_attention": np.round(ev.text_attention[row, :length].astype(np.float64), RECORD_DECIMALS).tolist(),
            "action": action,
            "action_viewpoint": target,
            "action_probability": probability,
            "event": event,
            **extra,
        }

    # -- greedy --------------------------------------------------------------------------
    def greedy(self, chunk: Sequence[InstructionEpisode]) -> list[EpisodeResult]:
        encoded, lengths = self.encode(chunk)
        env = BatchEnv(self.world, self.features, max_steps=self.cfg.max_steps)
        obs: list[Observation] = env.reset(chunk)
        live = list(range(len(chunk)))
        state = self.model.initial_state(encoded)
        records: list[list[dict[str, Any]]] = [[] for _ in chunk]
        while live:
            live_obs = [obs[i] for i in live]
            candidates, mask = collate_candidates(live_obs, self.cfg.feature_dim, self.cfg.use_vision)
            keys = [(o.scan, o.viewpoint, o.heading, o.elevation) for o in live_obs]
            out, table, ev = self.step(encoded, live, state, keys, candidates, mask, [o.candidates for o in live_obs])
            chosen = out.logits.argmax(dim=1)
            next_state = self.model.advance(out, table, chosen)
            actions = np.zeros(len(chunk), dtype=np.int64)
            actions[live] = chosen.cpu().numpy()
            for row, i in enumerate(live):
                action = int(actions[i])
                records[i].append(
                    self.record(
                        chunk[i],
                        len(records[i]),
                        obs[i].step,
                        obs[i].viewpoint,
                        ev,
                        row,
                        lengths[i],
                        action,
                        EVENT_STOP if action == STOP else EVENT_MOVE,
                    )
                )
            obs = env.step(actions.tolist())
            keep = [row for row, i in enumerate(live) if not obs[i].done]
            state = next_state.select(torch.tensor(keep, dtype=torch.long, device=self.device))
            live = [live[row] for row in keep]
        trajectories = env.trajectories()
        return [
            EpisodeResult(
                e.instr_id,
                e.scan,
                trajectories[e.instr_id],
                list(trajectories[e.instr_id]),
                records[i],
                expanded=[(r["depth"], r["viewpoint"]) for r in records[i]],
            )
            for i, e in enumerate(chunk)
        ]

    # -- progress inference --------------------------------------------------------------
    def progress(self, chunk: Sequence[InstructionEpisode], max_backtracks: int) -> list[EpisodeResult]:
        encoded, lengths = self.encode(chunk)
        searches = [_ProgressSearch(e) for e in chunk]
        # Pending evaluations: (episode, pose, depth), their decoder states batched alongside.
        pending = [(i, (e.path[0], float(e.heading), 0.0), 0) for i, e in enumerate(chunk)]
        state = self.model.initial_state(encoded)
        while pending:
            rows = [i for i, _, _ in pending]
            out, table, ev = self.evaluate_poses(
                encoded, rows, state, [chunk[i].scan for i in rows], [p for _, p, _ in pending]
            )
            deciding: list[int] = []
            for row, (i, pose, depth) in enumerate(pending):
                search = searches[i]
                search.expanded.append((depth, pose[0]))
                progress, parent = float(ev.progress[row]), search.current
                if parent is not None and progress < parent.progress and search.backtracks < max_backtracks:
                    search.backtracks += 1
                    back = self.headings_of(chunk[i].scan)(pose[0], parent.pose[0])
                    search.trajectory.append((parent.pose[0], back, 0.0))
                    search.records.append(
                        self.record(
                            chunk[i],
                            len(search.records),
                            depth,
                            pose[0],
                            ev,
                            row,
                            lengths[i],
                            None,
                            EVENT_BACKTRACK,
                            previous_progress=round(parent.progress, RECORD_DECIMALS),
                        )
                    )
                    deciding.append(i)
                    continue
                search.current = _ProgressNode(
                    pose,
                    depth,
                    ev.candidates[row],
                    _single_row(out, table, row, 1 + len(ev.candidates[row])),
                    progress,
                    _ranked_actions(ev.log_probs[row]),
                    ev,
                    row,
                    parent=parent,
                )
                if depth >= self.cfg.max_steps:
                    search.records.append(
                        self.record(
                            chunk[i], len(search.records), depth, pose[0], ev, row, lengths[i], None, EVENT_MAX_STEPS
                        )
                    )
                    continue
                deciding.append(i)

            pending, moves = [], []
            for i in deciding:
                search = searches[i]
                node = search.current
                rank = node.tried
                action = node.ranked[rank]
                node.tried += 1
                search.records.append(
                    self.record(
                        chunk[i],
                        len(search.records),
                        node.depth,
                        node.pose[0],
                        node.view,
                        node.row,
                        lengths[i],
                        action,
                        EVENT_STOP if action == STOP else EVENT_MOVE,
                        action_rank=rank,
                    )
                )
                if action == STOP:
                    continue
                cand = node.candidates[action - 1]
                pose = (cand.viewpoint, cand.heading, 0.0)
                search.trajectory.append(pose)
                pending.append((i, pose, node.depth + 1))
                moves.append((node.step_row, action))
            if moves:
                joined, table = _join_rows([m[0] for m in moves])
                chosen = torch.tensor([m[1] for m in moves], dtype=torch.long, device=self.device)
                state = self.model.advance(joined, table, chosen)
        return [s.result() for s in searches]

    # -- beam search ---------------------------------------------------------------------
    def beam(self, chunk: Sequence[InstructionEpisode], beam_size: int) -> list[EpisodeResult]:
        encoded, lengths = self.encode(chunk)
        searches = [_BeamSearch(e) for e in chunk]
        live = [_BeamNode((e.path[0], float(e.heading), 0.0), 0, 0.0, i) for i, e in enumerate(chunk)]
        state = self.model.initial_state(encoded)
        for depth in range(self.cfg.max_steps + 1):  # every live beam has made ``depth`` moves
            if not live:
                break
            rows = [n.episode for n in live]
            out, table, ev = self.evaluate_poses(
                encoded, rows, state, [chunk[i].scan for i in rows], [n.pose for n in live]
            )
            progress_term = (
                np.zeros(len(live))
                if ev.progress is None
                else np.log(np.maximum((ev.progress + 1.0) / 2.0, PROGRESS_FLOOR))
            )
            proposals = np.array([n.score for n in live])[:, None] + progress_term[:, None] + ev.log_probs
            if depth == self.cfg.max_steps:
                proposals[:, 1:] = -np.inf  # out of moves: the only choice left is STOP
            for row, node in enumerate(live):
                node.view, node.row = ev, row
                searches[node.episode].expanded.append((node.depth, node.pose[0]))

            children: list[_BeamNode] = []
            parent_rows: list[int] = []
            chosen: list[int] = []
            width = proposals.shape[1]
            for rows_of_episode in _episode_runs(rows):
                episode = rows[rows_of_episode[0]]
                flat = proposals[rows_of_episode].ravel()
                # best first; ties go to the better-ranked beam, then the lower action index
                order = np.argsort(-flat, kind="stable")
                taken: set[tuple[str, bool]] = set()
                for f in order:
                    if len(taken) == beam_size or not np.isfinite(flat[f]):
                        break
                    row, action = rows_of_episode[f // width], int(f % width)
                    parent = live[row]
                    target = parent.pose[0] if action == STOP else ev.candidates[row][action - 1].viewpoint
                    if (target, action == STOP) in taken:
                        continue  # state factoring: a better proposal already claims this viewpoint
                    taken.add((target, action == STOP))
                    if action == STOP:
                        searches[episode].finished.append((float(flat[f]), parent))
                        continue
                    cand = ev.candidates[row][action - 1]
                    children.append(
                        _BeamNode(
                            (cand.viewpoint, cand.heading, 0.0),
                            parent.depth + 1,
                            float(flat[f]),
                            episode,
                            parent=parent,
                            action=action,
                        )
                    )
                    parent_rows.append(row)
                    chosen.append(action)
            if children:
                index = torch.tensor(parent_rows, dtype=torch.long, device=self.device)
                parents_out, parents_table = _take(out, table, index)
                state = self.model.advance(
                    parents_out, parents_table, torch.tensor(chosen, dtype=torch.long, device=self.device)
                )
            live = children
        return [s.result(self.headings_of(chunk[i].scan), lengths[i], self.record) for i, s in enumerate(searches)]


def _ranked_actions(log_probs: np.ndarray) -> list[int]:
    """Valid actions by descending probability (ties: lower index first)."""
    order = np.argsort(-log_probs, kind="stable")
    return [int(a) for a in order if np.isfinite(log_probs[a])]


def _episode_runs(rows: Sequence[int]) -> list[list[int]]:
    """Positions of consecutive equal entries: the beams of each episode (kept contiguous)."""
    runs: list[list[int]] = []
    for position, episode in enumerate(rows):
        if runs and rows[runs[-1][0]] == episode:
            runs[-1].append(position)
        else:
            runs.append([position])
    return runs


@dataclass(eq=False)
class _ProgressNode:
    """An accepted viewpoint of progress inference, with the decoder output to resume from."""

    pose: TrajectoryStep
    depth: int
    candidates: list[Candidate]
    step_row: tuple[StepOutput, Projected]  # to restore the decoder state from
    progress: float
    ranked: list[int]  # actions by descending probability
    view: _StepView  # of the step that evaluated it, for records
    row: int
    parent: _ProgressNode | None = None
    tried: int = 0  # how many of ``ranked`` were taken from here so far


@dataclass(eq=False)
class _ProgressSearch:
    episode: InstructionEpisode
    current: _ProgressNode | None = None
    trajectory: list[TrajectoryStep] = field(default_factory=list)
    records: list[dict[str, Any]] = field(default_factory=list)
    expanded: list[tuple[int, str]] = field(default_factory=list)
    backtracks: int = 0

    def __post_init__(self) -> None:
        self.trajectory.append((self.episode.path[0], float(self.episode.heading), 0.0))

    def result(self) -> EpisodeResult:
        chain = []
        node = self.current
        while node is not None:
            chain.append(node.pose)
            node = node.parent
        chain.reverse()
        return EpisodeResult(
            self.episode.instr_id,
            self.episode.scan,
            chain,
            self.trajectory,
            self.records,
            expanded=self.expanded,
            backtracks=self.backtracks,
        )


@dataclass(eq=False)
class _BeamNode:
    """A beam: the viewpoint it stands at, its score so far and how it got there."""

    pose: TrajectoryStep
    depth: int
    score: float  # accumulated log score of the decisions that led here
    episode: int
    parent: _BeamNode | None = None
    action: int = STOP  # the action the parent took to get here
    view: _StepView | None = None  # of the step that expanded it, for records
    row: int = 0


@dataclass(eq=False)
class _BeamSearch:
    episode: InstructionEpisode
    expanded: list[tuple[int, str]] = field(default_factory=list)  # (depth, viewpoint) in evaluation order
    finished: list[tuple[float, _BeamNode]] = field(default_factory=list)  # (score, node that stopped)

    def result(self, headings: _Headings, length: int, record: Callable[..., dict[str, Any]]) -> EpisodeResult:
        # max() keeps the first of equal scores: the earliest, best-ranked finished path
        score, last = max(self.finished, key=lambda item: item[0])
        chain: list[_BeamNode] = []
        node: _BeamNode | None = last
        while node is not None:
            chain.append(node)
            node = node.parent
        chain.reverse()
        final = [n.pose for n in chain]
        records = []
        for position, n in enumerate(chain):
            action = chain[position + 1].action if position + 1 < len(chain) else STOP
            records.append(
                record(
                    self.episode,
                    position,
                    n.depth,
                    n.pose[0],
                    n.view,
                    n.row,
                    length,
                    action,
                    EVENT_STOP if action == STOP else EVENT_MOVE,
                    score=round(score, RECORD_DECIMALS),
                )
            )
        return EpisodeResult(
            self.episode.instr_id,
            self.episode.scan,
            final,
            self.walk(headings, final),
            records,
            expanded=self.expanded,
            score=score,
        )

    def walk(self, headings: _Headings, final: list[TrajectoryStep]) -> list[TrajectoryStep]:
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
