"""graph_sim.env.BatchEnv as it was before it was vectorised: every observation built episode by episode.

Kept as the one reference implementation: bench_env measures the vectorised environment
against it, and tests/test_env.py checks every observation against it, value for value.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from graph_sim.env import SUCCESS_RADIUS, Observation, progress_target
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import STOP, Candidate, candidate_features, navigable
from graph_sim.world import World


@dataclass
class _LegacyState:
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


class LegacyBatchEnv:
    """graph_sim.env.BatchEnv before it was vectorised: every observation built episode by episode."""

    def __init__(
        self,
        world: World,
        features: Callable[[str, str], np.ndarray],
        max_steps: int = 20,
        progress_radius: float = SUCCESS_RADIUS,
    ) -> None:
        self.world = world
        self.features = features
        self.max_steps = max_steps
        self.progress_radius = progress_radius  # added with BatchEnv's, so training can build either
        self._states: list[_LegacyState] = []

    def reset(self, episodes: Sequence[InstructionEpisode]) -> list[Observation]:
        states = []
        for ep in episodes:
            scan = self.world[ep.scan]
            for vp in (ep.path[0], ep.path[-1]):
                if not scan.has(vp):
                    raise KeyError(f"episode {ep.instr_id}: viewpoint {vp} is not in scan {ep.scan}")
            if not np.isfinite(scan.distance(ep.path[0], ep.path[-1])):
                raise ValueError(f"episode {ep.instr_id}: goal {ep.path[-1]} is unreachable from {ep.path[0]}")
            state = _LegacyState(ep, ep.path[0], float(ep.heading))
            state.trajectory.append((state.viewpoint, state.heading, state.elevation))
            states.append(state)
        self._states = states
        return self.observe()

    def step(self, actions: Sequence[int]) -> list[Observation]:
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
        state = self._states[index]
        state.done = True
        return self._observe(state)

    def _check(self, state: _LegacyState, action: int) -> None:
        count = len(state.navigable(self.world))
        if not 0 <= action <= count:
            raise ValueError(
                f"episode {state.episode.instr_id}: action {action} out of range 0..{count} "
                f"at viewpoint {state.viewpoint}"
            )

    def _apply(self, state: _LegacyState, action: int) -> None:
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

    def observe(self) -> list[Observation]:
        return [self._observe(s) for s in self._states]

    def _observe(self, state: _LegacyState) -> Observation:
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
            progress=progress_target(dist, scan.distance(ep.path[0], goal), self.progress_radius),
            distance_to_goal=dist,
            done=state.done,
        )

    @property
    def done(self) -> bool:
        return all(s.done for s in self._states)

    def trajectories(self) -> dict[str, list[tuple[str, float, float]]]:
        return {s.episode.instr_id: list(s.trajectory) for s in self._states}


# --------------------------------------------------------------------------- rollouts
