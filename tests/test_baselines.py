"""Tests for graph_sim.baselines: the shortest-path oracle and the random-walk agent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures import CORRIDOR, DEADEND, STAR, instruction, make_records, make_world
from graph_sim import metrics
from graph_sim.baselines import (
    FORWARD_HALF_FOV,
    RANDOM_FORWARD_STEPS,
    oracle_path,
    oracle_submission,
    random_submission,
    random_walk,
)
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import VIEW_STEP
from graph_sim.world import Scan, World, heading_between, wrap_angle

TWO_PI = 2 * math.pi
HALF_PI = math.pi / 2

EPISODES = [
    instruction(CORRIDOR, ("a0", "a1", "a2", "a3", "a4"), heading=0.3, instr_id="1_0"),
    instruction(CORRIDOR, ("a5", "a4", "a3", "a2", "a1"), heading=2.0, instr_id="2_0"),
    instruction(STAR, ("n", "c", "s"), heading=5.0, instr_id="3_0"),
    instruction(STAR, ("e_far", "c", "up"), heading=0.0, instr_id="3_1"),
    instruction(DEADEND, ("b0", "b1"), heading=1.0, instr_id="4_0"),
    instruction(CORRIDOR, ("a3",), heading=1.5, instr_id="5_0"),  # start is the goal
]


class FixedHeading:
    """Stands in for a numpy Generator whose ``uniform`` always draws ``heading``."""

    def __init__(self, heading: float) -> None:
        self.heading = heading

    def uniform(self, low: float, high: float) -> float:
        assert (low, high) == (0.0, TWO_PI)
        return self.heading


@pytest.fixture(scope="module")
def world() -> World:
    return make_world()


def moves_of(trajectory) -> list[tuple[tuple, tuple]]:
    """Consecutive (before, after) steps where the viewpoint changed."""
    return [(a, b) for a, b in zip(trajectory, trajectory[1:], strict=False) if a[0] != b[0]]


def assert_headings_face_moves(scan: Scan, trajectory) -> None:
    for before, after in moves_of(trajectory):
        expected = heading_between(scan.position(before[0]), scan.position(after[0]))
        assert after[1] == pytest.approx(expected, abs=1e-9), (before, after)


# ---------------------------------------------------------------------------- oracle


def test_oracle_path_walks_the_reference_and_faces_each_move(world) -> None:
    trajectory = oracle_path(world, EPISODES[0])
    assert [step[0] for step in trajectory] == ["a0", "a1", "a2", "a3", "a4"]
    assert trajectory[0] == ("a0", 0.3, 0.0)
    np.testing.assert_allclose([step[1] for step in trajectory[1:]], [0.0, 0.0, HALF_PI, 0.0], atol=1e-12)
    assert all(step[2] == 0.0 for step in trajectory)


def test_oracle_submission_succeeds_on_every_episode(world) -> None:
    submission = oracle_submission(world, EPISODES)
    assert list(submission) == [e.instr_id for e in EPISODES]
    for episode in EPISODES:
        assert_headings_face_moves(world[episode.scan], submission[episode.instr_id])
        assert submission[episode.instr_id][0] == (episode.path[0], episode.heading, 0.0)
    results = metrics.evaluate_trajectories(
        {k: [step[0] for step in v] for k, v in submission.items()},
        {e.instr_id: e.path for e in EPISODES},
        world.distance_fn,
        {e.instr_id: e.scan for e in EPISODES},
    )
    summary = metrics.aggregate(list(results.values()))
    assert summary["success"] == 1.0 and summary["spl"] == pytest.approx(1.0)
    assert summary["nav_error"] == 0.0
    assert submission["5_0"] == [("a3", 1.5, 0.0)]


def test_oracle_takes_the_shortest_path_not_the_reference() -> None:
    # square p0 (0,0) - p1 (0,3) - p2 (3,3), plus a shortcut through p3 (1.5, 1.5)
    positions = {"p0": (0.0, 0.0, 0.0), "p1": (0.0, 3.0, 0.0), "p2": (3.0, 3.0, 0.0), "p3": (1.5, 1.5, 0.0)}
    edges = [("p0", "p1"), ("p1", "p2"), ("p0", "p3"), ("p3", "p2")]
    scan = Scan.from_records("square", make_records(positions, edges))
    square = World({"square": scan})
    episode = InstructionEpisode("1_0", 1, "square", ("p0", "p1", "p2"), 0.0, 6.0, "go")
    trajectory = oracle_path(square, episode)
    assert [step[0] for step in trajectory] == ["p0", "p3", "p2"]
    np.testing.assert_allclose([step[1] for step in trajectory[1:]], [math.pi / 4, math.pi / 4])


# ---------------------------------------------------------------------------- random walk


def test_random_walk_turns_right_until_the_neighbour_behind_is_ahead(world) -> None:
    episode = EPISODES[4]  # b0 whose only neighbour b1 is due south
    trajectory = random_walk(world, episode, FixedHeading(0.0))
    assert trajectory[0] == ("b0", 1.0, 0.0)  # the episode's own start pose
    assert trajectory[1] == ("b0", 0.0, 0.0)  # the random heading
    # From heading 0, b1 (heading pi) is within the 37.5 degree half field of view only
    # after five right turns (150 deg); from b1 facing pi, b0 (heading 0) after five more.
    expected_viewpoints = ["b0", "b0"] + (["b0"] * 5 + ["b1"] + ["b1"] * 5 + ["b0"]) * 2 + ["b0"] * 5 + ["b1"]
    assert [step[0] for step in trajectory] == expected_viewpoints
    assert len(moves_of(trajectory)) == RANDOM_FORWARD_STEPS
    for before, after in zip(trajectory[1:], trajectory[2:], strict=False):
        if before[0] == after[0]:  # a turn: +30 degrees, i.e. clockwise = to the right
            assert wrap_angle(after[1] - before[1]) == pytest.approx(VIEW_STEP)
    assert_headings_face_moves(world[DEADEND], trajectory)
    assert trajectory[7] == ("b1", pytest.approx(math.pi), 0.0)


def test_random_walk_with_nothing_navigable_turns_a_full_circle_and_stops(world) -> None:
    episode = instruction(DEADEND, ("b2",), heading=0.5)
    trajectory = random_walk(world, episode, FixedHeading(1.0))
    assert [step[0] for step in trajectory] == ["b2"] * 14  # start, random heading, 12 turns
    np.testing.assert_allclose(
        [step[1] for step in trajectory[1:]], np.mod(1.0 + VIEW_STEP * np.arange(13), TWO_PI), atol=1e-9
    )


def test_random_walk_moves_forward_to_the_most_central_candidate(world) -> None:
    # facing 100 degrees at the star hub: e and e_far (90 deg) are 10 degrees off-centre,
    # "down" too (also heading 90) but nothing else is within the field of view
    episode = instruction(STAR, ("c", "n"), heading=0.0)
    trajectory = random_walk(world, episode, FixedHeading(math.radians(100)), forward_steps=1)
    assert len(trajectory) == 3
    assert trajectory[2][0] in {"e", "e_far", "down"}
    assert trajectory[2][1] == pytest.approx(HALF_PI)


@pytest.mark.parametrize(("facing_deg", "expected"), [(5.0, "p"), (20.0, "q")])
def test_random_walk_prefers_the_candidate_nearest_the_view_centre(facing_deg: float, expected: str) -> None:
    # from h, p lies at heading 0 and q at atan2(1, 2) = 26.6 deg: both are ahead when
    # facing 5 or 20 deg, and the one closer to the centre of the view is taken
    positions = {"h": (0.0, 0.0, 0.0), "p": (0.0, 2.0, 0.0), "q": (1.0, 2.0, 0.0)}
    fan = World({"fan": Scan.from_records("fan", make_records(positions, [("h", "p"), ("h", "q")]))})
    episode = InstructionEpisode("1_0", 1, "fan", ("h", "p"), 0.0, 2.0, "go")
    trajectory = random_walk(fan, episode, FixedHeading(math.radians(facing_deg)), forward_steps=1)
    assert [step[0] for step in trajectory] == ["h", "h", expected]


def test_random_walk_ignores_candidates_outside_the_field_of_view(world) -> None:
    # facing 45 deg at the star hub, n (0) and e (90) are both 45 > 37.5 degrees off:
    # nothing is ahead, so the agent turns right to 75 deg, where e is 15 degrees off
    assert math.radians(45) > FORWARD_HALF_FOV > math.radians(15)
    episode = instruction(STAR, ("c", "n"), heading=0.0)
    trajectory = random_walk(world, episode, FixedHeading(math.radians(45)), forward_steps=1)
    assert [step[0] for step in trajectory[:3]] == ["c", "c", "c"]
    assert trajectory[2][1] == pytest.approx(math.radians(75))
    assert len(trajectory) == 4 and trajectory[3][0] in {"e", "e_far", "down"}
    assert trajectory[3][1] == pytest.approx(HALF_PI)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_random_submission_moves_five_times_between_neighbours(world, seed: int) -> None:
    submission = random_submission(world, EPISODES[:4], seed=seed)
    for episode in EPISODES[:4]:
        scan = world[episode.scan]
        trajectory = submission[episode.instr_id]
        assert trajectory[0] == (episode.path[0], episode.heading, 0.0)
        moves = moves_of(trajectory)
        # every viewpoint of these scans has a neighbour, so all five moves happen
        assert len(moves) == RANDOM_FORWARD_STEPS
        assert all(scan.is_neighbor(a[0], b[0]) for a, b in moves)
        assert all(0.0 <= step[1] < TWO_PI for step in trajectory[1:])
        assert_headings_face_moves(scan, trajectory)


def test_random_submission_is_deterministic_per_seed(world) -> None:
    first = random_submission(world, EPISODES, seed=3)
    assert random_submission(world, EPISODES, seed=3) == first
    other = random_submission(world, EPISODES, seed=4)
    assert other != first
    assert [t[1][1] for t in other.values()] != [t[1][1] for t in first.values()]


def test_random_walk_at_most_forward_steps_moves(world) -> None:
    rng = np.random.default_rng(11)
    for forward_steps in (0, 1, 3):
        trajectory = random_walk(world, EPISODES[2], rng, forward_steps=forward_steps)
        assert len(moves_of(trajectory)) == forward_steps
        assert len(trajectory) >= 2
