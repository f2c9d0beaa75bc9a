"""A batch of navigation episodes stepped together in the panoramic action space.

The environment is deliberately small and stateless between batches: ``reset`` starts
one episode per instruction, ``step`` applies one action per episode (index into that
episode's candidate list; 0 = STOP) and returns fresh observations. It knows the
reference path, so it also provides the supervision the paper trains with: the teacher
action (next hop on the shortest path to the goal from wherever the agent is, or STOP
at the goal) and the progress-monitor target.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import STOP, ActionSet, Candidate, candidate_features, navigable
from graph_sim.world import World

SUCCESS_RADIUS = 3.0  # metres; the R2R success threshold, also where progress saturates

FeatureSource = Callable[[str, str], np.ndarray]  # (scan, viewpoint) -> (36, D) float32


def progress_target(dist_to_goal: float, start_to_goal: float, radius: float = SUCCESS_RADIUS) -> float:
    """The paper's progress-monitor target: normalised distance progress towards the goal.

    ``1 - d_t / d_0``; exactly 1 within ``radius`` of the goal; negative when the agent is
    farther from the goal than where it started (the monitor must learn to say so).
    """
    if dist_to_goal < radius or start_to_goal <= 0.0:
        return 1.0
    return 1.0 - dist_to_goal / start_to_goal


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
        return 1 + len(self.candidates)

    @property
    def actions(self) -> ActionSet:
        """This step as the agent reads it (and as the sim publishes it)."""
        return ActionSet.from_candidates(self.candidates, self.features)


@dataclass
class _EpisodeState:
    episode: InstructionEpisode
    viewpoint: str
    heading: float
    elevation: float = 0.0
    steps: int = 0
    done: bool = False
    trajectory: list[tuple[str, float, float]] = field(default_factory=list)
    candidates: list[Candidate] | None = None  # of the current pose; None until observed

    def navigable(self, world: World) -> list[Candidate]:
        if self.candidates is None:
            self.candidates = navigable(world[self.episode.scan], self.viewpoint, self.heading, self.elevation)
        return self.candidates


class BatchEnv:
    """Steps a batch of episodes through a :class:`World` with panoramic actions."""

    def __init__(self, world: World, features: FeatureSource, max_steps: int = 20) -> None:
        self.world = world
        self.features = features
        self.max_steps = max_steps
        self._states: list[_EpisodeState] = []

    # -- episode control -------------------------------------------------------------
    def reset(self, episodes: Sequence[InstructionEpisode]) -> list[Observation]:
        """Place one agent at the start of each episode, facing the episode's heading."""
        states = []
        for ep in episodes:
            scan = self.world[ep.scan]
            for vp in (ep.path[0], ep.path[-1]):
                if not scan.has(vp):
                    raise KeyError(f"episode {ep.instr_id}: viewpoint {vp} is not in scan {ep.scan}")
            if not np.isfinite(scan.distance(ep.path[0], ep.path[-1])):
                raise ValueError(f"episode {ep.instr_id}: goal {ep.path[-1]} is unreachable from {ep.path[0]}")
            state = _EpisodeState(ep, ep.path[0], float(ep.heading))
            state.trajectory.append((state.viewpoint, state.heading, state.elevation))
            states.append(state)
        self._states = states
        return self.observe()

    def step(self, actions: Sequence[int]) -> list[Observation]:
        """Apply one action per episode; finished episodes ignore theirs.

        Action 0 stops; action k >= 1 moves to candidate k - 1 and turns to face it.
        Reaching ``max_steps`` moves ends an episode as if it had stopped.
        """
        if len(actions) != len(self._states):
            raise ValueError(f"got {len(actions)} actions for a batch of {len(self._states)} episodes")
        actions = [int(a) for a in actions]
        live = [(s, a) for s, a in zip(self._states, actions, strict=False) if not s.done]
        for state, action in live:  # validate the whole batch first: a bad action moves nobody
            self._check(state, action)
        for state, action in live:
            self._apply(state, action)
        return self.observe()

    def move_to(self, index: int, viewpoint: str) -> Observation:
        """Move episode ``index`` to a navigable ``viewpoint`` by id (what a ROS user sends)."""
        state = self._states[index]
        cands = state.navigable(self.world)
        action = next((k for k, c in enumerate(cands, start=1) if c.viewpoint == viewpoint), None)
        if action is None:
            raise ValueError(
                f"episode {state.episode.instr_id}: viewpoint {viewpoint} is not navigable from {state.viewpoint}"
            )
        if not state.done:
            self._apply(state, action)
        return self._observe(state)

    def stop(self, index: int) -> Observation:
        """End episode ``index`` where it stands."""
        state = self._states[index]
        state.done = True
        return self._observe(state)

    def _check(self, state: _EpisodeState, action: int) -> None:
        count = len(state.navigable(self.world))
        if not 0 <= action <= count:
            raise ValueError(
                f"episode {state.episode.instr_id}: action {action} out of range 0..{count} "
                f"at viewpoint {state.viewpoint}"
            )

    def _apply(self, state: _EpisodeState, action: int) -> None:
        self._check(state, action)
        cands = state.navigable(self.world)
        if action == STOP:
            state.done = True
            return
        chosen = cands[action - 1]
        state.viewpoint, state.heading, state.elevation = chosen.viewpoint, chosen.heading, 0.0
        state.candidates = None
        state.steps += 1
        state.trajectory.append((state.viewpoint, state.heading, state.elevation))
        if state.steps >= self.max_steps:
            state.done = True

    # -- views of the state ----------------------------------------------------------
    def observe(self) -> list[Observation]:
        return [self._observe(s) for s in self._states]

    def _observe(self, state: _EpisodeState) -> Observation:
        ep = state.episode
        scan = self.world[ep.scan]
        goal = ep.path[-1]
        cands = state.navigable(self.world)
        feats = candidate_features(np.asarray(self.features(ep.scan, state.viewpoint)), cands)
        if state.viewpoint == goal:
            teacher = STOP
        else:
            hop = scan.next_step(state.viewpoint, goal)
            teacher = next(k for k, c in enumerate(cands, start=1) if c.viewpoint == hop)
        dist = scan.distance(state.viewpoint, goal)
        return Observation(
            instr_id=ep.instr_id,
            instruction=ep.instruction,
            scan=ep.scan,
            viewpoint=state.viewpoint,
            heading=state.heading,
            elevation=state.elevation,
            step=state.steps,
            candidates=cands,
            features=feats,
            teacher_action=teacher,
            progress=progress_target(dist, scan.distance(ep.path[0], goal)),
            distance_to_goal=dist,
            done=state.done,
        )

    @property
    def done(self) -> bool:
        return all(s.done for s in self._states)

    def trajectories(self) -> dict[str, list[tuple[str, float, float]]]:
        """Leaderboard-style trajectories so far, keyed by instruction id."""
        return {s.episode.instr_id: list(s.trajectory) for s in self._states}
