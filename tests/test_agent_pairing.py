"""The agent's halves by key (ROS-free): what a foreign half can and cannot spoil."""

from __future__ import annotations

import numpy as np

from selfmon_ros import messages
from selfmon_ros.agent_pairing import MAX_HALVES_PER_KEY, MAX_PARKED_KEYS, Halves, HalvesByKey


def navigable(key: str, names: tuple[str, ...]) -> messages.NavigableFields:
    count = len(names) + 1
    zeros = [0.0] * count
    return messages.check_navigable(key, (messages.STOP_NAME, *names), zeros, zeros, [0.0] + [1.0] * len(names))


def test_the_pair_taken_leaves_the_other_halves_and_they_can_be_put_back() -> None:
    key = "e1/0"
    halves = HalvesByKey()
    kept = halves.open(key)
    sim_navigable, foreign_navigable = navigable(key, ("a",)), navigable(key, ("ghost_a", "ghost_b"))
    foreign_features = np.zeros((3, 4), dtype=np.float32)
    kept.add_navigable(sim_navigable)
    kept.add_navigable(foreign_navigable)
    kept.add_features(foreign_features)
    assert [n for n, _ in kept.newest_first()] == [foreign_navigable, sim_navigable]
    others = kept.without(foreign_navigable, foreign_features)
    assert others.navigables == [sim_navigable] and others.features == [] and others
    assert not others.without(sim_navigable, foreign_features)
    halves.take(key, others)
    assert key not in halves and halves.taken(key) is others
    assert halves.settle(key, answered=True).navigables == [sim_navigable]  # answered: the node rejects these
    assert key not in halves and halves.taken(key) is None


def test_halves_that_come_while_a_taken_pair_awaits_its_decision_pair_next_if_it_fails() -> None:
    key = "e1/0"
    halves = HalvesByKey()
    kept = halves.open(key)
    foreign_navigable, foreign_features = navigable(key, ("ghost",)), np.zeros((2, 4), dtype=np.float32)
    kept.add_navigable(foreign_navigable)
    kept.add_features(foreign_features)
    halves.take(key, kept.without(foreign_navigable, foreign_features))
    sim_navigable, sim_features = navigable(key, ("a",)), np.ones((2, 4), dtype=np.float32)
    halves.taken(key).add_navigable(sim_navigable)  # the sim's halves, after the foreign pair was taken
    halves.taken(key).add_features(sim_features)
    left = halves.settle(key, answered=False)
    assert left is halves[key] and list(left.newest_first()) == [(sim_navigable, sim_features)]
    assert halves.taken(key) is None
    assert not halves.settle(key, answered=False)  # settled once


def test_a_forgotten_or_rerun_episode_leaves_no_taken_key() -> None:
    halves = HalvesByKey()
    for key in ("e1/0", "e1/1", "e2/0"):
        halves.open(key)
        halves.take(key, Halves())
    halves.forget("e2")
    assert halves.taken("e2/0") is None and halves.taken("e1/0") is not None
    halves.drop_earlier_run("e1", "e1/0")  # a new run of e1: its step keys are new steps
    assert halves.taken("e1/0") is None and halves.taken("e1/1") is None
    halves.open("e3/0")
    halves.take("e3/0", Halves())
    halves.clear()
    assert halves.taken("e3/0") is None


def test_a_key_keeps_only_its_newest_halves_and_parks_only_so_many_step_zero_keys() -> None:
    halves = Halves()
    features = [np.full((1, 2), i, dtype=np.float32) for i in range(MAX_HALVES_PER_KEY + 2)]
    for matrix in features:
        halves.add_features(matrix)
    assert [int(f[0, 0]) for f in halves.features] == list(range(2, MAX_HALVES_PER_KEY + 2))
    by_key = HalvesByKey()
    for i in range(MAX_PARKED_KEYS + 1):
        _, parked = by_key.park(f"e{i}/0", now=float(i))
        assert parked
    assert "e0/0" not in by_key and f"e{MAX_PARKED_KEYS}/0" in by_key  # the first parked went first
    assert by_key.park("e1/0", now=99.0) == (by_key["e1/0"], False)
    assert by_key.unpark("e1/0") == 1.0 and by_key.unpark("e1/0") is None
