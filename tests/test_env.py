"""Tests for graph_sim.env: the batched panoramic-action environment on hand-made scans."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fixtures import CORRIDOR, DEADEND, FEATURE_DIM, STAR, feature_source, instruction, make_world, panorama
from graph_sim import metrics
from graph_sim.env import SUCCESS_RADIUS, BatchEnv, Observation, progress_target
from graph_sim.panorama import STOP

HALF_PI = math.pi / 2

# corridor: a0 -2- a1 -2- a2 -3- a3 -4- a4 -2.5- a5 (see tests/fixtures.py)
FORWARD_PATH = ("a0", "a1", "a2", "a3", "a4")  # 11 m, every hop the first candidate
BACKWARD_PATH = ("a2", "a1", "a0")  # 4 m, every hop the second candidate
FAR_GOAL_PATH = ("a2", "a3", "a4", "a5")  # 9.5 m; a4 is 2.5 m from the goal


@pytest.fixture(scope="module")
def world():
    return make_world()


@pytest.fixture
def env(world) -> BatchEnv:
    return BatchEnv(world, feature_source)


def run_teacher(env: BatchEnv, observations: list[Observation], limit: int = 50) -> list[Observation]:
    """Step every episode with its teacher action until all are done."""
    for _ in range(limit):
        if env.done:
            return observations
        observations = env.step([o.teacher_action for o in observations])
    raise AssertionError("teacher did not finish")


# ---------------------------------------------------------------------------- progress


@pytest.mark.parametrize(
    ("distance", "start", "expected"),
    [
        (0.0, 10.0, 1.0),
        (2.99, 10.0, 1.0),  # within the success radius counts as arrived
        (3.0, 10.0, 0.7),  # the radius itself does not (strict, like SR)
        (5.0, 10.0, 0.5),
        (10.0, 10.0, 0.0),
        (15.0, 10.0, -0.5),  # farther than the start: negative
        (0.0, 0.0, 1.0),  # start is the goal
    ],
)
def test_progress_target_values(distance: float, start: float, expected: float) -> None:
    assert progress_target(distance, start) == pytest.approx(expected)


def test_progress_target_radius_parameter() -> None:
    assert SUCCESS_RADIUS == 3.0
    assert progress_target(2.0, 8.0, radius=1.0) == pytest.approx(0.75)
    assert progress_target(0.5, 8.0, radius=1.0) == 1.0


# ---------------------------------------------------------------------------- reset


def test_reset_places_agents_at_start_with_heading(env) -> None:
    episodes = [
        instruction(CORRIDOR, FORWARD_PATH, heading=0.3, instr_id="1_0"),
        instruction(CORRIDOR, BACKWARD_PATH, heading=4.0, instr_id="2_0"),
    ]
    first, second = env.reset(episodes)
    assert (first.instr_id, first.viewpoint, first.heading, first.elevation, first.step) == ("1_0", "a0", 0.3, 0.0, 0)
    assert (second.viewpoint, second.heading) == ("a2", 4.0)
    assert first.scan == CORRIDOR and first.instruction == "walk ahead"
    assert not first.done and not env.done
    assert first.distance_to_goal == pytest.approx(11.0)
    assert first.progress == pytest.approx(0.0)
    assert env.trajectories() == {"1_0": [("a0", 0.3, 0.0)], "2_0": [("a2", 4.0, 0.0)]}


def test_reset_unknown_viewpoint_names_episode(env) -> None:
    bad = instruction(CORRIDOR, FORWARD_PATH, instr_id="7_2")
    bad = dataclasses.replace(bad, path=("a0", "nowhere"))
    with pytest.raises(KeyError, match="7_2.*nowhere"):
        env.reset([bad])


def test_reset_excluded_viewpoint_is_rejected(env) -> None:
    bad = instruction(CORRIDOR, FORWARD_PATH, instr_id="8_0")
    bad = dataclasses.replace(bad, path=("ax", "a0"))
    with pytest.raises(KeyError, match="8_0"):
        env.reset([bad])


def test_observation_candidates_and_features(env) -> None:
    (obs,) = env.reset([instruction(CORRIDOR, BACKWARD_PATH, heading=0.0)])
    # at a2 facing +y: a3 lies east (view 15, +90 deg), a1 south (view 18, behind)
    assert [c.viewpoint for c in obs.candidates] == ["a3", "a1"]
    assert obs.action_count == 3
    assert obs.candidates[0].rel_heading == pytest.approx(HALF_PI)
    assert obs.candidates[1].rel_heading == pytest.approx(math.pi)
    assert obs.features.shape == (3, FEATURE_DIM + 128)
    np.testing.assert_array_equal(obs.features[0], 0.0)
    np.testing.assert_array_equal(obs.features[1:, :FEATURE_DIM], panorama(CORRIDOR, "a2")[[15, 18]])


# ---------------------------------------------------------------------------- teacher


def test_teacher_follows_shortest_path_and_reaches_goal(env) -> None:
    episode = instruction(CORRIDOR, FORWARD_PATH, heading=0.3, instr_id="1_0")
    observations = env.reset([episode])
    visited = [observations[0].viewpoint]
    for expected_next in FORWARD_PATH[1:]:
        obs = observations[0]
        assert obs.teacher_action != STOP
        assert obs.candidates[obs.teacher_action - 1].viewpoint == expected_next
        observations = env.step([obs.teacher_action])
        visited.append(observations[0].viewpoint)
    final = observations[0]
    assert visited == list(FORWARD_PATH)
    assert final.step == len(FORWARD_PATH) - 1
    assert final.teacher_action == STOP and final.distance_to_goal == 0.0 and final.progress == 1.0
    assert not final.done
    (stopped,) = env.step([STOP])
    assert stopped.done and env.done and stopped.viewpoint == "a4"

    trajectory = [step[0] for step in env.trajectories()["1_0"]]
    result = metrics.episode_metrics(trajectory, FORWARD_PATH, env.world.distance_fn(CORRIDOR))
    assert result.success and result.nav_error == 0.0 and result.spl == pytest.approx(1.0)
    assert result.steps == len(FORWARD_PATH) - 1


def test_teacher_action_is_not_always_the_first_candidate(env) -> None:
    observations = env.reset([instruction(CORRIDOR, BACKWARD_PATH, heading=0.0)])
    actions = []
    while not env.done:
        actions.append(observations[0].teacher_action)
        observations = env.step(actions[-1:])
    assert actions == [2, 2, STOP]
    assert [step[0] for step in env.trajectories()["0_0"]] == list(BACKWARD_PATH)


def test_teacher_returns_after_a_wrong_move_and_progress_goes_negative(env) -> None:
    (obs,) = env.reset([instruction(CORRIDOR, FAR_GOAL_PATH, heading=0.0)])
    start_distance = 9.5
    assert obs.distance_to_goal == pytest.approx(start_distance)
    assert [c.viewpoint for c in obs.candidates] == ["a3", "a1"] and obs.teacher_action == 1

    (obs,) = env.step([2])  # away from the goal, to a1
    assert obs.viewpoint == "a1" and obs.distance_to_goal == pytest.approx(11.5)
    assert obs.progress == pytest.approx(1 - 11.5 / start_distance) and obs.progress < 0
    assert obs.candidates[obs.teacher_action - 1].viewpoint == "a2"  # back where it came from

    (obs,) = env.step([obs.teacher_action])
    assert obs.viewpoint == "a2" and obs.progress == pytest.approx(0.0)
    (obs,) = env.step([obs.teacher_action])
    assert obs.viewpoint == "a3" and obs.progress == pytest.approx(1 - 6.5 / start_distance)
    (obs,) = env.step([obs.teacher_action])
    # a4 is 2.5 m from the goal: progress saturates, but the teacher still walks on
    assert obs.viewpoint == "a4" and obs.progress == 1.0
    assert obs.teacher_action != STOP and obs.candidates[obs.teacher_action - 1].viewpoint == "a5"
    (obs,) = env.step([obs.teacher_action])
    assert obs.viewpoint == "a5" and obs.teacher_action == STOP and obs.step == 5  # moves, the wrong one too


def test_move_faces_the_direction_of_travel(env) -> None:
    env.reset([instruction(CORRIDOR, FAR_GOAL_PATH, heading=1.0)])
    (obs,) = env.step([1])  # a2 -> a3 is due east
    assert obs.heading == pytest.approx(HALF_PI) and obs.elevation == 0.0
    # facing east at a3: a4 (north) is to the left, a2 (west) behind
    by_name = {c.viewpoint: c.rel_heading for c in obs.candidates}
    assert by_name["a4"] == pytest.approx(-HALF_PI) and by_name["a2"] == pytest.approx(math.pi)
    assert env.trajectories()["0_0"] == [("a2", 1.0, 0.0), ("a3", pytest.approx(HALF_PI), 0.0)]


def test_start_at_goal_teacher_stops() -> None:
    env = BatchEnv(make_world([CORRIDOR]), feature_source)
    (obs,) = env.reset([instruction(CORRIDOR, ("a3",), heading=0.0)])
    assert obs.teacher_action == STOP and obs.progress == 1.0 and obs.distance_to_goal == 0.0


# ---------------------------------------------------------------------------- episode end


def test_max_steps_ends_episode(world) -> None:
    env = BatchEnv(world, feature_source, max_steps=2)
    observations = env.reset([instruction(CORRIDOR, FORWARD_PATH)])
    observations = env.step([observations[0].teacher_action])
    assert not observations[0].done
    observations = env.step([observations[0].teacher_action])
    assert observations[0].done and env.done and observations[0].step == 2
    assert observations[0].viewpoint == "a2"
    # further actions are ignored
    observations = env.step([1])
    assert observations[0].viewpoint == "a2" and observations[0].step == 2
    assert len(env.trajectories()["0_0"]) == 3


def test_finished_episodes_ignore_actions_even_invalid_ones(env) -> None:
    env.reset(
        [instruction(CORRIDOR, FORWARD_PATH, instr_id="1_0"), instruction(CORRIDOR, BACKWARD_PATH, instr_id="2_0")]
    )
    first, second = env.step([STOP, 2])
    assert first.done and not second.done and second.viewpoint == "a1"
    first, second = env.step([99, 1])  # 99 would be out of range if it were applied
    assert first.done and first.viewpoint == "a0" and first.step == 0
    assert second.viewpoint == "a2"
    assert env.trajectories()["1_0"] == [("a0", 0.0, 0.0)]


@pytest.mark.parametrize("action", [2, 5, -1])
def test_invalid_action_names_episode(env, action: int) -> None:
    env.reset([instruction(CORRIDOR, FORWARD_PATH, instr_id="42_1")])  # a0 has one neighbour
    with pytest.raises(ValueError, match=r"42_1.*out of range 0\.\.1.*a0"):
        env.step([action])


def test_wrong_number_of_actions(env) -> None:
    env.reset([instruction(CORRIDOR, FORWARD_PATH)])
    with pytest.raises(ValueError, match="2 actions for a batch of 1"):
        env.step([1, 1])


def test_invalid_action_leaves_the_whole_batch_unchanged(env) -> None:
    env.reset(
        [instruction(CORRIDOR, FORWARD_PATH, instr_id="1_0"), instruction(CORRIDOR, BACKWARD_PATH, instr_id="2_0")]
    )
    with pytest.raises(ValueError, match="2_0"):
        env.step([1, 9])
    assert [o.viewpoint for o in env.observe()] == ["a0", "a2"]


def test_stop_ends_episode_where_it_stands(env) -> None:
    env.reset(
        [instruction(CORRIDOR, FORWARD_PATH, instr_id="1_0"), instruction(CORRIDOR, BACKWARD_PATH, instr_id="2_0")]
    )
    env.step([1, 2])  # a0 -> a1; a2 -> a1
    obs = env.stop(0)
    assert obs.done and obs.viewpoint == "a1" and obs.instr_id == "1_0"
    assert not env.done
    first, second = env.step([1, 1])
    assert first.viewpoint == "a1" and second.viewpoint == "a2"


# ---------------------------------------------------------------------------- move_to


def test_move_to_by_viewpoint_id(env) -> None:
    env.reset([instruction(CORRIDOR, FAR_GOAL_PATH, heading=0.0)])
    obs = env.move_to(0, "a1")
    assert obs.viewpoint == "a1" and obs.step == 1 and obs.heading == pytest.approx(math.pi)
    assert env.observe()[0].viewpoint == "a1"


def test_move_to_non_navigable_viewpoint_raises(env) -> None:
    env.reset([instruction(CORRIDOR, FAR_GOAL_PATH, instr_id="5_0")])
    for target in ("a4", "a2", "ax", "nowhere"):  # not adjacent, itself, excluded, unknown
        with pytest.raises(ValueError, match=f"5_0.*{target}.*not navigable from a2"):
            env.move_to(0, target)
    assert env.observe()[0].viewpoint == "a2" and env.observe()[0].step == 0


def test_move_to_on_finished_episode_is_ignored(env) -> None:
    env.reset([instruction(CORRIDOR, FAR_GOAL_PATH)])
    env.stop(0)
    obs = env.move_to(0, "a3")
    assert obs.viewpoint == "a2" and obs.done


# ---------------------------------------------------------------------------- batches


def test_batch_over_several_scans(env) -> None:
    episodes = [
        instruction(CORRIDOR, FORWARD_PATH, heading=0.3, instr_id="1_0"),
        instruction(STAR, ("n", "c", "s"), heading=math.pi, instr_id="2_0"),
        instruction(DEADEND, ("b0", "b1"), heading=0.0, instr_id="3_0"),
        instruction(CORRIDOR, BACKWARD_PATH, heading=2.0, instr_id="1_1"),
    ]
    observations = env.reset(episodes)
    assert [o.scan for o in observations] == [CORRIDOR, STAR, DEADEND, CORRIDOR]
    for obs in observations:
        views = [c.view_index for c in obs.candidates]
        np.testing.assert_array_equal(obs.features[1:, :FEATURE_DIM], panorama(obs.scan, obs.viewpoint)[views])

    observations = run_teacher(env, observations)
    assert all(o.done for o in observations)
    assert [o.viewpoint for o in observations] == ["a4", "s", "b1", "a0"]
    assert [o.step for o in observations] == [4, 2, 1, 2]

    trajectories = env.trajectories()
    assert list(trajectories) == ["1_0", "2_0", "3_0", "1_1"]
    for ep in episodes:
        steps = trajectories[ep.instr_id]
        assert steps[0] == (ep.path[0], ep.heading, 0.0)
        assert all(isinstance(s, tuple) and len(s) == 3 for s in steps)
        assert [s[0] for s in steps] == list(ep.path)
    results = metrics.evaluate_trajectories(
        {k: [s[0] for s in v] for k, v in trajectories.items()},
        {ep.instr_id: ep.path for ep in episodes},
        env.world.distance_fn,
        {ep.instr_id: ep.scan for ep in episodes},
    )
    assert metrics.aggregate(list(results.values()))["success"] == 1.0


def test_reset_replaces_the_previous_batch(env) -> None:
    env.reset([instruction(CORRIDOR, FORWARD_PATH, instr_id="1_0")])
    env.step([1])
    observations = env.reset([instruction(STAR, ("c", "e"), instr_id="9_0")])
    assert [o.instr_id for o in observations] == ["9_0"]
    assert env.trajectories() == {"9_0": [("c", 0.0, 0.0)]}
