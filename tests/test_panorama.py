"""Tests for graph_sim.panorama: view indices, orientation codes, navigable candidates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures import STAR, make_scan, panorama
from graph_sim import panorama as pano
from graph_sim.panorama import (
    ORIENTATION_DIM,
    STOP,
    candidate_features,
    navigable,
    orientation_features,
    panorama_features,
    view_index,
)

DEG = math.pi / 180.0
HALF_PI = math.pi / 2

# Hub "c" of the star layout: (viewpoint, view index, world heading, distance) in the
# expected order (view index, then distance).
STAR_EXPECTED = [
    ("down", 3, HALF_PI, math.hypot(2.0, 1.2)),
    ("n", 12, 0.0, 2.0),
    ("e", 15, HALF_PI, 2.0),
    ("e_far", 15, HALF_PI, 4.0),
    ("s", 18, math.pi, 3.0),
    ("w", 21, 3 * HALF_PI, 2.0),
    ("up", 24, 0.0, math.hypot(2.0, 1.2)),
]
TILT = math.atan2(1.2, 2.0)  # elevation towards "up" (+) and "down" (-), about 31 degrees


@pytest.fixture(scope="module")
def star():
    return make_scan(STAR)


# ---------------------------------------------------------------------------- view_index


@pytest.mark.parametrize(
    ("heading_deg", "expected_bin"),
    [
        (0, 0),
        (14, 0),
        (16, 1),
        (31, 1),
        (90, 3),
        (180, 6),
        (329, 11),
        (344, 11),
        (346, 0),
        (359, 0),
        (-5, 0),
        (-30, 11),
        (360 + 31, 1),
        (720 + 90, 3),
    ],
)
def test_view_index_heading_bins_level_view(heading_deg: float, expected_bin: int) -> None:
    assert int(view_index(heading_deg * DEG, 0.0)) == 12 + expected_bin


@pytest.mark.parametrize(
    ("elevation_deg", "expected_level"),
    [(-30, 0), (0, 1), (30, 2), (-14, 1), (14, 1), (16, 2), (-16, 0), (-80, 0), (80, 2), (-90, 0), (90, 2)],
)
def test_view_index_elevation_levels_clip(elevation_deg: float, expected_level: int) -> None:
    assert int(view_index(0.0, elevation_deg * DEG)) == 12 * expected_level


def test_view_index_combines_level_and_bin() -> None:
    assert int(view_index(90 * DEG, 30 * DEG)) == 2 * 12 + 3
    assert int(view_index(330 * DEG, -30 * DEG)) == 11
    assert int(view_index(180 * DEG, 60 * DEG)) == 2 * 12 + 6


def test_view_index_vectorised_matches_view_centres() -> None:
    headings = np.broadcast_to(pano.VIEW_HEADINGS, (2, 36))
    elevations = np.broadcast_to(pano.VIEW_ELEVATIONS, (2, 36))
    views = view_index(headings, elevations)
    assert views.shape == (2, 36)
    np.testing.assert_array_equal(views, np.tile(np.arange(36), (2, 1)))


def test_view_centres_follow_the_convention() -> None:
    # view k looks at heading (k % 12) * 30 deg, elevation (k // 12 - 1) * 30 deg
    assert pano.VIEW_HEADINGS[0] == 0.0 and pano.VIEW_ELEVATIONS[0] == pytest.approx(-30 * DEG)
    assert pano.VIEW_HEADINGS[15] == pytest.approx(90 * DEG) and pano.VIEW_ELEVATIONS[15] == 0.0
    assert pano.VIEW_HEADINGS[35] == pytest.approx(330 * DEG) and pano.VIEW_ELEVATIONS[35] == pytest.approx(30 * DEG)


# ---------------------------------------------------------------------------- orientation


def test_orientation_features_known_angle_tiles_the_code() -> None:
    code = orientation_features(np.array(HALF_PI), np.array(-30 * DEG))
    assert code.shape == (ORIENTATION_DIM,) == (128,)
    assert code.dtype == np.float32
    expected = np.array([1.0, 0.0, -0.5, math.sqrt(3) / 2], dtype=np.float32)
    np.testing.assert_allclose(code.reshape(32, 4), np.tile(expected, (32, 1)), atol=1e-6)


def test_orientation_features_batched_shape_and_rows() -> None:
    headings = np.array([[0.0, math.pi, -HALF_PI], [HALF_PI, 0.25, 3.0]])
    elevations = np.zeros_like(headings) + 0.1
    codes = orientation_features(headings, elevations)
    assert codes.shape == (2, 3, 128)
    first = np.array([math.sin(0.25), math.cos(0.25), math.sin(0.1), math.cos(0.1)], dtype=np.float32)
    np.testing.assert_allclose(codes[1, 1, :4], first, atol=1e-6)
    np.testing.assert_allclose(codes[1, 1, 124:], first, atol=1e-6)
    np.testing.assert_allclose(codes[0, 2, :2], [-1.0, 0.0], atol=1e-6)  # -pi/2 = to the left


# ---------------------------------------------------------------------------- navigable


def test_navigable_order_views_and_world_angles(star) -> None:
    candidates = navigable(star, "c", heading=0.0)
    assert [c.viewpoint for c in candidates] == [row[0] for row in STAR_EXPECTED]
    assert [c.view_index for c in candidates] == [row[1] for row in STAR_EXPECTED]
    np.testing.assert_allclose([c.heading for c in candidates], [row[2] for row in STAR_EXPECTED], atol=1e-12)
    np.testing.assert_allclose([c.distance for c in candidates], [row[3] for row in STAR_EXPECTED], atol=1e-12)
    np.testing.assert_allclose([c.elevation for c in candidates], [-TILT, 0, 0, 0, 0, 0, TILT], atol=1e-12)


def test_navigable_relative_heading_facing_north(star) -> None:
    by_name = {c.viewpoint: c for c in navigable(star, "c", heading=0.0)}
    assert by_name["n"].rel_heading == pytest.approx(0.0)
    assert by_name["e"].rel_heading == pytest.approx(HALF_PI)  # +x is to the right of +y
    assert by_name["w"].rel_heading == pytest.approx(-HALF_PI)
    assert by_name["s"].rel_heading == pytest.approx(math.pi)  # (-pi, pi]: behind is +pi


def test_navigable_relative_heading_facing_east(star) -> None:
    by_name = {c.viewpoint: c for c in navigable(star, "c", heading=HALF_PI)}
    assert by_name["e"].rel_heading == pytest.approx(0.0)
    assert by_name["s"].rel_heading == pytest.approx(HALF_PI)
    assert by_name["n"].rel_heading == pytest.approx(-HALF_PI)
    assert by_name["w"].rel_heading == pytest.approx(math.pi)
    # world-frame quantities do not depend on the agent
    assert by_name["e"].heading == pytest.approx(HALF_PI) and by_name["e"].view_index == 15


@pytest.mark.parametrize("heading", [0.0, 1.0, math.pi, 4.0, 2 * math.pi - 0.01])
def test_navigable_order_independent_of_agent_heading(star, heading: float) -> None:
    candidates = navigable(star, "c", heading=heading)
    assert [c.viewpoint for c in candidates] == [row[0] for row in STAR_EXPECTED]
    rel = np.array([c.rel_heading for c in candidates])
    world = np.array([c.heading for c in candidates])
    assert np.all(rel > -math.pi) and np.all(rel <= math.pi)
    np.testing.assert_allclose(np.cos(rel), np.cos(world - heading), atol=1e-12)
    np.testing.assert_allclose(np.sin(rel), np.sin(world - heading), atol=1e-12)


def test_navigable_relative_elevation(star) -> None:
    by_name = {c.viewpoint: c for c in navigable(star, "c", heading=0.0, elevation=30 * DEG)}
    assert by_name["up"].rel_elevation == pytest.approx(TILT - 30 * DEG)
    assert by_name["n"].rel_elevation == pytest.approx(-30 * DEG)
    assert by_name["down"].rel_elevation == pytest.approx(-TILT - 30 * DEG)


def test_navigable_leaf_sees_only_the_hub(star) -> None:
    (only,) = navigable(star, "e", heading=0.0)
    assert only.viewpoint == "c"
    assert only.heading == pytest.approx(3 * HALF_PI) and only.view_index == 21
    assert only.rel_heading == pytest.approx(-HALF_PI)


# ---------------------------------------------------------------------------- features


def test_candidate_features_rows_stop_and_views(star) -> None:
    candidates = navigable(star, "c", heading=HALF_PI)
    views = panorama(STAR, "c")
    dim = views.shape[1]
    feats = candidate_features(views, candidates)
    assert feats.shape == (1 + len(candidates), dim + 128)
    assert feats.dtype == np.float32
    assert STOP == 0
    np.testing.assert_array_equal(feats[0], 0.0)
    np.testing.assert_array_equal(feats[1:, :dim], views[[row[1] for row in STAR_EXPECTED]])
    rel_h = np.array([c.rel_heading for c in candidates])
    rel_e = np.array([c.rel_elevation for c in candidates])
    np.testing.assert_allclose(feats[1:, dim:], orientation_features(rel_h, rel_e), atol=1e-7)
    # "e" is straight ahead: sin 0, cos 1, level
    np.testing.assert_allclose(feats[3, dim : dim + 4], [0.0, 1.0, 0.0, 1.0], atol=1e-6)


def test_candidate_features_without_candidates_is_stop_only() -> None:
    feats = candidate_features(np.ones((36, 7), dtype=np.float32), [])
    assert feats.shape == (1, 7 + 128)
    np.testing.assert_array_equal(feats, 0.0)


@pytest.mark.parametrize("shape", [(35, 4), (36,), (4, 36), (36, 4, 1)])
def test_candidate_features_rejects_bad_shape(star, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"\(36, D\)"):
        candidate_features(np.zeros(shape, dtype=np.float32), navigable(star, "c", 0.0))


def test_panorama_features_relative_to_agent() -> None:
    views = panorama(STAR, "c")
    feats = panorama_features(views, heading=HALF_PI, elevation=0.0)
    assert feats.shape == (36, views.shape[1] + 128)
    np.testing.assert_array_equal(feats[:, : views.shape[1]], views)
    d = views.shape[1]
    # view 3 (heading 90, elevation -30) is straight ahead, one level down
    np.testing.assert_allclose(feats[3, d : d + 4], [0.0, 1.0, -0.5, math.sqrt(3) / 2], atol=1e-6)
    # view 12 + 0 (heading 0, level) is 90 degrees to the left
    np.testing.assert_allclose(feats[12, d : d + 4], [-1.0, 0.0, 0.0, 1.0], atol=1e-6)
