"""Tests for graph_sim.env: the batched panoramic-action environment on hand-made scans."""

from __future__ import annotations

import dataclasses
import math
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from fixtures import CORRIDOR, DEADEND, FEATURE_DIM, STAR, feature_source, instruction, make_world, panorama
from graph_sim import formats, metrics
from graph_sim.candidate_tables import scan_table as _scan_table
from graph_sim.env import SUCCESS_RADIUS, BatchEnv, Observation, progress_target
from graph_sim.features import FeatureStore
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import STOP, Candidate, _geometry
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from legacy_env import LegacyBatchEnv  # noqa: E402  (bench/: the reference implementation)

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


def test_with_a_progress_radius_of_zero_the_target_rises_all_the_way_to_the_goal() -> None:
    env = BatchEnv(make_world([CORRIDOR]), feature_source, progress_radius=0.0)
    (obs,) = env.reset([instruction(CORRIDOR, FAR_GOAL_PATH, heading=0.0)])
    start_distance = obs.distance_to_goal
    targets = {obs.viewpoint: obs.progress}
    while not env.done:
        (obs,) = env.step([obs.teacher_action])
        targets[obs.viewpoint] = obs.progress
        # the batch's vectorised target and the one-episode function agree
        assert obs.progress == pytest.approx(progress_target(obs.distance_to_goal, start_distance, radius=0.0))
    assert targets["a4"] == pytest.approx(1 - 2.5 / start_distance)  # 2.5 m short: no longer 1
    assert targets["a5"] == 1.0 and obs.distance_to_goal == 0.0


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


# ---------------------------------------------------------------------------- the vectorised batch
#
# BatchEnv observes the whole batch at once from per-scan tables. ReferenceEnv is the
# per-episode implementation it replaced (navigable() per pose -> Candidate objects,
# candidate_features, the teacher from scan.next_step), kept verbatim as the reference:
# every observation must agree with it value for value and dtype for dtype.


ReferenceEnv = LegacyBatchEnv


def assert_same_value(got, expected, what: str) -> None:
    """Equal and of the same type; arrays of the same dtype, shape, layout and values."""
    if isinstance(expected, np.ndarray):
        assert isinstance(got, np.ndarray), what
        assert got.dtype == expected.dtype and got.shape == expected.shape, what
        assert got.flags.c_contiguous == expected.flags.c_contiguous, what
        assert np.array_equal(got, expected), what
    else:
        assert type(got) is type(expected), f"{what}: {type(got)} is not {type(expected)}"
        assert got == expected, f"{what}: {got!r} != {expected!r}"


def assert_same_observation(got: Observation, expected: Observation) -> None:
    where = f"{expected.instr_id} at {expected.viewpoint} step {expected.step}"
    assert type(got) is Observation
    assert got.action_count == expected.action_count, where  # before the candidates are built
    for f in dataclasses.fields(Observation):
        if f.name != "candidates":
            assert_same_value(getattr(got, f.name), getattr(expected, f.name), f"{where}: {f.name}")
    assert type(got.candidates) is list and len(got.candidates) == len(expected.candidates), where
    for k, (mine, theirs) in enumerate(zip(got.candidates, expected.candidates, strict=True)):
        assert type(mine) is Candidate, where
        for f in dataclasses.fields(Candidate):
            assert_same_value(getattr(mine, f.name), getattr(theirs, f.name), f"{where}: candidate {k} {f.name}")
    assert got.candidates is got.candidates  # built once
    mine, theirs = got.actions, expected.actions
    assert mine.names == theirs.names
    for name in ("rel_headings", "rel_elevations", "distances", "features"):
        assert_same_value(getattr(mine, name), getattr(theirs, name), f"{where}: actions.{name}")


def assert_same_observations(got: list[Observation], expected: list[Observation]) -> None:
    assert type(got) is list and len(got) == len(expected)
    for mine, theirs in zip(got, expected, strict=True):
        assert_same_observation(mine, theirs)


def same_outcome(env: BatchEnv, reference: ReferenceEnv, call: str, *args):
    """Call ``call`` on both; the same observations, or the same exception and message."""
    outcomes = []
    for target in (env, reference):
        try:
            outcomes.append(("ok", getattr(target, call)(*args)))
        except (ValueError, KeyError, IndexError) as error:
            outcomes.append(("error", (type(error), str(error))))
    (kind, got), (expected_kind, expected) = outcomes
    assert kind == expected_kind, (call, args, got, expected)
    if kind == "error":
        assert got == expected
        return None
    if isinstance(expected, list):
        assert_same_observations(got, expected)
    else:
        assert_same_observation(got, expected)
    return got


def random_rollouts(world, features, episodes, rng: np.random.Generator, rounds: int) -> int:
    """Step BatchEnv and ReferenceEnv side by side through random batches and actions; returns steps."""
    checked = 0
    for _ in range(rounds):
        max_steps = int(rng.integers(1, 9))
        env, reference = BatchEnv(world, features, max_steps), ReferenceEnv(world, features, max_steps)
        size = int(rng.integers(1, 13))
        batch = [episodes[i] for i in rng.integers(0, len(episodes), size=size)]
        batch = [dataclasses.replace(ep, heading=float(rng.uniform(-8.0, 8.0))) for ep in batch]
        observations = same_outcome(env, reference, "reset", batch)
        while not reference.done:
            assert env.done is reference.done is False
            roll = rng.random()
            if roll < 0.08:  # a ROS user's move by viewpoint id, navigable or not
                index = int(rng.integers(-size, size))
                obs = observations[index]
                names = [c.viewpoint for c in obs.candidates] + [obs.viewpoint, "nowhere"]
                same_outcome(env, reference, "move_to", index, names[int(rng.integers(0, len(names)))])
            elif roll < 0.12:
                same_outcome(env, reference, "stop", int(rng.integers(-size, size)))
            elif roll < 0.15:  # a bad action somewhere: nobody moves
                actions = [o.teacher_action for o in observations]
                actions[int(rng.integers(0, size))] = int(rng.choice([-1, 99, 2**70]))
                same_outcome(env, reference, "step", actions)
            else:
                actions = []
                for o in observations:
                    kind = rng.random()
                    if kind < 0.1:
                        actions.append(STOP)
                    elif kind < 0.55:
                        actions.append(o.teacher_action)
                    else:
                        actions.append(np.int64(rng.integers(0, o.action_count)))
                same_outcome(env, reference, "step", actions)
                checked += size
            observations = same_outcome(env, reference, "observe")
            if rng.random() < 0.2:
                assert env.trajectories() == reference.trajectories()
        assert env.done is True
        assert same_outcome(env, reference, "step", [1] * size)  # finished: actions ignored
        assert env.trajectories() == reference.trajectories()
        for steps, expected in zip(env.trajectories().values(), reference.trajectories().values(), strict=True):
            for mine, theirs in zip(steps, expected, strict=True):
                assert [type(x) for x in mine] == [type(x) for x in theirs]
    return checked


def fixture_episodes(world) -> list[InstructionEpisode]:
    """Every start/goal pair of the hand-made scans with a path between them (b2 has no neighbours)."""
    out = []
    for name in world:
        scan = world[name]
        for a in scan.viewpoints:
            for b in scan.viewpoints:
                if np.isfinite(scan.distance(a, b)):
                    out.append(InstructionEpisode(f"{len(out)}_0", len(out), name, (a, b), 0.0, 1.0, "go"))
    return out


def test_batch_env_matches_the_per_episode_reference_on_hand_made_scans(world) -> None:
    episodes = fixture_episodes(world)
    assert any(ep.path == ("b2", "b2") for ep in episodes)  # a viewpoint with no candidate at all
    assert random_rollouts(world, feature_source, episodes, np.random.default_rng(0), rounds=60) > 300


def test_batch_env_matches_the_reference_with_float64_and_mixed_width_features(world) -> None:
    def wide(scan: str, viewpoint: str) -> np.ndarray:  # float64, width depending on the viewpoint
        return panorama(scan, viewpoint, dim=2 + len(viewpoint)).astype(np.float64)

    episodes = fixture_episodes(world)
    random_rollouts(world, wide, episodes, np.random.default_rng(1), rounds=20)
    random_rollouts(world, lambda s, v: panorama(s, v).astype(np.float64), episodes, np.random.default_rng(2), 10)


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory):
    """A generated synthetic dataset: its world, every split's instructions, and its feature store."""
    root = tmp_path_factory.mktemp("generated")
    generate(root, SyntheticConfig(scale=0.05, dim=8, train_paths_per_house=8, eval_paths_per_house=4), progress=False)
    world = World.from_connectivity_dir(root / "connectivity", cache_dir=None)
    episodes = []
    for split in ("train", "val_seen", "val_unseen"):
        episodes += formats.expand_instructions(formats.load_episodes(root / f"R2R_{split}.json"))
    with FeatureStore(root / "features.tsv") as store:
        yield world, episodes, store


def test_batch_env_matches_the_per_episode_reference_on_a_generated_world(generated) -> None:
    world, episodes, store = generated
    assert len(world) >= 3 and len(episodes) > 30
    assert random_rollouts(world, store.get, episodes, np.random.default_rng(3), rounds=40) > 300


def assert_tables_match_geometry(world) -> None:
    """Each scan's candidate table is, viewpoint by viewpoint, what navigable() reads (panorama._geometry)."""
    for name in world:
        scan = world[name]
        table = _scan_table(scan)
        assert table.counts.dtype == np.int64 and table.neighbours.dtype == np.int64
        indptr = np.concatenate([[0], np.cumsum(table.counts)])
        for i, viewpoint in enumerate(scan.viewpoints):
            expected, rows = _geometry(scan, viewpoint), slice(indptr[i], indptr[i + 1])
            assert table.names[rows] == expected.viewpoints
            assert [scan.viewpoints[j] for j in table.neighbours[rows]] == list(expected.viewpoints)
            for column in ("headings", "elevations", "distances", "views"):
                assert_same_value(getattr(table, column)[rows], getattr(expected, column), f"{name} {viewpoint}")


def test_scan_tables_match_the_per_viewpoint_geometry(world, generated) -> None:
    assert_tables_match_geometry(world)  # star: two neighbours in one view, above and below the horizon
    assert_tables_match_geometry(generated[0])


def test_batch_env_reuses_one_table_per_scan(generated) -> None:
    world, episodes, store = generated
    env = BatchEnv(world, store.get)
    env.reset(episodes[:5])
    tables = env._tables
    env.reset(episodes[:5])
    assert env._tables is tables  # nothing new to register
    env.reset(episodes)
    assert len(env._tables.node_names) == sum(len(world[name]) for name in {ep.scan for ep in episodes})


def test_rejected_reset_keeps_the_batch(world) -> None:
    env = BatchEnv(world, feature_source)
    env.reset([instruction(CORRIDOR, FORWARD_PATH, instr_id="1_0")])
    env.step([1])
    bad = dataclasses.replace(instruction(STAR, ("c", "e"), instr_id="2_0"), path=("c", "nowhere"))
    with pytest.raises(KeyError, match="2_0"):
        env.reset([instruction(STAR, ("c", "e"), instr_id="3_0"), bad])
    assert [o.viewpoint for o in env.observe()] == ["a1"]
    assert env.trajectories() == {"1_0": [("a0", 0.0, 0.0), ("a1", 0.0, 0.0)]}
    (obs,) = env.reset([instruction(STAR, ("c", "e"), instr_id="3_0")])  # the star registered above still works
    assert obs.viewpoint == "c" and obs.candidates[obs.teacher_action - 1].viewpoint == "e"


def test_empty_batch() -> None:
    env = BatchEnv(make_world(), feature_source)
    assert env.reset([]) == [] and env.step([]) == [] and env.done and env.trajectories() == {}


def test_candidates_read_late_are_those_of_their_step(world) -> None:
    env, reference = BatchEnv(world, feature_source), ReferenceEnv(world, feature_source)
    batch = [instruction(STAR, ("c", "e"), heading=0.4, instr_id="1_0"), instruction(CORRIDOR, BACKWARD_PATH)]
    first, expected = env.reset(batch), reference.reset(batch)
    later = env.step([1, 2])
    reference.step([1, 2])
    env.reset([instruction(DEADEND, ("b0", "b1"))])  # a new batch: the old observations keep their values
    for got, want in zip(first, expected, strict=True):
        assert_same_observation(got, want)
    assert_same_observations(later, reference.observe())


def test_observations_pickle_as_values(world) -> None:
    observations = BatchEnv(world, feature_source).reset([instruction(STAR, ("c", "e"), heading=1.0)])
    copied = pickle.loads(pickle.dumps(observations))
    assert_same_observations(copied, observations)
    assert type(copied[0].__dict__["_candidates"]) is list  # not the batch it was cut from
