"""Reference agents that need no learning: random walk and shortest-path oracle.

They bound what a learned agent should reach: the random agent is Anderson et al.
(2018)'s R2R baseline — pick a random heading, then take five forward steps, turning
right when nothing navigable lies ahead — and the oracle walks the shortest path to the
goal (SR = 1 by construction; it checks the world and the metrics agree).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.panorama import VIEW_STEP, navigable
from graph_sim.world import World

RANDOM_FORWARD_STEPS = 5
FORWARD_HALF_FOV = np.radians(37.5)  # half the horizontal field of view of a 640x480, 60-degree-vfov camera


def random_walk(
    world: World, episode: InstructionEpisode, rng: np.random.Generator, forward_steps: int = RANDOM_FORWARD_STEPS
) -> list[TrajectoryStep]:
    """Anderson et al.'s random agent: random heading, then ``forward_steps`` forward moves."""
    scan = world[episode.scan]
    viewpoint, heading = episode.path[0], float(rng.uniform(0.0, 2 * np.pi))
    trajectory: list[TrajectoryStep] = [(viewpoint, float(episode.heading), 0.0), (viewpoint, heading, 0.0)]
    moves = turns = 0
    while moves < forward_steps and turns < 12:  # 12 right turns = a full circle with nothing ahead
        ahead = [c for c in navigable(scan, viewpoint, heading) if abs(c.rel_heading) <= FORWARD_HALF_FOV]
        if ahead:
            best = min(ahead, key=lambda c: abs(c.rel_heading))
            viewpoint, heading = best.viewpoint, best.heading
            moves, turns = moves + 1, 0
        else:
            heading = float((heading + VIEW_STEP) % (2 * np.pi))
            turns += 1
        trajectory.append((viewpoint, heading, 0.0))
    return trajectory


def oracle_path(world: World, episode: InstructionEpisode) -> list[TrajectoryStep]:
    """The shortest path from the start to the goal, facing along each move."""
    scan = world[episode.scan]
    path = scan.shortest_path(episode.path[0], episode.path[-1])
    steps: list[TrajectoryStep] = [(path[0], float(episode.heading), 0.0)]
    for here, there in zip(path, path[1:], strict=False):
        cand = next(c for c in navigable(scan, here, steps[-1][1]) if c.viewpoint == there)
        steps.append((there, cand.heading, 0.0))
    return steps


def random_submission(
    world: World, episodes: Iterable[InstructionEpisode], seed: int = 0
) -> dict[str, list[TrajectoryStep]]:
    rng = np.random.default_rng(seed)
    return {e.instr_id: random_walk(world, e, rng) for e in episodes}


def oracle_submission(world: World, episodes: Iterable[InstructionEpisode]) -> dict[str, list[TrajectoryStep]]:
    return {e.instr_id: oracle_path(world, e) for e in episodes}
