"""Decoding a trained agent over a world: greedy, progress inference and beam search.

Every mode (Ma et al. 2019, section 3.3) runs a batch of instructions at once, in
eval mode, without randomness, so the same model and episodes give the same result.
Greedy decoding and both kinds of progress inference (``progress``: the text's rule;
``rollback``: the released code's, :mod:`selfmon_ros.agent.rollback`) are
:class:`selfmon_ros.agent.decoding.Decoder`'s (the ROS stepper drives the same core); here
the world observes for it.

``beam`` is state-factored beam search (:mod:`selfmon_ros.agent.beam`), with its
leaderboard trajectory walking every viewpoint it expanded.

Every mode returns, per instruction, the final path and the leaderboard trajectory as
``[(viewpoint, heading, elevation), ...]`` and one JSON-ready record per decision. The
projection cache key is ``(scan, viewpoint, heading, elevation)``: the orientation half of
a candidate feature is relative to the heading. Instructions are batched grouped by scan
(results keep the input order) so that beams and episodes in one house share cached poses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graph_sim import formats
from graph_sim.env import FeatureSource
from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.metrics import EpisodeMetrics, aggregate, score_walks
from graph_sim.panorama import ORIENTATION_DIM, STOP, Candidate, candidate_features, navigable
from graph_sim.world import Scan, World
from selfmon_ros.agent import device_greedy
from selfmon_ros.agent.batching import encode_instructions
from selfmon_ros.agent.beam import beam_search
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.decoding import (
    BEAM,
    EVENT_BACKTRACK,
    EVENT_MOVE,
    PROGRESS,
    ROLLBACK,
    ROLLBACK_WIDTH,
    Decision,
    Decoder,
    View,
)
from selfmon_ros.agent.device_greedy import DeviceWorld
from selfmon_ros.agent.folded import ProjectionCache
from selfmon_ros.agent.model import Encoded, SelfMonitoringAgent
from selfmon_ros.agent.modes import check_decoding
from selfmon_ros.agent.vocab import Vocabulary

# Poses kept between batches; the cache is emptied when a batch ends above this. A pose
# holds its candidate features, g(v) and, once revisited, g(v)'s products with the
# decoder's weights: (K + 1) x (F + P + 12H) floats at most.
DEFAULT_CACHE_POSES = 4096
# Candidate rows the device world keeps between batches (a view feature each: 512 MiB at D = 2048).
DEVICE_WORLD_ROWS = 65536
RECORD_DECIMALS = 6  # rounding of floats in the JSONL records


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
    rollbacks: int = 0  # rollback: viewpoints where no candidate raised the estimate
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
    progress_margin: float = 0.0,
    rollback_width: int = ROLLBACK_WIDTH,
    on_device: bool | None = None,
) -> InferenceResult:
    """Decode every episode with ``mode`` (``greedy`` | ``progress`` | ``beam`` | ``rollback``).

    ``features(scan, viewpoint)`` gives a (36, D) panorama (e.g. ``FeatureStore.get``).
    ``cfg`` supplies ``max_steps``, ``beam_size``, ``feature_dim`` and ``use_vision``;
    ``batch_size`` defaults to ``cfg.batch_size`` instructions per batch (beam search
    evaluates up to ``batch_size * beam_size`` rows per step); ``max_backtracks`` (progress
    inference only) defaults to ``cfg.max_steps``; a fall of the progress estimate smaller than
    ``progress_margin`` is not walked back (0: every fall is); ``rollback`` weighs
    ``rollback_width`` candidates per viewpoint. ``on_device`` (greedy, float32 weights):
    keep the world on the model's device and step without reading back
    (:mod:`selfmon_ros.agent.device_greedy`); by default on a GPU only. The model is put in
    eval mode for the run and returned to its previous mode afterwards.
    """
    batch_size = cfg.batch_size if batch_size is None else batch_size
    max_backtracks = cfg.max_steps if max_backtracks is None else max_backtracks
    check_decoding(mode, model.has_progress_monitor, max_backtracks, progress_margin, rollback_width)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = next(model.parameters()).device
    on_device = device_greedy.resolve_on_device(on_device, device, mode, cfg.weight_precision)

    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            decoder = WorldDecoder(model, vocab, world, features, cfg, tables=mode != BEAM)
            results: list[EpisodeResult | None] = [None] * len(episodes)
            order = sorted(range(len(episodes)), key=lambda i: episodes[i].scan)  # stable: input order per scan
            for start in range(0, len(order), batch_size):
                chunk_index = order[start : start + batch_size]
                chunk = [episodes[i] for i in chunk_index]
                if mode == BEAM:
                    chunk_results = decoder.beam(chunk, cfg.beam_size)
                elif on_device:
                    chunk_results = decoder.walk_on_device(chunk, until_all_stopped=device.type != "cuda")
                else:
                    chunk_results = decoder.walk(chunk, mode, max_backtracks, progress_margin, rollback_width)
                for i, result in zip(chunk_index, chunk_results, strict=False):
                    results[i] = result
                if len(decoder.cache) > cache_poses or len(decoder.device_world) > DEVICE_WORLD_ROWS:
                    decoder.clear()
                elif len(decoder.observed) > cache_poses:  # the cache evicts by itself; the pose memo does not
                    decoder.observed.clear()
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
    with formats.atomic_output(paths["records"]) as stream:
        for record in result.records():
            stream.write(json.dumps(record) + "\n")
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


class Headings:
    """World headings of graph moves, as the environment sets them after a move (memoised)."""

    def __init__(self, scan: Scan) -> None:
        self.scan = scan
        self._from: dict[str, dict[str, float]] = {}
        self._walks: dict[tuple[str, str], tuple[TrajectoryStep, ...]] = {}

    def __call__(self, here: str, there: str) -> float:
        table = self._from.get(here)
        if table is None:
            table = self._from[here] = {c.viewpoint: c.heading for c in navigable(self.scan, here, 0.0)}
        if there not in table:
            raise ValueError(f"scan {self.scan.name!r}: {there!r} is not navigable from {here!r}")
        return table[there]

    def walk(self, here: str, there: str) -> tuple[TrajectoryStep, ...]:
        """Poses after each move of a shortest path ``here -> there`` (empty if already there); beams of
        one house ask for the same walks again and again."""
        walk = self._walks.get((here, there))
        if walk is None:
            path = self.scan.shortest_path(here, there)
            walk = self._walks[here, there] = tuple((b, self(a, b), 0.0) for a, b in zip(path, path[1:], strict=False))
        return walk


class WorldDecoder:
    """The model, the world and the per-run projection cache shared by every mode."""

    def __init__(
        self,
        model: SelfMonitoringAgent,
        vocab: Vocabulary,
        world: World,
        features: FeatureSource,
        cfg: AgentConfig,
        tables: bool = True,
    ) -> None:
        self.model = model
        self.vocab = vocab
        self.world = world
        self.features = features
        self.cfg = cfg
        self.device = next(model.parameters()).device
        # ``tables`` False (beam search): a table pays only at a viewpoint seen again, and beams rarely are
        # (float32 beams ran 0.9x the time without them, batch 64; low precision always steps from tables).
        self.cache = ProjectionCache(model, table_after=2 if tables else None, precision=cfg.weight_precision)
        # Candidates and view per pose key: a memo of the world's observations, bounded like the cache.
        self.observed: dict[tuple[str, str, float, float], tuple[list[Candidate], View]] = {}
        self.headings: dict[str, Headings] = {}
        view_dim = cfg.feature_dim - ORIENTATION_DIM
        self.device_world = DeviceWorld(world, features, view_dim, self.device, cfg.use_vision)  # for walk_on_device

    def clear(self) -> None:
        """Forget cached poses (between batches, to bound memory)."""
        self.cache.clear()
        self.observed.clear()
        self.device_world.clear()

    def headings_of(self, scan: str) -> Headings:
        if scan not in self.headings:
            self.headings[scan] = Headings(self.world[scan])
        return self.headings[scan]

    def encode(self, chunk: Sequence[InstructionEpisode]) -> tuple[Encoded, list[int]]:
        """Encoded instructions and each one's token count (for trimming attention)."""
        tokens, lengths, _ = encode_instructions(self.vocab, [e.instruction for e in chunk], self.cfg.max_words)
        # Not folded.fold_instructions: its (B, L, 4H) word gates make the per-step row selection
        # of beam search cost more than the gate products they save.
        encoded = self.cache.encode(tokens.to(self.device), lengths.to(self.device))
        return encoded, encoded.mask.sum(dim=1).tolist()

    def view(self, scan: str, pose: TrajectoryStep) -> tuple[list[Candidate], View]:
        """Candidates and the decoder's view at a pose, as :class:`graph_sim.env.BatchEnv` observes them."""
        key = (scan, *pose)
        seen = self.observed.get(key)
        if seen is None:
            viewpoint, heading, elevation = pose
            cands = navigable(self.world[scan], viewpoint, heading, elevation)
            features = candidate_features(np.asarray(self.features(scan, viewpoint)), cands)
            seen = self.observed[key] = (cands, View(key, viewpoint, tuple(c.viewpoint for c in cands), features))
        return seen

    @staticmethod
    def record(instr_id: str, step: int, d: Decision, **extra: Any) -> dict[str, Any]:
        """One JSON-ready decision record (``d`` has an evaluation)."""
        ev, view, action = d.evaluation, d.at, d.action
        progress = None if ev.progress is None else round(ev.progress, RECORD_DECIMALS)
        probability = None if action is None else round(math.exp(ev.log_probs[action]), RECORD_DECIMALS)
        target = None if action is None else view.viewpoint if action == STOP else view.targets[action - 1]
        if d.event == EVENT_BACKTRACK:
            extra["previous_progress"] = round(d.previous_progress, RECORD_DECIMALS)
        return {
            "instr_id": instr_id,
            "step": step,
            "depth": d.depth,
            "viewpoint": view.viewpoint,
            "candidates": len(view.targets),
            "progress": progress,
            "text_attention": np.round(ev.text_attention.astype(np.float64), RECORD_DECIMALS).tolist(),
            "action": action,
            "action_viewpoint": target,
            "action_probability": probability,
            "event": d.event,
            **extra,
        }

    # -- greedy and progress inference (both kinds) --------------------------------------
    def walk(
        self,
        chunk: Sequence[InstructionEpisode],
        mode: str,
        max_backtracks: int,
        progress_margin: float,
        rollback_width: int = ROLLBACK_WIDTH,
    ) -> list[EpisodeResult]:
        """Drive the decoding core over the world: observe where each decision leads."""
        encoded, _ = self.encode(chunk)
        decoder = Decoder(self.model, self.cfg, mode, self.cache, max_backtracks, progress_margin, rollback_width)
        decoder.begin(encoded)
        starts = [(e.path[0], float(e.heading), 0.0) for e in chunk]
        walked = [[pose] for pose in starts]  # what the agent physically traversed
        accepted = [[pose] for pose in starts]  # the chain of accepted moves
        records: list[list[dict[str, Any]]] = [[] for _ in chunk]
        expanded: list[list[tuple[int, str]]] = [[] for _ in chunk]
        pending = list(enumerate(starts))
        while pending:
            seen = [self.view(chunk[i].scan, pose) for i, pose in pending]
            answers = decoder.step([i for i, _ in pending], [view for _, view in seen])
            arrived, pending = pending, []
            for (i, pose), decisions in zip(arrived, answers, strict=True):
                first = decisions[0]
                if first.evaluated:
                    expanded[i].append((first.depth, pose[0]))
                if first.depth > 0 and first.event != EVENT_BACKTRACK:
                    accepted[i].append(pose)
                for d in decisions:
                    if d.evaluation is not None:
                        ranked = mode in (PROGRESS, ROLLBACK) and d.action is not None
                        extra = {"action_rank": d.rank} if ranked else {}
                        records[i].append(self.record(chunk[i].instr_id, len(records[i]), d, **extra))
                    if d.event == EVENT_BACKTRACK:
                        back = self.headings_of(chunk[i].scan)(pose[0], d.target)
                        walked[i].append((d.target, back, 0.0))
                    elif d.event == EVENT_MOVE:
                        cand = self.observed[d.at.key][0][d.action - 1]
                        walked[i].append((cand.viewpoint, cand.heading, 0.0))
                        pending.append((i, walked[i][-1]))
        return [
            EpisodeResult(
                e.instr_id,
                e.scan,
                accepted[i],
                walked[i],
                records[i],
                expanded=expanded[i],
                backtracks=decoder.walks[i].backtracks,
                rollbacks=decoder.walks[i].rollbacks,
            )
            for i, e in enumerate(chunk)
        ]

    def device_inputs(self, chunk: Sequence[InstructionEpisode]) -> tuple[Encoded, list[int], tuple[Any, ...]]:
        """What :func:`device_greedy.walk_greedy` starts a chunk from: the encoded instructions, their
        token counts, and (tables, start nodes, start headings) on the model's device."""
        encoded, lengths = self.encode(chunk)
        nodes, headings = device_greedy.start_poses(self.device_world, chunk)
        return encoded, lengths, (self.device_world.tensors(), nodes, headings)

    def walk_on_device(self, chunk: Sequence[InstructionEpisode], until_all_stopped: bool) -> list[EpisodeResult]:
        """Greedy walks with the world on the model's device: :meth:`walk`'s results, read back once."""
        encoded, lengths, placed = self.device_inputs(chunk)
        walks = device_greedy.walk_greedy(self.model, encoded, *placed, self.cfg.max_steps, until_all_stopped)
        results = []
        for episode, walk in zip(
            chunk, device_greedy.decisions(walks.to_host(), self.device_world.tables, lengths), strict=True
        ):
            walked = [(episode.path[0], float(episode.heading), 0.0), *(pose for _, pose in walk if pose is not None)]
            records = [self.record(episode.instr_id, step, d) for step, (d, _) in enumerate(walk)]
            expanded = [(d.depth, d.at.viewpoint) for d, _ in walk]
            results.append(EpisodeResult(episode.instr_id, episode.scan, list(walked), walked, records, expanded))
        return results

    # -- beam search (selfmon_ros.agent.beam) ---------------------------------------------
    def beam(self, chunk: Sequence[InstructionEpisode], beam_size: int) -> list[EpisodeResult]:
        results = []
        for episode, found in zip(chunk, beam_search(self, chunk, beam_size), strict=True):
            score = round(found.score, RECORD_DECIMALS)
            records = [self.record(episode.instr_id, i, d, score=score) for i, d in enumerate(found.decisions)]
            results.append(
                EpisodeResult(
                    episode.instr_id,
                    episode.scan,
                    found.final,
                    found.walked,
                    records,
                    expanded=found.expanded,
                    score=found.score,
                )
            )
        return results
