"""The navigation graph in ROS's ``map`` frame (REP 103), for poses, paths and markers.

Matterport's world frame is right-handed with z up, so positions are ``map`` positions as
they are. Headings differ: Matterport measures them clockwise from +y, REP 103 measures yaw
counter-clockwise from +x, so ``yaw = pi/2 - heading``. See msg_docs/conventions.md.
"""

from __future__ import annotations

import math

import numpy as np

from graph_sim.world import Scan, wrap_angle

FRAME_MAP = "map"
# Floors are levels where many cameras stand: floor heights (camera z minus its height above
# the floor) are binned, bins holding at least FLOOR_MIN_SHARE of the viewpoints (and 3)
# are floors, bins closer than FLOOR_GAP_M join one floor, and every viewpoint (stairs
# included) belongs to the nearest floor.
FLOOR_BIN_M = 0.25
FLOOR_GAP_M = 1.5
FLOOR_MIN_SHARE = 0.05


def yaw_of_heading(heading: float) -> float:
    """REP 103 yaw (counter-clockwise from +x) of a Matterport heading, in (-pi, pi]."""
    return float(wrap_angle(math.pi / 2 - heading))


def heading_of_yaw(yaw: float) -> float:
    """The Matterport heading of a REP 103 yaw, in [0, 2 pi)."""
    return (math.pi / 2 - yaw) % (2 * math.pi)


def quaternion_of_yaw(yaw: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """The yaw of a quaternion (its rotation about z, for a level pose)."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def floor_levels(scan: Scan) -> np.ndarray:
    """Floor index of every viewpoint of ``scan`` (0 = lowest)."""
    floor_z = scan.positions[:, 2] - scan.heights
    if not len(floor_z):
        return np.zeros(0, dtype=np.int64)
    bins, counts = np.unique(np.round(floor_z / FLOOR_BIN_M), return_counts=True)
    dense = bins[counts >= max(3, FLOOR_MIN_SHARE * len(floor_z))] * FLOOR_BIN_M
    if not len(dense):
        return np.zeros(len(floor_z), dtype=np.int64)
    starts = np.concatenate([[True], np.diff(dense) > FLOOR_GAP_M])
    levels = np.array([group.mean() for group in np.split(dense, np.flatnonzero(starts)[1:])])
    return np.abs(floor_z[:, None] - levels[None, :]).argmin(axis=1).astype(np.int64)


def candidate_positions(
    position: np.ndarray, heading: float, rel_headings: np.ndarray, rel_elevations: np.ndarray, distances: np.ndarray
) -> np.ndarray:
    """Map positions (K, 3) of candidates seen from ``position`` facing ``heading`` (elevation 0).

    What an agent without the graph can compute from an action set's columns: the inverse
    of how :mod:`graph_sim.panorama` places a neighbour (heading, elevation, 3-D distance).
    """
    world_heading = heading + np.asarray(rel_headings, dtype=np.float64)
    elevation = np.asarray(rel_elevations, dtype=np.float64)
    distance = np.asarray(distances, dtype=np.float64)
    level = distance * np.cos(elevation)
    offsets = np.stack([level * np.sin(world_heading), level * np.cos(world_heading), distance * np.sin(elevation)], 1)
    return np.asarray(position, dtype=np.float64) + offsets
