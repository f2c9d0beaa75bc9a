"""Frame ``map`` geometry (graph_sim.map_frame) and the pose, path and marker messages built from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from visualization_msgs.msg import Marker

from fixtures import STAR, STAR_POSITIONS, make_scan
from graph_sim.map_frame import (
    candidate_positions,
    floor_levels,
    heading_of_yaw,
    quaternion_of_yaw,
    yaw_of_heading,
    yaw_of_quaternion,
)
from graph_sim.panorama import STOP, ActionSet, navigable
from graph_sim.world import Scan
from selfmon_ros import markers

STAMP = Time(sec=7, nanosec=11)


@pytest.mark.parametrize(
    ("heading", "yaw"), [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (3 * math.pi / 2, math.pi)]
)
def test_heading_maps_to_rep103_yaw_and_back(heading: float, yaw: float) -> None:
    assert yaw_of_heading(heading) == pytest.approx(yaw)
    assert heading_of_yaw(yaw) == pytest.approx(heading % (2 * math.pi))
    assert yaw_of_quaternion(*quaternion_of_yaw(yaw)) == pytest.approx(math.remainder(yaw, 2 * math.pi), abs=1e-12)


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi, 5.9])
def test_candidate_positions_are_the_neighbours_positions(heading: float) -> None:
    """An agent without the graph places every neighbour from the action set's columns alone."""
    scan = make_scan(STAR)
    cands = navigable(scan, "c", heading)
    actions = ActionSet.from_candidates(cands)
    placed = candidate_positions(
        scan.position("c"), heading, actions.rel_headings[1:], actions.rel_elevations[1:], actions.distances[1:]
    )
    for cand, position in zip(cands, placed, strict=True):
        np.testing.assert_allclose(position, STAR_POSITIONS[cand.viewpoint], atol=1e-12)


def _two_floor_scan() -> Scan:
    """Ten viewpoints per floor 3 m apart, and a stair landing half-way that belongs to the nearer floor."""
    ground = [(float(i), 0.0, 1.5) for i in range(10)]
    upper = [(float(i), 5.0, 4.5) for i in range(10)]
    landing = [(10.0, 2.5, 2.5)]  # floor height 1.0: nearer the ground (0.0) than the upper floor (3.0)
    positions = np.array(ground + upper + landing)
    count = len(positions)
    edges = np.array([(i, i + 1) for i in range(9)] + [(10 + i, 11 + i) for i in range(9)] + [(9, 20), (20, 19)])
    ids = [f"v{i}" for i in range(count)]
    no_paths = np.zeros((count, count))
    return Scan("two", ids, positions, np.full(count, 1.5), edges, no_paths, no_paths.astype(np.int32))


def test_floors_are_the_levels_where_many_cameras_stand() -> None:
    levels = floor_levels(_two_floor_scan())
    assert levels.tolist() == [0] * 10 + [1] * 10 + [0]
    assert floor_levels(make_scan(STAR)).tolist() == [0] * len(STAR_POSITIONS)  # +-1.2 m is one floor


def test_house_markers_draw_every_viewpoint_and_edge_once_by_floor() -> None:
    scan = _two_floor_scan()
    drawn = markers.house_markers(scan, STAMP).markers
    assert drawn[0].action == Marker.DELETEALL
    spheres = [m for m in drawn if m.ns == "viewpoints"]
    assert [len(m.points) for m in spheres] == [11, 10] and spheres[0].color != spheres[1].color
    lines = {(m.ns, m.id): len(m.points) // 2 for m in drawn if m.type == Marker.LINE_LIST}
    assert lines == {("edges", 0): 10, ("edges", 1): 9, ("stairs", 0): 1}
    assert all(m.header.frame_id == "map" and m.header.stamp == STAMP for m in drawn)


def test_pose_messages_round_trip_and_a_foreign_frame_is_refused() -> None:
    message = markers.pose_msg([1.0, 2.0, 3.0], 0.7, STAMP)
    position, heading = markers.pose_from_msg(message)
    assert position.tolist() == [1.0, 2.0, 3.0] and heading == pytest.approx(0.7, abs=1e-12)
    message.header.frame_id = "odom"
    with pytest.raises(ValueError, match="frame 'odom'"):
        markers.pose_from_msg(message)


@pytest.mark.parametrize("chosen", [STOP, 2])
def test_candidate_markers_sit_at_the_targets_and_show_the_choice(chosen: int) -> None:
    scan = make_scan(STAR)
    cands = navigable(scan, "c", 0.3)
    actions = ActionSet.from_candidates(cands)
    probabilities = np.linspace(0.0, 1.0, len(actions.names))
    drawn, targets = markers.candidate_markers(scan.position("c"), 0.3, actions, probabilities, chosen, STAMP)
    spheres = [m for m in drawn.markers if m.ns == "candidates"]
    labels = [m.text for m in drawn.markers if m.ns == "probabilities"]
    assert len(spheres) == len(actions.names) and labels[0] == "STOP: 0.00" and labels[-1].endswith(": 1.00")
    assert spheres[0].scale.x < spheres[-1].scale.x  # larger for the likelier action
    np.testing.assert_allclose(targets[STOP], scan.position("c"))
    for k, cand in enumerate(cands, start=1):
        np.testing.assert_allclose(targets[k], STAR_POSITIONS[cand.viewpoint], atol=1e-12)
    (choice,) = [m for m in drawn.markers if m.ns == "chosen"]
    assert choice.type == (Marker.CYLINDER if chosen == STOP else Marker.ARROW)
    if chosen != STOP:
        end = choice.points[1]
        np.testing.assert_allclose([end.x, end.y, end.z], STAR_POSITIONS[cands[chosen - 1].viewpoint], atol=1e-12)
