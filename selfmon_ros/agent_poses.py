"""Which /agent_pose the agent draws a decision's /candidate_markers and /goal_pose from.

The sim stamps a step's /agent_pose like its /navigable, but the pose comes on its own topic
and may arrive after the decision; drawing from an older pose would misplace the goal. No
ROS: the node is :mod:`selfmon_ros.agent_node`.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from graph_sim.panorama import ActionSet
from selfmon_ros import messages
from selfmon_ros.agent.stepper import Decision

Stamp = tuple[int, int]  # header.stamp (sec, nanosec)

POSES_KEPT = messages.STEP_DEPTH  # recent /agent_pose messages, matched to steps by stamp
# A decision whose stamped /agent_pose has not arrived yet (another writer, another queue) is
# drawn when it comes, or from the latest pose after this wait. A pose source that has never
# stamped a pose like a step (a robot's localisation) is not waited for.
POSE_WAIT_S = 0.5


class Undrawn(NamedTuple):
    """A decision to draw, from the /agent_pose stamped like its step."""

    key: str
    observed: ActionSet
    decision: Decision
    stamp: Stamp
    decided: float  # time.monotonic()


class Placed(NamedTuple):
    """A decision to draw now, and the pose it is drawn from."""

    item: Undrawn
    position: np.ndarray
    heading: float
    late: bool  # from the latest pose: the one stamped like its step did not come in time


class PoseMatcher:
    """Recent poses, and the decisions awaiting the pose stamped like their step."""

    def __init__(self) -> None:
        self._poses: deque[tuple[Stamp, np.ndarray, float]] = deque(maxlen=POSES_KEPT)
        self._stamped_like_steps = False  # set by the first pose that matches a step's stamp
        self._undrawn: deque[Undrawn] = deque()  # decisions awaiting their stamped pose

    def add_pose(self, stamp: Stamp, position: np.ndarray, heading: float) -> list[Placed]:
        """Keep a pose; the decisions that awaited it are drawn from it."""
        self._poses.append((stamp, position, heading))
        waiting = [item for item in self._undrawn if item.stamp == stamp]
        for item in waiting:
            self._undrawn.remove(item)
        return [Placed(item, position, heading, False) for item in waiting]

    def place(self, item: Undrawn) -> list[Placed]:
        """What to draw now for a new decision: it, from its stamped pose, or a decision waited for too long."""
        for pose_stamp, position, heading in reversed(self._poses):
            if pose_stamp == item.stamp:
                self._stamped_like_steps = True
                return [Placed(item, position, heading, False)]
        if self._stamped_like_steps:
            self._undrawn.append(item)
            return [self._late(self._undrawn.popleft())] if len(self._undrawn) > POSES_KEPT else []
        if self._poses:
            return [Placed(item, self._poses[-1][1], self._poses[-1][2], False)]
        return []

    def overdue(self, now: float) -> list[Placed]:
        """Decisions whose stamped pose did not come within :data:`POSE_WAIT_S`: drawn from the latest pose."""
        placed = []
        while self._undrawn and now - self._undrawn[0].decided >= POSE_WAIT_S:
            placed.append(self._late(self._undrawn.popleft()))
        return placed

    def _late(self, item: Undrawn) -> Placed:
        return Placed(item, self._poses[-1][1], self._poses[-1][2], True)
