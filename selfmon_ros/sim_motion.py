"""Drive mode's simulated base: it turns in place towards a chosen viewpoint, then drives straight to it.

It closes the loop a real base under Nav2 would; :mod:`selfmon_ros.sim_node` publishes each tick on
``/odom`` and the next step on arrival.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from graph_sim.world import heading_between, wrap_angle

ODOM_RATE_HZ = 20.0
HEADING_TOLERANCE_RAD = 1e-9  # turned far enough to drive: the base aims exactly, then moves

OwnerT = TypeVar("OwnerT")


@dataclass
class Motion(Generic[OwnerT]):
    """The base on its way to ``viewpoint`` for ``owner`` (the episode it moves)."""

    owner: OwnerT
    viewpoint: str
    position: np.ndarray
    heading: float
    goal: np.ndarray
    goal_heading: float

    @classmethod
    def towards(
        cls, owner: OwnerT, viewpoint: str, start: np.ndarray, heading: float, goal: np.ndarray
    ) -> Motion[OwnerT]:
        """A base standing at ``start`` facing ``heading``, bound for ``goal``."""
        return cls(owner, viewpoint, start.copy(), float(heading), goal, float(heading_between(start, goal)))

    def tick(
        self, dt: float, linear_speed: float, angular_speed: float, tolerance: float
    ) -> tuple[float, float] | None:
        """Move ``dt`` seconds: turn towards the goal, then drive to it.

        Returns the tick's (forward speed, yaw rate) for ``/odom`` (headings turn clockwise, a yaw rate
        counter-clockwise), or None once within ``tolerance`` of the goal.
        """
        turn, speed = 0.0, 0.0
        left = float(wrap_angle(self.goal_heading - self.heading))
        remaining = self.goal - self.position
        distance = float(np.linalg.norm(remaining))
        if abs(left) > HEADING_TOLERANCE_RAD:
            turn = math.copysign(min(abs(left), angular_speed * dt), left)
            self.heading += turn
        elif distance > tolerance:
            speed = min(distance, linear_speed * dt)
            self.position = self.position + remaining / distance * speed
        else:
            return None
        return speed / dt, -turn / dt
