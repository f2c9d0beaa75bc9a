"""A batch of navigation episodes stepped together in the panoramic action space.

The environment is deliberately small and stateless between batches: ``reset`` starts
one episode per instruction, ``step`` applies one action per episode (index into that
episode's candidate list; 0 = STOP) and returns fresh observations. It knows the
reference path, so it also provides the supervision the paper trains with: the teacher
action (next hop on the shortest path to the goal from wherever the agent is, or STOP
at the goal) and the progress-monitor target.

The batch is stepped with numpy, not one episode at a time, over the scans' candidate
tables (:mod:`graph_sim.candidate_tables`): each episode keeps its goal's column of the
scan's shortest-path tables, and an observation of the whole batch is a handful of gathers.
What it hands out is value for value what :func:`~graph_sim.panorama.navigable` and
:func:`~graph_sim.panorama.candidate_features` give pose by pose (``tests/test_env.py``
keeps that per-episode implementation as the reference); an observation's
``candidates`` list is only built when read (training reads the features and targets).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_sim.candidate_tables import (
    PendingCandidates,
    StepView,
    Tables,
    batch_features,
    feature_matrix,
    orientation_code,
)
from graph_sim.formats import InstructionEpisode
from graph_sim.metrics import DEFAULT_SUCCESS_RADIUS_M
from graph_sim.panorama import N_VIEWS, STOP, ActionSet, Candidate
from graph_sim.world import UNREACHABLE, Scan, World, wrap_angle

SUCCESS_RADIUS = DEFAULT_SUCCESS_RADIUS_M  # metres; also where the progress target saturates

FeatureSource = Callable[[str, str], np.ndarray]  # (scan, viewpoint) -> (36, D) float32

_INT64_LIMIT = 2**62  # actions beyond it are out of range for any candidate count; clipped for numpy


def progress_target(dist_to_goal: float, start_to_goal: float, radius: float = SUCCESS_RADIUS) -> float:
    """The paper's progress-monitor target: normalised distance progress towards the goal.

    ``1 - d_t / d_0``; exactly 1 within ``radius`` of the goal (the paper's 3 m, where an
    episode counts as a success; 0 makes it rise all the way to the goal); negative when the
    agent is farther from the goal than where it started (the monitor must learn to say so).
    """
    if dist_to_goal < radius or start_to_goal <= 0.0:
        return 1.0
    return 1.0 - dist_to_goal / start_to_goal


def start_to_goal(scan: Scan, episode: InstructionEpisode) -> float:
    """The episode's start-to-goal distance; raises, naming the episode, if an end is not in ``scan`` or unreachable."""
    for vp in (episode.path[0], episode.path[-1]):
        if not scan.has(vp):
            raise KeyError(f"episode {episode.instr_id}: viewpoint {vp} is not in scan {episode.scan}")
    distance = scan.distance(episode.path[0], episode.path[-1])
    if not math.isfinite(distance):
        raise ValueError(f"episode {episode.instr_id}: goal {episode.path[-1]} is unreachable from {episode.path[0]}")
    return distance


@dataclass(frozen=True)
class Goals:
    """A batch's starts and each episode's goal column of its scan's shortest-path tables, in global node ids."""

    nodes: np.ndarray  # (B,) int64 start node
    headings: np.ndarray  # (B,) float64 start heading
    start_distances: np.ndarray  # (B,) metres from start to goal
    column_base: np.ndarray  # (B,) episode b's entry for node g is row column_base[b] + g of the columns below
    next_hop: np.ndarray  # next node towards the goal (UNREACHABLE where there is no way)
    goal_distance: np.ndarray  # metres to the goal

    @classmethod
    def of(cls, world: World, episodes: Sequence[InstructionEpisode], offset_of: Callable[[str, Scan], int]) -> Goals:
        """The goals of ``episodes``; ``offset_of(name, scan)`` is a scan's first global node id.

        Errors name the episode (:func:`start_to_goal`).
        """
        nodes, headings, starts, next_hops, goal_distances, offsets = [], [], [], [], [], []
        for ep in episodes:
            scan = world[ep.scan]
            starts.append(start_to_goal(scan, ep))
            offset = offset_of(ep.scan, scan)
            goal = scan.index[ep.path[-1]]
            next_hops.append(scan.next_hop[:, goal])
            goal_distances.append(scan.distances[:, goal])
            offsets.append(offset)
            nodes.append(offset + scan.index[ep.path[0]])
            headings.append(float(ep.heading))
        lengths = np.fromiter((len(c) for c in next_hops), dtype=np.int64, count=len(next_hops))
        offsets_array = np.asarray(offsets, dtype=np.int64)
        hops = np.concatenate(next_hops).astype(np.int64) if next_hops else np.zeros(0, dtype=np.int64)
        return cls(
            nodes=np.array(nodes, dtype=np.int64),
            headings=np.array(headings, dtype=np.float64),
            start_distances=np.array(starts, dtype=np.float64),
            column_base=np.cumsum(lengths) - lengths - offsets_array,
            next_hop=np.where(hops == UNREACHABLE, UNREACHABLE, hops + np.repeat(offsets_array, lengths)),
            goal_distance=np.concatenate(goal_distances) if goal_distances else np.zeros(0),
        )


@dataclass
class Observation:
    """What the agent sees at one step of one episode, plus the supervision for it."""

    instr_id: str
    instruction: str
    scan: str
    viewpoint: str
    heading: float
    elevation: float
    step: int
    candidates: list[Candidate]  # candidate k + 1 <-> action k + 1; action 0 is STOP
    features: np.ndarray  # (1 + K, D + 128): STOP row, then one row per candidate
    teacher_action: int
    progress: float  # progress-monitor target at this viewpoint
    distance_to_goal: float
    done: bool

    @property
    def action_count(self) -> int:
        pending = self.__dict__.get("_candidates")
        if isinstance(pending, PendingCandidates):
            return 1 + pending.count
        return 1 + len(self.candidates)

    @property
    def actions(self) -> ActionSet:
        """This step as the agent reads it (and as the sim publishes it)."""
        return ActionSet.from_candidates(self.candidates, self.features)


def _get_candidates(self: Observation) -> list[Candidate]:
    value = self.__dict__["_candidates"]
    if isinstance(value, PendingCandidates):
        value = self.__dict__["_candidates"] = value.build()
    return value


def _set_candidates(self: Observation, value: Any) -> None:
    self.__dict__["_candidates"] = value


# ``candidates`` stays a dataclass field (constructor, repr, eq, replace, fields all see it);
# BatchEnv passes a PendingCandidates, which becomes the list of Candidate on first read.
Observation.candidates = property(  # type: ignore[assignment]
    _get_candidates, _set_candidates, doc="Navigable candidates (candidate k + 1 <-> action k + 1)."
)


# --------------------------------------------------------------------------- the environment


class BatchEnv:
    """Steps a batch of episodes through a :class:`World` with panoramic actions."""

    def __init__(
        self, world: World, features: FeatureSource, max_steps: int = 20, progress_radius: float = SUCCESS_RADIUS
    ) -> None:
        self.world = world
        self.features = features
        self.max_steps = max_steps
        self.progress_radius = progress_radius  # the progress target is 1 within it (see progress_target)
        self._tables = Tables.empty()
        self._registered: dict[int, tuple[Scan, int]] = {}  # id(scan) -> (scan, first global node id)
        self._set_batch([], Goals.of(world, [], lambda name, scan: 0))

    def _set_batch(self, episodes: list[InstructionEpisode], goals: Goals) -> None:
        count = len(episodes)
        self._episodes = episodes
        self._ids = [ep.instr_id for ep in episodes]
        self._instructions = [ep.instruction for ep in episodes]
        self._scans = [ep.scan for ep in episodes]
        self._node = goals.nodes  # global node id of each agent
        self._heading = goals.headings
        self._elevation = np.zeros(count, dtype=np.float64)
        self._steps = np.zeros(count, dtype=np.int64)
        self._done = np.zeros(count, dtype=bool)
        self._start_distance = goals.start_distances
        self._column_base, self._next_hop, self._goal_distance = goals.column_base, goals.next_hop, goals.goal_distance
        self._trajectories: list[list[tuple[str, float, float]]] = [
            [(self._tables.node_names[n], h, 0.0)]
            for n, h in zip(goals.nodes.tolist(), goals.headings.tolist(), strict=True)
        ]
        self._moves: list[tuple[list[int], list[int], list[float]]] = []  # not yet in _trajectories

    def _offset(self, scan: Scan, pending: list[Scan]) -> int:
        """First global node id of ``scan``, queueing it for registration if new."""
        known = self._registered.get(id(scan))
        if known is None:
            known = (scan, len(self._tables.node_names) + sum(len(s) for s in pending))
            self._registered[id(scan)] = known
            pending.append(scan)
        return known[1]

    # -- episode control -------------------------------------------------------------
    def reset(self, episodes: Sequence[InstructionEpisode]) -> list[Observation]:
        """Place one agent at the start of each episode, facing the episode's heading."""
        pending: list[Scan] = []
        try:
            goals = Goals.of(self.world, episodes, lambda name, scan: self._offset(scan, pending))
        finally:  # scans queued by a rejected batch are registered all the same
            if pending:
                self._tables = self._tables.extended(pending)
        self._set_batch(list(episodes), goals)
        return self.observe()

    def step(self, actions: Sequence[int]) -> list[Observation]:
        """Apply one action per episode; finished episodes ignore theirs.

        Action 0 stops; action k >= 1 moves to candidate k - 1 and turns to face it.
        Reaching ``max_steps`` moves ends an episode as if it had stopped.
        """
        if len(actions) != len(self._episodes):
            raise ValueError(f"got {len(actions)} actions for a batch of {len(self._episodes)} episodes")
        given = [int(a) for a in actions]
        if len(given) == 1:  # a batch of one: plain Python
            return [self._step_one(0, given[0])]
        try:
            chosen = np.array(given, dtype=np.int64)
        except OverflowError:
            chosen = np.array([min(max(a, -1), _INT64_LIMIT) for a in given], dtype=np.int64)
        live = ~self._done
        first = self._tables.indptr[self._node]
        counts = self._tables.indptr[self._node + 1] - first
        bad = live & ((chosen < 0) | (chosen > counts))
        if bad.any():  # validate the whole batch first: a bad action moves nobody
            b = int(np.argmax(bad))
            raise ValueError(
                f"episode {self._ids[b]}: action {given[b]} out of range 0..{int(counts[b])} "
                f"at viewpoint {self._tables.node_names[self._node[b]]}"
            )
        self._done |= live & (chosen == STOP)
        moving = np.flatnonzero(live & (chosen > STOP))
        self._move(moving, first[moving] + chosen[moving] - 1)
        return self.observe()

    def _step_one(self, b: int, action: int) -> Observation:
        if not self._done[b]:
            node = int(self._node[b])
            first, last = self._tables.indptr[node : node + 2].tolist()
            if not 0 <= action <= last - first:
                raise ValueError(
                    f"episode {self._ids[b]}: action {action} out of range 0..{last - first} "
                    f"at viewpoint {self._tables.node_names[node]}"
                )
            if action == STOP:
                self._done[b] = True
            else:
                self._move_one(b, first + action - 1)
        return self._observe_one(b)

    def move_to(self, index: int, viewpoint: str) -> Observation:
        """Move episode ``index`` to a navigable ``viewpoint`` by id (what a ROS user sends)."""
        b = self._row(index)
        episode = self._episodes[b]
        node = int(self._node[b])
        first, last = self._tables.indptr[node : node + 2].tolist()
        names = self._tables.names[first:last]
        if viewpoint not in names:
            raise ValueError(
                f"episode {episode.instr_id}: viewpoint {viewpoint} is not navigable from "
                f"{self._tables.node_names[node]}"
            )
        if not self._done[b]:
            self._move_one(b, first + names.index(viewpoint))
        return self._observe_one(b)

    def stop(self, index: int) -> Observation:
        """End episode ``index`` where it stands."""
        b = self._row(index)
        self._done[b] = True
        return self._observe_one(b)

    def _row(self, index: int) -> int:
        """Batch row of episode ``index`` (negative counts from the end; IndexError as for a list)."""
        try:
            return range(len(self._episodes))[index]
        except IndexError:
            raise IndexError("list index out of range") from None

    def _move(self, rows: np.ndarray, candidate_rows: np.ndarray) -> None:
        """Agents ``rows`` walk to global candidates ``candidate_rows`` and face the way they went."""
        if not len(rows):
            return
        t = self._tables
        self._node[rows] = t.neighbours[candidate_rows]
        self._heading[rows] = t.headings[candidate_rows]
        self._elevation[rows] = 0.0
        self._steps[rows] += 1
        self._done[rows] |= self._steps[rows] >= self.max_steps
        self._moves.append((rows.tolist(), self._node[rows].tolist(), self._heading[rows].tolist()))

    def _move_one(self, b: int, candidate_row: int) -> None:
        """:meth:`_move` for one agent."""
        t = self._tables
        node, heading = int(t.neighbours[candidate_row]), float(t.headings[candidate_row])
        self._node[b], self._heading[b], self._elevation[b] = node, heading, 0.0
        steps = int(self._steps[b]) + 1
        self._steps[b] = steps
        if steps >= self.max_steps:
            self._done[b] = True
        self._moves.append(([b], [node], [heading]))

    # -- views of the state ----------------------------------------------------------
    def observe(self) -> list[Observation]:
        """Every agent's observation, computed together."""
        count = len(self._episodes)
        if count == 1:  # a batch of one: no batch bookkeeping
            return [self._observe_one(0)]
        if not count:
            return []
        t = self._tables
        nodes, heading, elevation = self._node, self._heading, self._elevation

        # Candidate rows of the batch: observation b's are flat[starts[b]:ends[b]].
        first = t.indptr[nodes]
        counts = t.indptr[nodes + 1] - first
        ends = np.cumsum(counts)
        starts = ends - counts
        total = int(ends[-1])
        owner = np.repeat(np.arange(count), counts)
        flat = np.arange(total) + (first - starts)[owner]
        rel_heading = np.asarray(wrap_angle(t.headings[flat] - heading[owner]))
        rel_elevation = t.elevations[flat] - elevation[owner]

        # Teacher: the candidate that is the next hop towards the goal (none at the goal: STOP).
        hops = self._next_hop[self._column_base + nodes]
        if (hops == UNREACHABLE).any():
            b = int(np.argmax(hops == UNREACHABLE))
            episode = self._episodes[b]
            raise ValueError(
                f"scan {episode.scan!r}: {episode.path[-1]!r} is unreachable from {t.node_names[nodes[b]]!r}"
            )
        hits = np.flatnonzero(t.neighbours[flat] == hops[owner])
        teacher = np.zeros(count, dtype=np.int64)
        teacher[owner[hits]] = hits - starts[owner[hits]] + 1

        distance = self._goal_distance[self._column_base + nodes]
        arrived = (distance < self.progress_radius) | (self._start_distance <= 0.0)
        progress = 1.0 - distance / np.where(arrived, 1.0, self._start_distance)
        progress[arrived] = 1.0

        viewpoints = [t.node_names[n] for n in nodes.tolist()]
        starts_list, ends_list = starts.tolist(), ends.tolist()
        orientation = orientation_code(rel_heading, rel_elevation)
        rows_of = np.arange(total) + owner + 1  # candidate rows of the feature buffer
        panoramas = [self._panorama(scan, viewpoint) for scan, viewpoint in zip(self._scans, viewpoints, strict=True)]
        features = batch_features(panoramas, t.views[flat], orientation, rows_of, starts_list, ends_list)
        view = StepView(t, flat, rel_heading, rel_elevation, starts_list, ends_list)
        return [
            Observation(iid, text, scan, vp, h, e, n, PendingCandidates(view, b), f, a, p, d, end)
            for b, iid, text, scan, vp, h, e, n, f, a, p, d, end in zip(
                range(count),
                self._ids,
                self._instructions,
                self._scans,
                viewpoints,
                heading.tolist(),
                elevation.tolist(),
                self._steps.tolist(),
                features,
                teacher.tolist(),
                progress.tolist(),
                distance.tolist(),
                self._done.tolist(),
                strict=True,
            )
        ]

    def _observe_one(self, b: int) -> Observation:
        """The observation of agent ``b`` alone: what :meth:`observe` computes for a batch, value for value."""
        t = self._tables
        node = int(self._node[b])
        first, last = t.indptr[node : node + 2].tolist()
        heading, elevation = float(self._heading[b]), float(self._elevation[b])
        rel_heading = np.asarray(wrap_angle(t.headings[first:last] - heading))
        rel_elevation = t.elevations[first:last] - elevation
        column = int(self._column_base[b]) + node
        hop = int(self._next_hop[column])
        if hop == UNREACHABLE:
            episode = self._episodes[b]
            raise ValueError(f"scan {episode.scan!r}: {episode.path[-1]!r} is unreachable from {t.node_names[node]!r}")
        neighbours = t.neighbours[first:last].tolist()
        distance = float(self._goal_distance[column])
        scan, viewpoint = self._scans[b], t.node_names[node]
        features = feature_matrix(
            self._panorama(scan, viewpoint), t.views[first:last], orientation_code(rel_heading, rel_elevation)
        )
        view = StepView(t, np.arange(first, last), rel_heading, rel_elevation, [0], [last - first])
        return Observation(
            self._ids[b],
            self._instructions[b],
            scan,
            viewpoint,
            heading,
            elevation,
            int(self._steps[b]),
            PendingCandidates(view, 0),
            features,
            neighbours.index(hop) + 1 if hop in neighbours else STOP,
            progress_target(distance, float(self._start_distance[b]), self.progress_radius),
            distance,
            bool(self._done[b]),
        )

    def _panorama(self, scan: str, viewpoint: str) -> np.ndarray:
        """The (36, D) view features of a viewpoint, checked."""
        panorama = np.asarray(self.features(scan, viewpoint))
        if panorama.ndim != 2 or panorama.shape[0] != N_VIEWS:
            raise ValueError(f"view features must have shape (36, D), got {panorama.shape}")
        return panorama

    @property
    def done(self) -> bool:
        return bool(self._done.all())

    def trajectories(self) -> dict[str, list[tuple[str, float, float]]]:
        """Leaderboard-style trajectories so far, keyed by instruction id."""
        names = self._tables.node_names
        for rows, nodes, headings in self._moves:
            for b, node, heading in zip(rows, nodes, headings, strict=True):
                self._trajectories[b].append((names[node], heading, 0.0))
        self._moves.clear()
        return {instr_id: list(steps) for instr_id, steps in zip(self._ids, self._trajectories, strict=True)}
