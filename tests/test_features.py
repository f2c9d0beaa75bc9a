"""Tests for graph_sim.features: the geometry, orientation and file feature sources.

The geometry features are checked field by field against values worked out by hand for
one viewpoint of a small layout ("tower") whose ``visible`` and ``unobstructed`` flags
deliberately differ: a neighbour navigable only through the other record's flag and not
flagged visible, viewpoints visible but not navigable, one neither, a stair 2 m up and
an excluded viewpoint flagged everywhere.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import fixtures
from fixtures import CAMERA_HEIGHT, CORRIDOR, DEADEND, STAR, layout_records, panorama, write_dataset
from graph_sim import formats
from graph_sim.dataset import FEATURES_FILE, DatasetPaths
from graph_sim.features import (
    GEOMETRY_DIM,
    GEOMETRY_FIELDS,
    SOURCE_DIMS,
    ComputedFeatures,
    FeatureSpec,
    FeatureStore,
    feature_spec,
    geometry_features,
    geometry_panoramas,
    orientation_features,
)
from graph_sim.formats import FormatError, ViewpointRecord
from graph_sim.panorama import N_VIEWS, ORIENTATION_DIM, candidate_features, navigable
from graph_sim.panorama import orientation_features as orientation_code
from graph_sim.world import Scan

FIELD = {name: k for k, (name, _) in enumerate(GEOMETRY_FIELDS)}
PER_VIEW = [name for name, _ in GEOMETRY_FIELDS[:14]]
PANORAMA_WIDE = [name for name, _ in GEOMETRY_FIELDS[14:]]

# ---------------------------------------------------------------------------- the tower layout
#
# Seen from the hub h at the origin:
#   n     (0, 1.5,  0)   heading 0, level (view 12), 1.5 m: visible, not navigable
#   n2    (0, 4,  0.5)   view 12, sqrt(16.25) m, 0.5 m up: navigable only through n2's own
#                        unobstructed flag, and not flagged visible by h
#   n3    (0, 8, -1.0)   view 12 (elevation -7 deg), sqrt(65) m, 1 m down: visible only
#   stair (3, 0,  2.0)   heading 90 deg, elevation +34 deg (view 27), sqrt(13) m: navigable
#   w     (-2, 0,   0)   view 21: neither visible nor navigable (behind a wall), sees nothing
#   x     (0, 3,    0)   excluded, yet flagged visible and unobstructed both ways with h
TOWER = "tower"
TOWER_POSITIONS = {
    "h": (0.0, 0.0, 0.0),
    "n": (0.0, 1.5, 0.0),
    "n2": (0.0, 4.0, 0.5),
    "n3": (0.0, 8.0, -1.0),
    "stair": (3.0, 0.0, 2.0),
    "w": (-2.0, 0.0, 0.0),
    "x": (0.0, 3.0, 0.0),
}
TOWER_VISIBLE = {
    "h": {"n", "n3", "stair", "x"},
    "n": {"h"},
    "n2": set(),
    "n3": {"h"},
    "stair": {"h"},
    "w": set(),
    "x": {"h"},
}
TOWER_UNOBSTRUCTED = {"h": {"stair", "x"}, "n": set(), "n2": {"h"}, "n3": set(), "stair": {"h"}, "w": set(), "x": {"h"}}
TOWER_EXCLUDED = {"x"}
VIEW_AHEAD, VIEW_STAIR, VIEW_WALL = 12, 27, 21


def viewpoint_record(
    image_id: str,
    position: tuple[float, float, float],
    names: list[str],
    visible: set[str],
    unobstructed: set[str],
    included: bool = True,
) -> ViewpointRecord:
    """A record whose visible and unobstructed flags are set independently."""
    x, y, z = position
    pose = (1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0)
    return ViewpointRecord(
        image_id,
        pose,
        included,
        tuple(n in unobstructed for n in names),
        tuple(n in visible for n in names),
        CAMERA_HEIGHT,
    )


def tower_records() -> list[ViewpointRecord]:
    names = list(TOWER_POSITIONS)
    return [
        viewpoint_record(
            name,
            TOWER_POSITIONS[name],
            names,
            TOWER_VISIBLE[name],
            TOWER_UNOBSTRUCTED[name],
            name not in TOWER_EXCLUDED,
        )
        for name in names
    ]


def write_tower(directory: Path) -> Path:
    formats.write_connectivity(formats.connectivity_path(directory, TOWER), tower_records())
    return directory


def panorama_wide_values() -> dict[str, float]:
    """h sees n, n2, n3 and stair; walks to n2 and stair; 6 included viewpoints; lowest is n3 (z = -1)."""
    return {
        "panorama_visible": math.log1p(4),
        "panorama_navigable": math.log1p(2),
        "visible_fraction": 4 / 5,
        "floor_level": (0.0 - -1.0) / 3,
    }


def expected_hub_views() -> dict[int, dict[str, float]]:
    """Every geometry field of h's two non-empty views, by hand."""
    d_n, d_n2, d_n3, d_stair = 1.5, math.sqrt(16.25), math.sqrt(65.0), math.sqrt(13.0)
    ahead = {
        "has_visible": 1.0,
        "visible_count": math.log1p(3),
        "nearest_visible": d_n / 10,
        "farthest_visible": d_n3 / 10,
        "mean_visible": (d_n + d_n2 + d_n3) / 3 / 10,
        "near_count": math.log1p(1),  # n, 1.5 m
        "middle_count": math.log1p(1),  # n2, 4.03 m
        "far_count": math.log1p(1),  # n3, 8.06 m
        "mean_rise": (0.0 + 0.5 - 1.0) / 3 / 3,
        "above_fraction": 0.0,  # n2 is 0.5 m up: under the 0.8 m threshold
        "below_fraction": 1 / 3,  # n3, 1 m down
        "navigable_count": math.log1p(1),  # n2 only
        "nearest_navigable": d_n2 / 10,  # not n, which is nearer but not navigable
        "navigable_rise": 0.5 / 3,
    }
    stair = {
        "has_visible": 1.0,
        "visible_count": math.log1p(1),
        "nearest_visible": d_stair / 10,
        "farthest_visible": d_stair / 10,
        "mean_visible": d_stair / 10,
        "near_count": 0.0,
        "middle_count": math.log1p(1),
        "far_count": 0.0,
        "mean_rise": 2.0 / 3,
        "above_fraction": 1.0,
        "below_fraction": 0.0,
        "navigable_count": math.log1p(1),
        "nearest_navigable": d_stair / 10,
        "navigable_rise": 2.0 / 3,
    }
    wide = panorama_wide_values()
    return {VIEW_AHEAD: {**ahead, **wide}, VIEW_STAIR: {**stair, **wide}}


# ---------------------------------------------------------------------------- geometry


def test_field_table_matches_the_dimension() -> None:
    assert GEOMETRY_DIM == len(GEOMETRY_FIELDS) == 18 == SOURCE_DIMS["geometry"]
    assert len(FIELD) == GEOMETRY_DIM  # names are unique


def test_every_geometry_field_of_a_viewpoint_matches_hand_computed_values() -> None:
    panoramas = geometry_panoramas(TOWER, tower_records())
    hub = panoramas[(TOWER, "h")]
    assert hub.shape == (N_VIEWS, GEOMETRY_DIM) and hub.dtype == np.float32
    for view, fields in expected_hub_views().items():
        assert set(fields) == set(FIELD)
        for name, value in fields.items():
            assert hub[view, FIELD[name]] == pytest.approx(value, abs=1e-6), (view, name)


def test_empty_views_hold_zeros_and_panorama_fields_repeat_in_every_view() -> None:
    panoramas = geometry_panoramas(TOWER, tower_records())
    hub = panoramas[(TOWER, "h")]
    wide = panorama_wide_values()
    for view in range(N_VIEWS):
        for name in PANORAMA_WIDE:
            assert hub[view, FIELD[name]] == pytest.approx(wide[name], abs=1e-6), (view, name)
        if view not in (VIEW_AHEAD, VIEW_STAIR):
            assert not hub[view, : len(PER_VIEW)].any(), view  # includes the wall view of w
    assert not hub[VIEW_WALL, : len(PER_VIEW)].any()
    # w sees nothing and walks nowhere: only its floor level (same floor as h) is non-zero.
    expected = np.zeros((N_VIEWS, GEOMETRY_DIM), dtype=np.float32)
    expected[:, FIELD["floor_level"]] = 1 / 3
    np.testing.assert_allclose(panoramas[(TOWER, "w")], expected, atol=1e-6)


def test_excluded_viewpoints_count_nowhere_and_get_no_panorama() -> None:
    records = tower_records()
    panoramas = geometry_panoramas(TOWER, records)
    assert set(panoramas) == {(TOWER, name) for name in TOWER_POSITIONS if name not in TOWER_EXCLUDED}
    # Dropping x altogether changes nothing for anyone: it was never counted.
    names = [name for name in TOWER_POSITIONS if name not in TOWER_EXCLUDED]
    without = geometry_panoramas(
        TOWER,
        [
            viewpoint_record(name, TOWER_POSITIONS[name], names, TOWER_VISIBLE[name], TOWER_UNOBSTRUCTED[name])
            for name in names
        ],
    )
    assert without.keys() == panoramas.keys()
    for key, value in panoramas.items():
        np.testing.assert_array_equal(value, without[key], err_msg=str(key))
    # Including x instead puts a fourth visible viewpoint into h's view ahead.
    with_x = geometry_panoramas(
        TOWER,
        [
            r if r.image_id != "x" else ViewpointRecord(r.image_id, r.pose, True, r.unobstructed, r.visible, r.height)
            for r in records
        ],
    )
    assert with_x[(TOWER, "h")][VIEW_AHEAD, FIELD["visible_count"]] == pytest.approx(math.log1p(4))


def test_no_included_viewpoint_gives_no_panoramas() -> None:
    records = [ViewpointRecord(r.image_id, r.pose, False, r.unobstructed, r.visible, r.height) for r in tower_records()]
    assert geometry_panoramas(TOWER, records) == {}


@pytest.mark.parametrize("scan", [TOWER, STAR, CORRIDOR, DEADEND])
def test_navigable_neighbours_lie_in_the_view_the_candidates_use(scan: str) -> None:
    """Each view's navigable count and nearest distance agree with graph_sim.panorama.navigable()."""
    records = tower_records() if scan == TOWER else layout_records(scan)
    world_scan = Scan.from_records(scan, records)
    panoramas = geometry_panoramas(scan, records)
    checked = 0
    for viewpoint in world_scan.viewpoints:
        features = panoramas[(scan, viewpoint)]
        candidates = navigable(world_scan, viewpoint, heading=1.0)
        for view in range(N_VIEWS):
            here = [c for c in candidates if c.view_index == view]
            assert features[view, FIELD["navigable_count"]] == pytest.approx(math.log1p(len(here))), (viewpoint, view)
            nearest = min((c.distance for c in here), default=0.0)
            assert features[view, FIELD["nearest_navigable"]] == pytest.approx(nearest / 10, abs=1e-6)
            if here:
                assert features[view, FIELD["has_visible"]] == 1.0
        checked += len(candidates)
        assert features[0, FIELD["panorama_navigable"]] == pytest.approx(math.log1p(len(candidates)))
    assert checked > 0


def test_a_visible_list_of_the_wrong_length_is_a_format_error() -> None:
    records = tower_records()
    records[2] = ViewpointRecord(
        records[2].image_id, records[2].pose, True, records[2].unobstructed, records[2].visible[:-1], records[2].height
    )
    expected = r"a/tower_connectivity\.json, record n2, field 'visible'.*\(7\), got 6"
    with pytest.raises(FormatError, match=expected) as err:
        geometry_panoramas(TOWER, records, source="a/tower_connectivity.json")
    assert err.value.field == "visible" and err.value.record == "n2"
    with pytest.raises(FormatError, match=r"^tower_connectivity\.json, record n2, field 'visible'"):
        geometry_panoramas(TOWER, records)  # no source: the scan's file name


def test_a_written_file_with_a_short_visible_list_names_the_file(tmp_path: Path) -> None:
    path = formats.connectivity_path(write_tower(tmp_path), TOWER)
    data = json.loads(path.read_text())
    data[0]["visible"] = data[0]["visible"][:3]
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match=re.escape(f"{path}, record 0 (image_id 'h'), field 'visible'")):
        geometry_features(tmp_path, [TOWER])


def test_geometry_features_of_a_dataset_dir_equal_the_panoramas_of_each_scan(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "data", {}, scans=(CORRIDOR, DEADEND, STAR))
    write_tower(root / "connectivity")
    scans = [CORRIDOR, DEADEND, STAR, TOWER]
    computed = geometry_features(root / "connectivity", scans + [STAR])  # repeats are harmless
    expected: dict = {}
    for scan in scans:
        expected.update(geometry_panoramas(scan, tower_records() if scan == TOWER else layout_records(scan)))
    assert computed.keys() == expected.keys()
    for key, value in expected.items():
        np.testing.assert_array_equal(computed[key], value, err_msg=str(key))
    deadend = {(DEADEND, v) for v in fixtures.DEADEND_POSITIONS}
    assert set(geometry_features(root / "connectivity", [DEADEND])) == deadend


# ---------------------------------------------------------------------------- orientation


def test_orientation_source_gives_empty_panoramas_and_candidates_carry_the_code_alone(tmp_path: Path) -> None:
    panoramas = orientation_features(write_tower(tmp_path), [TOWER])
    assert set(panoramas) == {(TOWER, n) for n in TOWER_POSITIONS if n not in TOWER_EXCLUDED}
    scan = Scan.from_records(TOWER, tower_records())
    for (_, viewpoint), view in panoramas.items():
        assert view.shape == (N_VIEWS, 0) and view.dtype == np.float32
        candidates = navigable(scan, viewpoint, heading=0.7, elevation=0.1)
        features = candidate_features(view, candidates)
        assert features.shape == (1 + len(candidates), ORIENTATION_DIM) == (1 + len(candidates), 128)
        assert not features[0].any()  # STOP
        code = orientation_code(
            np.array([c.rel_heading for c in candidates]), np.array([c.rel_elevation for c in candidates])
        )
        np.testing.assert_array_equal(features[1:], code.reshape(len(candidates), ORIENTATION_DIM))
    assert len(navigable(scan, "h", 0.0)) == 2  # the check above covered real candidates


# ---------------------------------------------------------------------------- choosing a source


def test_unknown_source_names_the_choices() -> None:
    choices = "tsv, synthetic, geometry, orientation"
    with pytest.raises(ValueError, match=rf"unknown feature source 'resnet'; choose one of {choices}"):
        FeatureSpec("resnet")


def test_a_file_source_without_a_path_is_an_error() -> None:
    with pytest.raises(FileNotFoundError, match=r"'tsv' needs a features TSV \(--features FILE\)"):
        FeatureSpec("tsv")
    with pytest.raises(FileNotFoundError, match=r"'tsv' needs a features TSV"):
        feature_spec("tsv", None)
    with pytest.raises(FileNotFoundError, match=r"--feature-source geometry or orientation"):
        feature_spec(None, None)  # nothing named, nothing found


def test_a_computed_source_refuses_an_explicit_features_file() -> None:
    for source in ("geometry", "orientation"):
        with pytest.raises(ValueError, match=rf"--features feats\.tsv is not read by --feature-source {source}"):
            feature_spec(source, Path("feats.tsv"))
        # A default (e.g. a dataset's own features.tsv) is simply not used.
        assert feature_spec(source, None, default_tsv=Path("features.tsv")) == FeatureSpec(source)


def test_feature_spec_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SELFMON_DATA_DIR", str(tmp_path / "world"))
    assert feature_spec("synthetic", None) == FeatureSpec("synthetic", tmp_path / "world" / FEATURES_FILE)
    assert feature_spec("synthetic", Path("mine.tsv")) == FeatureSpec("synthetic", Path("mine.tsv"))
    assert feature_spec(None, None, default_tsv=Path("d/features.tsv")) == FeatureSpec("tsv", Path("d/features.tsv"))
    assert feature_spec(None, Path("x.tsv"), default_tsv=Path("d/features.tsv")) == FeatureSpec("tsv", Path("x.tsv"))
    assert feature_spec("tsv", None, default_tsv=Path("d/features.tsv")) == FeatureSpec("tsv", Path("d/features.tsv"))
    assert FeatureSpec("geometry").label == "geometry features"
    missing = FeatureSpec("tsv", tmp_path / "none.tsv")
    with pytest.raises(FileNotFoundError, match=r"features file not found: .*none\.tsv"):
        missing.load(tmp_path, [])


def test_computed_features_read_like_a_feature_store(tmp_path: Path) -> None:
    connectivity = write_tower(tmp_path)
    with FeatureSpec("geometry").open(connectivity, [TOWER]) as store:
        assert isinstance(store, ComputedFeatures)
        assert store.dim == GEOMETRY_DIM and store.path == "geometry features"
        assert len(store) == 6 and (TOWER, "h") in store and (TOWER, "x") not in store
        np.testing.assert_array_equal(store.get(TOWER, "h"), geometry_panoramas(TOWER, tower_records())[(TOWER, "h")])
        with pytest.raises(KeyError, match=r"no geometry features for scan 'tower', viewpoint 'x'"):
            store.get(TOWER, "x")
    orientation = FeatureSpec("orientation").open(connectivity, [TOWER])
    assert orientation.dim == 0 and orientation.get(TOWER, "w").shape == (N_VIEWS, 0)
    with pytest.raises(KeyError, match=r"orientation features"):
        orientation.get("elsewhere", "h")


def test_tsv_source_opens_a_feature_store_with_the_fixture_panoramas(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "data", {})
    spec = FeatureSpec("tsv", root / FEATURES_FILE)
    with spec.open(root / "connectivity", [CORRIDOR]) as store:
        assert isinstance(store, FeatureStore)
        assert store.dim == fixtures.FEATURE_DIM
        keys = sorted(store.keys())
        assert keys == sorted((scan, v) for scan in (CORRIDOR, DEADEND) for v in fixtures.LAYOUTS[scan][0])
        for scan, viewpoint in keys:
            np.testing.assert_array_equal(store.get(scan, viewpoint), panorama(scan, viewpoint))
    loaded = spec.load(root / "connectivity", [DEADEND])  # in memory: only the scans asked for
    assert set(loaded) == {(DEADEND, v) for v in fixtures.DEADEND_POSITIONS}
    for (scan, viewpoint), value in loaded.items():
        np.testing.assert_array_equal(value, panorama(scan, viewpoint))


def test_dataset_paths_open_a_computed_source_for_the_episodes_scans(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "data", {"val": [fixtures.episode(1, DEADEND, ["b0", "b1"])]})
    paths = DatasetPaths(root / "connectivity", (root / "R2R_val.json",), root / FEATURES_FILE)
    episodes = paths.load_episodes()
    # A checkpoint's computed source wins over the dataset's own features.tsv...
    store = paths.open_features(episodes, default_source="geometry")
    assert isinstance(store, ComputedFeatures)
    assert set(store.keys()) == {(DEADEND, v) for v in fixtures.DEADEND_POSITIONS}
    # ...while without one the file is read.
    with paths.open_features(episodes) as features:
        assert isinstance(features, FeatureStore)
    # Naming a computed source together with a file is refused, as on the command line.
    with pytest.raises(ValueError, match=r"is not read by --feature-source orientation"):
        DatasetPaths(root / "connectivity", (), root / FEATURES_FILE, "orientation").feature_spec()
