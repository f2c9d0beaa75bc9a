"""Tests for graph_sim.world on small hand-made scans (no real data needed)."""

from __future__ import annotations

import math
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

import fixtures
from fixtures import CAMERA_HEIGHT, make_record
from graph_sim import formats, world
from graph_sim.formats import FormatError, ViewpointRecord
from graph_sim.world import Scan, World, default_cache_dir, elevation_between, heading_between, wrap_angle


def make_records(
    positions: dict[str, tuple[float, float, float]],
    flagged: list[tuple[str, str]],
    excluded: frozenset[str] = frozenset(),
) -> list[ViewpointRecord]:
    """Records in dict order; ``flagged`` pairs (i, j) set ``unobstructed[i][j]`` only."""
    return fixtures.make_records(positions, flagged, excluded, symmetric=False)


# An L: a -2- b -2- c -3- d -3- e along +y then +x, plus the chord a-d (length 5).
# "x" is excluded although flagged unobstructed to a; "z" is included but isolated.
L_POSITIONS = {
    "a": (0.0, 0.0, 0.0),
    "b": (0.0, 2.0, 0.0),
    "x": (1.0, 1.0, 0.0),
    "c": (0.0, 4.0, 0.0),
    "d": (3.0, 4.0, 0.0),
    "e": (6.0, 4.0, 0.0),
    "z": (10.0, 10.0, 0.0),
}
# c -> d is flagged in one direction only: either direction makes the edge.
L_FLAGS = [
    ("a", "b"),
    ("b", "a"),
    ("b", "c"),
    ("c", "b"),
    ("c", "d"),
    ("d", "e"),
    ("e", "d"),
    ("a", "d"),
    ("d", "a"),
    ("a", "x"),
    ("x", "a"),
]


@pytest.fixture
def l_scan() -> Scan:
    return Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})))


def edge_set(scan: Scan) -> set[frozenset[str]]:
    return {frozenset((scan.viewpoints[i], scan.viewpoints[j])) for i, j in scan.edges}


# --------------------------------------------------------------------------- structure


def test_nodes_keep_record_order_and_drop_excluded(l_scan: Scan) -> None:
    assert l_scan.viewpoints == ("a", "b", "c", "d", "e", "z")
    assert l_scan.index == {"a": 0, "b": 1, "c": 2, "d": 3, "e": 4, "z": 5}
    assert l_scan.excluded == frozenset({"x"})
    assert not l_scan.has("x") and l_scan.has("z")
    np.testing.assert_array_equal(l_scan.positions[3], [3.0, 4.0, 0.0])
    np.testing.assert_array_equal(l_scan.heights, np.full(6, CAMERA_HEIGHT))


def test_edges_use_either_direction_and_ignore_excluded(l_scan: Scan) -> None:
    expected = {frozenset(p) for p in [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("a", "d")]}
    assert edge_set(l_scan) == expected
    assert l_scan.neighbors("a") == ("b", "d")
    assert l_scan.neighbors("d") == ("a", "c", "e")
    assert l_scan.neighbors("z") == ()
    assert l_scan.is_neighbor("c", "d") and l_scan.is_neighbor("d", "c")
    assert not l_scan.is_neighbor("a", "c") and not l_scan.is_neighbor("a", "a")
    assert [list(row) for row in l_scan.neighbor_index] == [[1, 3], [0, 2], [1, 3], [0, 2, 4], [3], []]
    np.testing.assert_array_equal(l_scan.neighbor_idx(3), [0, 2, 4])


def test_networkx_graph_has_positions_and_weights(l_scan: Scan) -> None:
    graph = l_scan.graph
    assert list(graph.nodes) == list(l_scan.viewpoints)
    assert graph.number_of_edges() == 5
    assert graph.nodes["e"]["position"] == (6.0, 4.0, 0.0)
    assert graph["a"]["d"]["weight"] == pytest.approx(5.0)
    assert graph["c"]["d"]["weight"] == pytest.approx(3.0)


# --------------------------------------------------------------------------- shortest paths


def test_distances_match_hand_values(l_scan: Scan) -> None:
    assert l_scan.distance("a", "a") == 0.0
    assert l_scan.distance("a", "c") == pytest.approx(4.0)
    assert l_scan.distance("a", "d") == pytest.approx(5.0)  # chord beats a-b-c-d (7)
    assert l_scan.distance("a", "e") == pytest.approx(8.0)
    assert l_scan.distance("b", "d") == pytest.approx(5.0)  # b-c-d beats b-a-d (7)
    assert l_scan.distance("e", "b") == pytest.approx(8.0)
    assert l_scan.distance("a", "z") == math.inf
    assert l_scan.distances.dtype == np.float64
    np.testing.assert_array_equal(l_scan.distances, l_scan.distances.T)


def test_next_hop_and_shortest_path(l_scan: Scan) -> None:
    assert l_scan.next_hop.dtype == np.int32
    np.testing.assert_array_equal(np.diag(l_scan.next_hop), np.arange(6))
    assert l_scan.next_step("a", "e") == "d"
    assert l_scan.next_step("e", "a") == "d"
    assert l_scan.next_step("b", "d") == "c"
    assert l_scan.next_step("c", "c") == "c"
    assert l_scan.next_hop[0, 5] == -1 and l_scan.next_hop[5, 0] == -1
    assert l_scan.shortest_path("a", "e") == ["a", "d", "e"]
    assert l_scan.shortest_path("b", "e") == ["b", "c", "d", "e"]
    assert l_scan.shortest_path("z", "z") == ["z"]
    with pytest.raises(ValueError, match="unreachable"):
        l_scan.shortest_path("a", "z")
    with pytest.raises(ValueError, match="unreachable"):
        l_scan.next_step("z", "a")


def test_every_shortest_path_has_the_tabled_length(l_scan: Scan) -> None:
    reachable = l_scan.viewpoints[:5]
    for a in reachable:
        for b in reachable:
            path = l_scan.shortest_path(a, b)
            assert path[0] == a and path[-1] == b
            assert l_scan.path_length(path) == pytest.approx(l_scan.distance(a, b))


def test_path_length_sums_edges_and_rejects_jumps(l_scan: Scan) -> None:
    assert l_scan.path_length(["a", "b", "c", "d"]) == pytest.approx(7.0)
    assert l_scan.path_length(["a", "a", "b"]) == pytest.approx(2.0)  # staying put is free
    assert l_scan.path_length(["c"]) == 0.0
    assert l_scan.path_length([]) == 0.0
    with pytest.raises(ValueError, match=r"step 1 from 'b' to 'd'"):
        l_scan.path_length(["a", "b", "d"])
    with pytest.raises(KeyError, match="nowhere"):
        l_scan.path_length(["nowhere"])


def test_zero_length_edge_is_still_an_edge() -> None:
    positions = {"p": (0.0, 0.0, 0.0), "q": (0.0, 0.0, 0.0), "r": (1.0, 0.0, 0.0)}
    scan = Scan.from_records("twin", make_records(positions, [("p", "q"), ("q", "r")]))
    assert scan.distance("p", "q") == 0.0
    assert scan.distance("p", "r") == pytest.approx(1.0)
    assert scan.shortest_path("p", "r") == ["p", "q", "r"]
    assert scan.path_length(["p", "q"]) == 0.0


def test_scan_without_included_viewpoints_is_empty(tmp_path: Path) -> None:
    records = make_records({"p": (0, 0, 0), "q": (1, 0, 0)}, [("p", "q")], excluded=frozenset({"p", "q"}))
    scan = Scan.from_records("hollow", records, cache_dir=tmp_path)
    assert len(scan) == 0 and scan.distances.shape == (0, 0) and scan.neighbor_index == ()
    assert scan.excluded == frozenset({"p", "q"})
    assert Scan.from_records("hollow", records, cache_dir=tmp_path).next_hop.shape == (0, 0)


def test_distances_agree_with_networkx_on_random_graph() -> None:
    rng = np.random.default_rng(7)
    count = 70
    coordinates = rng.uniform(0.0, 10.0, size=(count, 3))
    coordinates[:, 2] *= 0.1  # flat-ish floors, like a building
    close = np.linalg.norm(coordinates[:, None] - coordinates[None], axis=2) < 2.0
    keep = np.triu(close, k=1) & (rng.random((count, count)) < 0.7)
    names = [f"v{i:03d}" for i in range(count)]
    flags = keep | keep.T
    records = [make_record(names[i], tuple(coordinates[i]), flags[i].tolist()) for i in range(count)]
    scan = Scan.from_records("random", records)

    reference = nx.Graph()
    reference.add_nodes_from(names)
    for i, j in zip(*np.nonzero(keep), strict=False):
        reference.add_edge(names[i], names[j], weight=float(np.linalg.norm(coordinates[i] - coordinates[j])))
    assert edge_set(scan) == {frozenset(edge) for edge in reference.edges}
    assert nx.number_connected_components(reference) > 1  # unreachable pairs are exercised
    expected = np.full((count, count), np.inf)
    for source, lengths in nx.all_pairs_dijkstra_path_length(reference):
        for target, length in lengths.items():
            expected[scan.index[source], scan.index[target]] = length
    np.testing.assert_allclose(scan.distances, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(scan.next_hop == -1, np.isinf(expected))
    for i, j in zip(*np.nonzero(np.isfinite(expected)), strict=False):
        path = scan.shortest_path(names[i], names[j])
        assert scan.path_length(path) == pytest.approx(expected[i, j], abs=1e-9)
    # The neighbour lists, built without scipy, are the sparse adjacency's rows exactly.
    for mine, csr in ((scan.neighbor_indptr, scan.adjacency.indptr), (scan.neighbor_indices, scan.adjacency.indices)):
        assert mine.dtype == csr.dtype
        np.testing.assert_array_equal(mine, csr)


# --------------------------------------------------------------------------- errors


def test_unknown_and_excluded_viewpoints_raise_key_error_naming_scan(l_scan: Scan) -> None:
    with pytest.raises(KeyError, match=r"unknown viewpoint 'nope' in scan 'lscan'"):
        l_scan.distance("a", "nope")
    with pytest.raises(KeyError, match=r"'x' of scan 'lscan' is excluded"):
        l_scan.neighbors("x")
    for call in (l_scan.next_step, l_scan.shortest_path, l_scan.is_neighbor):
        with pytest.raises(KeyError, match="lscan"):
            call("nope", "a")


def test_bad_records_raise_format_error_naming_record_and_field() -> None:
    good = make_records({"a": (0, 0, 0), "b": (1, 0, 0)}, [("a", "b")])
    short = ViewpointRecord("b", good[1].pose, True, (False,), (False,), CAMERA_HEIGHT)
    with pytest.raises(FormatError, match=r"s_connectivity.json, record b, field 'unobstructed'"):
        Scan.from_records("s", [good[0], short])
    with pytest.raises(FormatError, match=r"record a, field 'image_id'.*duplicate"):
        Scan.from_records("s", [good[0], good[0]])
    bad_pose = ViewpointRecord("b", good[1].pose[:12], True, (False, False), (False, False), CAMERA_HEIGHT)
    with pytest.raises(FormatError, match=r"my.json, record b, field 'pose'"):
        Scan.from_records("s", [good[0], bad_pose], source="my.json")
    nan_pose = ViewpointRecord("b", (math.nan,) * 16, True, (False, False), (False, False), CAMERA_HEIGHT)
    with pytest.raises(FormatError, match=r"record b, field 'pose'.*not finite"):
        Scan.from_records("s", [good[0], nan_pose])


# --------------------------------------------------------------------------- angles


def test_heading_follows_matterport_convention() -> None:
    origin = (0.0, 0.0, 0.0)
    assert heading_between(origin, (0.0, 1.0, 0.0)) == pytest.approx(0.0)
    assert heading_between(origin, (1.0, 0.0, 0.0)) == pytest.approx(math.pi / 2)
    assert heading_between(origin, (0.0, -1.0, 0.0)) == pytest.approx(math.pi)
    assert heading_between(origin, (-1.0, 0.0, 0.0)) == pytest.approx(3 * math.pi / 2)
    assert heading_between((1.0, 1.0, 0.0), (2.0, 2.0, 5.0)) == pytest.approx(math.pi / 4)
    assert isinstance(heading_between(origin, (1.0, 0.0, 0.0)), float)
    tiny_left = heading_between(origin, (-1e-300, 1.0, 0.0))
    assert 0.0 <= tiny_left < 2 * math.pi


def test_heading_and_elevation_vectorise() -> None:
    targets = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(heading_between(np.zeros(3), targets), [0.0, math.pi / 2, math.pi, 3 * math.pi / 2])
    climbs = np.array([[1.0, 0.0, 1.0], [0.0, 2.0, -2.0], [0.0, 0.0, 3.0]])
    np.testing.assert_allclose(elevation_between(np.zeros((3, 3)), climbs), [math.pi / 4, -math.pi / 4, math.pi / 2])
    with pytest.raises(ValueError, match="size 3"):
        heading_between(np.zeros(2), np.ones(2))


def test_elevation_positive_up() -> None:
    assert elevation_between((0, 0, 0), (0, 1, 1)) == pytest.approx(math.pi / 4)
    assert elevation_between((0, 0, 1), (0, 1, 0)) == pytest.approx(-math.pi / 4)
    assert elevation_between((0, 0, 0), (3, 4, 0)) == 0.0


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_angle(4 * math.pi + 0.1) == pytest.approx(0.1)
    assert wrap_angle(0.0) == 0.0
    values = np.linspace(-20.0, 20.0, 1001)
    wrapped = wrap_angle(values)
    assert np.all(wrapped > -math.pi) and np.all(wrapped <= math.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(values), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(values), atol=1e-12)


# --------------------------------------------------------------------------- cache


def _forbid_solver(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("tables should have come from the cache")

    monkeypatch.setattr(world, "_solve_all_pairs", fail)


def test_cache_round_trip_reads_file_instead_of_solving(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    records = make_records(L_POSITIONS, L_FLAGS, frozenset({"x"}))
    first = Scan.from_records("lscan", records, cache_dir=tmp_path)
    (cached,) = tmp_path.glob("*.npz")
    assert cached.name.startswith("lscan-") and len(cached.stem) == len("lscan-") + 16
    written = cached.stat().st_mtime_ns

    _forbid_solver(monkeypatch)
    second = Scan.from_records("lscan", records, cache_dir=tmp_path)
    np.testing.assert_array_equal(second.distances, first.distances)
    np.testing.assert_array_equal(second.next_hop, first.next_hop)
    assert second.distances.dtype == np.float64 and second.next_hop.dtype == np.int32
    assert cached.stat().st_mtime_ns == written
    assert list(tmp_path.iterdir()) == [cached]  # no temporary files left behind
    assert cached.stat().st_mode & 0o777 == world.CACHE_FILE_MODE


def test_cache_key_changes_with_content(tmp_path: Path) -> None:
    Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})), cache_dir=tmp_path)
    moved = dict(L_POSITIONS, e=(7.0, 4.0, 0.0))
    scan = Scan.from_records("lscan", make_records(moved, L_FLAGS, frozenset({"x"})), cache_dir=tmp_path)
    assert scan.distance("a", "e") == pytest.approx(9.0)
    rewired = Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS[:-4], frozenset({"x"})), cache_dir=tmp_path)
    assert rewired.distance("a", "e") == pytest.approx(10.0)
    assert len(list(tmp_path.glob("lscan-*.npz"))) == 3


def test_cache_file_of_another_graph_is_not_trusted(tmp_path: Path) -> None:
    """Same size, right file name, wrong content (e.g. a copied file): the digest decides."""
    records = make_records(L_POSITIONS, L_FLAGS, frozenset({"x"}))
    reference = Scan.from_records("lscan", records, cache_dir=tmp_path)
    (cached,) = tmp_path.glob("*.npz")
    impostor_dir = tmp_path / "impostor"
    moved = dict(L_POSITIONS, e=(7.0, 4.0, 0.0))
    Scan.from_records("lscan", make_records(moved, L_FLAGS, frozenset({"x"})), cache_dir=impostor_dir)
    (impostor,) = impostor_dir.glob("*.npz")
    cached.write_bytes(impostor.read_bytes())

    reread = Scan.from_records("lscan", records, cache_dir=tmp_path)
    assert reread.distance("a", "e") == pytest.approx(8.0)
    np.testing.assert_array_equal(reread.distances, reference.distances)


@pytest.mark.parametrize(
    "damage",
    [
        lambda path: path.write_bytes(b"not a zip file at all"),
        lambda path: path.write_bytes(path.read_bytes()[:40]),
        lambda path: np.savez(
            path, digest=np.array("0" * 64), distances=np.zeros((2, 2)), next_hop=np.zeros((2, 2), np.int32)
        ),
        lambda path: np.savez(path, unrelated=np.arange(3)),
    ],
    ids=["garbage", "truncated", "wrong-content", "missing-arrays"],
)
def test_corrupt_cache_is_ignored_and_rewritten(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage) -> None:
    records = make_records(L_POSITIONS, L_FLAGS, frozenset({"x"}))
    reference = Scan.from_records("lscan", records, cache_dir=tmp_path)
    (cached,) = tmp_path.glob("*.npz")
    damage(cached)

    recovered = Scan.from_records("lscan", records, cache_dir=tmp_path)
    np.testing.assert_array_equal(recovered.distances, reference.distances)

    _forbid_solver(monkeypatch)  # the rewritten file must now be a valid cache
    reread = Scan.from_records("lscan", records, cache_dir=tmp_path)
    np.testing.assert_array_equal(reread.next_hop, reference.next_hop)


def test_unwritable_cache_dir_does_not_crash(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache directory should be")
    scan = Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})), cache_dir=blocker / "sub")
    assert scan.distance("a", "e") == pytest.approx(8.0)


def test_no_cache_dir_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(world.CACHE_DIR_ENV, str(tmp_path))
    Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})), cache_dir=None)
    assert list(tmp_path.iterdir()) == []


def test_default_cache_dir_honours_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(world.CACHE_DIR_ENV, str(tmp_path / "graphs"))
    assert default_cache_dir() == tmp_path / "graphs"
    Scan.from_records("lscan", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})), cache_dir=world.DEFAULT_CACHE)
    assert len(list((tmp_path / "graphs").glob("lscan-*.npz"))) == 1
    monkeypatch.delenv(world.CACHE_DIR_ENV)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / ".cache" / "selfmon_ros" / "graphs"


# --------------------------------------------------------------------------- World


def test_world_mapping_and_distance_fn(l_scan: Scan) -> None:
    other = Scan.from_records("other", make_records({"p": (0, 0, 0), "q": (0, 0, 2)}, [("p", "q")]))
    world_model = World({"lscan": l_scan, "other": other})
    assert len(world_model) == 2 and list(world_model) == ["lscan", "other"]
    assert "other" in world_model and "missing" not in world_model
    assert world_model["other"] is other
    assert world_model.distance_fn("lscan")("a", "e") == pytest.approx(8.0)
    assert world_model.distance_fn("other")("p", "q") == pytest.approx(2.0)
    assert world_model.viewpoint_count == 8 and world_model.edge_count == 6
    with pytest.raises(KeyError, match=r"unknown scan 'missing' \(2 scans known\)"):
        world_model["missing"]
    with pytest.raises(KeyError):
        world_model.distance_fn("missing")


def test_world_from_connectivity_dir_reads_files(tmp_path: Path) -> None:
    data = tmp_path / "connectivity"
    data.mkdir()
    formats.write_connectivity(data / "lscan_connectivity.json", make_records(L_POSITIONS, L_FLAGS, frozenset({"x"})))
    other = make_records({"p": (0, 0, 0), "q": (0, 3, 4)}, [("p", "q")])
    formats.write_connectivity(data / "other_connectivity.json", other)
    cache = tmp_path / "cache"

    both = World.from_connectivity_dir(data, cache_dir=cache)
    assert sorted(both) == ["lscan", "other"]
    assert both["lscan"].distance("b", "e") == pytest.approx(8.0)
    assert both["lscan"].excluded == frozenset({"x"})
    assert both["other"].distance("q", "p") == pytest.approx(5.0)
    assert len(list(cache.glob("*.npz"))) == 2

    only = World.from_connectivity_dir(data, ["other"], cache_dir=None)
    assert list(only) == ["other"]
