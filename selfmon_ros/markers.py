"""Poses, paths and markers in frame ``map``: what RViz and Foxglove draw of a run.

The geometry is :mod:`graph_sim.map_frame`'s; this module only builds the messages. There
is no tf tree (tf2_msgs is not available to this package), so everything is published in
``map`` directly. Topics: msg_docs/house_markers.md, agent_pose.md, agent_path.md,
candidate_markers.md, goal_pose.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from graph_sim.map_frame import (
    FRAME_MAP,
    candidate_positions,
    floor_levels,
    heading_of_yaw,
    quaternion_of_yaw,
    yaw_of_heading,
    yaw_of_quaternion,
)
from graph_sim.panorama import STOP, ActionSet
from graph_sim.world import Scan
from selfmon_ros.messages import TOPIC_AGENT_POSE

# Matplotlib's tab10, one colour per floor (lowest first), repeating past six floors.
FLOOR_COLOURS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74))
STAIRS_COLOUR = (0.5, 0.5, 0.5)
VIEWPOINT_DIAMETER_M = 0.25
EDGE_WIDTH_M = 0.04
CANDIDATE_DIAMETER_M = (0.15, 0.5)  # at probability 0 and 1
LABEL_HEIGHT_M = 0.2
LABEL_RISE_M = 0.35
BASE_FRAME = "base_link"


def _header(stamp: Time) -> Header:
    return Header(stamp=stamp, frame_id=FRAME_MAP)


def _point(xyz: Sequence[float]) -> Point:
    return Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _colour(rgb: Sequence[float], alpha: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(alpha))


def _pose(position: Sequence[float], heading: float) -> Pose:
    x, y, z, w = quaternion_of_yaw(yaw_of_heading(heading))
    return Pose(position=_point(position), orientation=Quaternion(x=x, y=y, z=z, w=w))


def pose_msg(position: Sequence[float], heading: float, stamp: Time) -> PoseStamped:
    """``/agent_pose`` and ``/goal_pose``: a viewpoint's position, facing ``heading`` (level)."""
    return PoseStamped(header=_header(stamp), pose=_pose(position, heading))


def pose_from_msg(message: PoseStamped) -> tuple[np.ndarray, float]:
    """The position and Matterport heading of a received pose in ``map``."""
    if message.header.frame_id != FRAME_MAP:
        raise ValueError(f"pose in frame {message.header.frame_id!r}, expected {FRAME_MAP!r}")
    p, q = message.pose.position, message.pose.orientation
    return np.array([p.x, p.y, p.z]), heading_of_yaw(yaw_of_quaternion(q.x, q.y, q.z, q.w))


def pose_or_reject(message: PoseStamped, reject: Callable[[str], object]) -> tuple[np.ndarray, float] | None:
    """:func:`pose_from_msg` of a received ``/agent_pose``, or None with why handed to ``reject``."""
    try:
        return pose_from_msg(message)
    except ValueError as error:
        reject(f"dropped {TOPIC_AGENT_POSE}: {error}")
        return None


def odometry_msg(position: Sequence[float], heading: float, speed: float, yaw_rate: float, stamp: Time) -> Odometry:
    """``/odom`` of the simulated base: its pose in ``map`` (odometry without drift: ``odom`` is ``map``)
    and its twist in ``base_link`` (forward speed, counter-clockwise yaw rate)."""
    odometry = Odometry(header=_header(stamp), child_frame_id=BASE_FRAME)
    odometry.pose.pose = _pose(position, heading)
    odometry.twist.twist.linear.x, odometry.twist.twist.angular.z = float(speed), float(yaw_rate)
    return odometry


def path_msg(scan: Scan, trajectory: Sequence[tuple[str, float, float]], stamp: Time) -> Path:
    """``/agent_path``: the walk so far, one pose per trajectory entry."""
    poses = [PoseStamped(header=_header(stamp), pose=_pose(scan.position(vp), h)) for vp, h, _ in trajectory]
    return Path(header=_header(stamp), poses=poses)


def _marker(ns: str, marker_id: int, kind: int, stamp: Time, **fields) -> Marker:
    marker = Marker(header=_header(stamp), ns=ns, id=marker_id, type=kind, action=Marker.ADD, **fields)
    marker.pose.orientation.w = 1.0
    return marker


def _clear(stamp: Time) -> Marker:
    return Marker(header=_header(stamp), action=Marker.DELETEALL)


def house_markers(scan: Scan, stamp: Time) -> MarkerArray:
    """``/house_markers``: viewpoints and navigable edges, one colour per floor; stairs in grey."""
    floors = floor_levels(scan)
    markers = [_clear(stamp)]
    for floor in range(int(floors.max()) + 1 if len(floors) else 0):
        rgb = FLOOR_COLOURS[floor % len(FLOOR_COLOURS)]
        here = np.flatnonzero(floors == floor)
        size = Vector3(x=VIEWPOINT_DIAMETER_M, y=VIEWPOINT_DIAMETER_M, z=VIEWPOINT_DIAMETER_M)
        points = [_point(scan.positions[i]) for i in here]
        markers.append(
            _marker("viewpoints", floor, Marker.SPHERE_LIST, stamp, scale=size, color=_colour(rgb), points=points)
        )
        edges = scan.edges[(floors[scan.edges[:, 0]] == floor) & (floors[scan.edges[:, 1]] == floor)]
        markers.append(_edge_marker("edges", floor, edges, scan, rgb, stamp))
    stairs = scan.edges[floors[scan.edges[:, 0]] != floors[scan.edges[:, 1]]] if len(floors) else scan.edges
    markers.append(_edge_marker("stairs", 0, stairs, scan, STAIRS_COLOUR, stamp))
    return MarkerArray(markers=markers)


def _edge_marker(ns: str, marker_id: int, edges: np.ndarray, scan: Scan, rgb: Sequence[float], stamp: Time) -> Marker:
    points = [_point(scan.positions[i]) for edge in edges for i in edge]
    scale = Vector3(x=EDGE_WIDTH_M)
    return _marker(ns, marker_id, Marker.LINE_LIST, stamp, scale=scale, color=_colour(rgb, 0.8), points=points)


def _probability_colour(p: float) -> ColorRGBA:
    """Blue (unlikely) to yellow (likely)."""
    return _colour((p, 0.3 + 0.6 * p, 1.0 - p))


def candidate_targets(position: np.ndarray, heading: float, actions: ActionSet) -> np.ndarray:
    """Map positions of every action's target (STOP: where the agent stands), from the pose alone."""
    targets = candidate_positions(position, heading, actions.rel_headings, actions.rel_elevations, actions.distances)
    targets[STOP] = position  # STOP's columns are zeros: it stays where the agent stands
    return targets


def candidate_markers(
    position: np.ndarray, heading: float, actions: ActionSet, probabilities: np.ndarray, chosen: int, stamp: Time
) -> tuple[MarkerArray, np.ndarray]:
    """``/candidate_markers`` and the candidates' map positions: a sphere per action (STOP at the
    agent) sized and coloured by its probability, its probability as a label, and an arrow
    to the chosen target (a ring around the agent for STOP)."""
    targets = candidate_targets(position, heading, actions)
    markers = [_clear(stamp)]
    small, large = CANDIDATE_DIAMETER_M
    for action, (target, p) in enumerate(zip(targets, probabilities, strict=True)):
        diameter = small + (large - small) * float(p)
        size = Vector3(x=diameter, y=diameter, z=diameter)
        sphere = _marker("candidates", action, Marker.SPHERE, stamp, scale=size, color=_probability_colour(float(p)))
        sphere.pose.position = _point(target)
        label = _marker("probabilities", action, Marker.TEXT_VIEW_FACING, stamp, scale=Vector3(z=LABEL_HEIGHT_M))
        label.pose.position = _point(target + np.array([0.0, 0.0, LABEL_RISE_M]))
        label.color, label.text = _colour((1.0, 1.0, 1.0)), f"{actions.names[action]}: {float(p):.2f}"
        markers += [sphere, label]
    if chosen == STOP:
        ring = Vector3(x=CANDIDATE_DIAMETER_M[1] * 2, y=CANDIDATE_DIAMETER_M[1] * 2, z=0.02)
        choice = _marker("chosen", 0, Marker.CYLINDER, stamp, scale=ring, color=_colour((0.9, 0.1, 0.1), 0.6))
        choice.pose.position = _point(position)
    else:
        shaft = Vector3(x=0.06, y=0.15, z=0.2)
        points = [_point(position), _point(targets[chosen])]
        choice = _marker("chosen", 0, Marker.ARROW, stamp, scale=shaft, color=_colour((0.9, 0.1, 0.1)), points=points)
    markers.append(choice)
    return MarkerArray(markers=markers), targets
