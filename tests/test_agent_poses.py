"""Which pose a decision is drawn from (ROS-free; over DDS: tests/test_agent_node.py)."""

from __future__ import annotations

import numpy as np

from selfmon_ros.agent_poses import POSE_WAIT_S, POSES_KEPT, PoseMatcher, Undrawn


def decision(stamp: tuple[int, int], decided: float = 0.0, key: str = "ep/0") -> Undrawn:
    return Undrawn(key, None, None, stamp, decided)  # type: ignore[arg-type]  # only stamps matter here


def test_a_decision_waits_for_its_stamped_pose_once_poses_match_steps() -> None:
    poses = PoseMatcher()
    here, there = np.zeros(3), np.ones(3)
    poses.add_pose((1, 0), here, 0.5)
    first = poses.place(decision((1, 0)))
    assert [(p.position is here, p.late) for p in first] == [(True, False)]
    poses.add_pose((9, 0), there + 25.0, 2.0)  # a decoy: another stamp
    assert poses.place(decision((2, 0), key="ep/1")) == []  # waits: poses have matched steps
    placed = poses.add_pose((2, 0), there, 1.0)
    assert [(p.item.key, p.position is there, p.heading, p.late) for p in placed] == [("ep/1", True, 1.0, False)]
    assert poses.overdue(now=100.0) == []


def test_a_pose_that_never_comes_is_replaced_by_the_latest_after_the_wait_or_on_overflow() -> None:
    poses = PoseMatcher()
    poses.add_pose((1, 0), np.zeros(3), 0.0)
    poses.place(decision((1, 0)))
    latest = np.full(3, 7.0)
    poses.add_pose((5, 0), latest, 3.0)
    assert poses.place(decision((2, 0), decided=10.0)) == []
    assert poses.overdue(now=10.0 + POSE_WAIT_S / 2) == []
    late = poses.overdue(now=10.0 + POSE_WAIT_S)
    assert [(p.position is latest, p.late) for p in late] == [(True, True)]
    overflow = [poses.place(decision((100 + i, 0), decided=20.0, key=f"ep/{i}")) for i in range(POSES_KEPT + 1)]
    assert [len(p) for p in overflow] == [0] * POSES_KEPT + [1] and overflow[-1][0].item.key == "ep/0"


def test_a_source_that_never_stamps_like_steps_is_drawn_from_at_once() -> None:
    poses = PoseMatcher()
    assert poses.place(decision((1, 0))) == []  # no pose at all: nothing to draw from
    robot = np.array([1.0, 2.0, 0.0])
    poses.add_pose((123, 456), robot, 0.25)  # a localisation's own stamps
    placed = poses.place(decision((2, 0)))
    assert [(p.position is robot, p.late) for p in placed] == [(True, False)]
