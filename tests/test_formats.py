"""Round trips and error reporting of the VLN file formats in graph_sim.formats."""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from graph_sim.features import FeatureStore, write_features_tsv
from graph_sim.formats import (
    Episode,
    FormatError,
    ViewpointRecord,
    expand_instructions,
    load_connectivity,
    load_connectivity_dir,
    load_episodes,
    load_episodes_many,
    load_submission,
    read_json,
    scan_name_from_path,
    write_connectivity,
    write_episodes,
    write_submission,
)

VIEWS = 36


def assert_names(error: FormatError, file: Path, record: Any, field: str | None) -> None:
    """The error names the file, the record and the field, in its attributes and its message."""
    message = str(error)
    assert str(file) in message
    assert error.file == str(file)
    if record is not None:
        assert f"record {record}" in message
    if field is not None:
        assert error.field == field
        assert f"field '{field}'" in message


# --------------------------------------------------------------------------------------
# Connectivity
# --------------------------------------------------------------------------------------


def make_pose(x: float, y: float, z: float) -> list[float]:
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def connectivity_json(count: int = 3) -> list[dict[str, Any]]:
    """A small line graph a - b - c with integer pose entries, as in the published files."""
    records = []
    for i in range(count):
        neighbours = [abs(i - j) == 1 for j in range(count)]
        records.append(
            {
                "image_id": f"vp{i}",
                "pose": make_pose(float(i), 2.0 * i, 1.5),
                "included": i != count - 1 or count < 3,
                "visible": neighbours,
                "unobstructed": neighbours,
                "height": 1.4 if i else 1,
            }
        )
    return records


def write_raw(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_connectivity_round_trip(tmp_path: Path) -> None:
    source = write_raw(tmp_path / "scanA_connectivity.json", connectivity_json())
    records = load_connectivity(source)
    assert [r.image_id for r in records] == ["vp0", "vp1", "vp2"]
    assert records[2].position == (2.0, 4.0, 1.5)
    assert records[0].unobstructed == (False, True, False)
    assert records[2].included is False
    assert isinstance(records[0].height, float) and records[0].height == 1.0
    assert all(isinstance(v, float) for v in records[0].pose)

    copy = tmp_path / "out" / "scanA_connectivity.json"
    write_connectivity(copy, records)
    assert load_connectivity(copy) == records
    raw = json.loads(copy.read_text())  # standard JSON with the published key order
    assert list(raw[0]) == ["image_id", "pose", "included", "visible", "unobstructed", "height"]
    assert "NaN" not in copy.read_text()


def test_write_connectivity_accepts_numpy_values_and_writes_plain_json(tmp_path: Path) -> None:
    record = ViewpointRecord(
        image_id="a",
        pose=tuple(np.array(make_pose(1, 2, 3), dtype=np.float64)),
        included=np.bool_(True),
        unobstructed=tuple(np.zeros(1, dtype=bool)),
        visible=tuple(np.zeros(1, dtype=bool)),
        height=np.float32(1.5),
    )
    path = tmp_path / "s_connectivity.json"
    write_connectivity(path, [record])
    loaded = load_connectivity(path)[0]
    assert loaded == record
    assert type(loaded.included) is bool and type(loaded.visible[0]) is bool


def test_write_connectivity_rejects_bad_records_and_leaves_no_file(tmp_path: Path) -> None:
    good = load_connectivity(write_raw(tmp_path / "g_connectivity.json", connectivity_json()))
    broken = [good[0], ViewpointRecord("vp1", good[1].pose, True, (True,), good[1].visible, 1.0), good[2]]
    target = tmp_path / "bad_connectivity.json"
    with pytest.raises(FormatError) as caught:
        write_connectivity(target, broken)
    assert_names(caught.value, target, "1 (image_id 'vp1')", "unobstructed")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == [tmp_path / "g_connectivity.json"]


def mutate(index: int, key: str, value: Any) -> Callable[[list[dict[str, Any]]], None]:
    def apply(records: list[dict[str, Any]]) -> None:
        records[index][key] = value

    return apply


def drop(index: int, key: str) -> Callable[[list[dict[str, Any]]], None]:
    def apply(records: list[dict[str, Any]]) -> None:
        del records[index][key]

    return apply


def set_pose_entry(index: int, entry: int, value: Any) -> Callable[[list[dict[str, Any]]], None]:
    def apply(records: list[dict[str, Any]]) -> None:
        records[index]["pose"][entry] = value

    return apply


def transpose_pose(index: int) -> Callable[[list[dict[str, Any]]], None]:
    def apply(records: list[dict[str, Any]]) -> None:
        records[index]["pose"] = np.array(records[index]["pose"]).reshape(4, 4).T.ravel().tolist()

    return apply


CONNECTIVITY_ERRORS = [
    ("image_id not a string", mutate(1, "image_id", 7), "1", "image_id", "expected a string"),
    ("image_id missing", drop(2, "image_id"), "2", "image_id", "missing"),
    ("duplicate image_id", mutate(2, "image_id", "vp0"), "2 (image_id 'vp0')", "image_id", "duplicate of record 0"),
    ("pose too short", mutate(1, "pose", [0.0] * 15), "1 (image_id 'vp1')", "pose", "15 entries"),
    ("pose not a list", mutate(1, "pose", "identity"), "1 (image_id 'vp1')", "pose", "16 numbers"),
    ("pose entry string", set_pose_entry(0, 5, "1"), "0 (image_id 'vp0')", "pose", "entry 5 is not a number"),
    ("pose entry bool", set_pose_entry(0, 5, True), "0 (image_id 'vp0')", "pose", "entry 5 is not a number"),
    ("pose NaN", set_pose_entry(2, 7, math.nan), "2 (image_id 'vp2')", "pose", "entry 7 is not finite"),
    ("pose infinite", set_pose_entry(2, 3, math.inf), "2 (image_id 'vp2')", "pose", "entry 3 is not finite"),
    ("pose column-major", transpose_pose(1), "1 (image_id 'vp1')", "pose", "last row"),
    ("included not bool", mutate(0, "included", 1), "0 (image_id 'vp0')", "included", "true or false"),
    (
        "unobstructed too long",
        mutate(1, "unobstructed", [False] * 4),
        "1 (image_id 'vp1')",
        "unobstructed",
        "4 entries",
    ),
    (
        "unobstructed entry int",
        mutate(1, "unobstructed", [False, 0, True]),
        "1 (image_id 'vp1')",
        "unobstructed",
        "entry 1",
    ),
    ("visible not a list", mutate(2, "visible", None), "2 (image_id 'vp2')", "visible", "list of booleans"),
    ("visible too short", mutate(2, "visible", [True]), "2 (image_id 'vp2')", "visible", "1 entries"),
    ("height string", mutate(0, "height", "1.5"), "0 (image_id 'vp0')", "height", "expected a number"),
    ("height missing", drop(0, "height"), "0 (image_id 'vp0')", "height", "missing"),
]


@pytest.mark.parametrize(
    "change, record, field, problem",
    [case[1:] for case in CONNECTIVITY_ERRORS],
    ids=[case[0] for case in CONNECTIVITY_ERRORS],
)
def test_connectivity_errors_name_file_record_field(
    tmp_path: Path, change: Callable[[list[dict[str, Any]]], None], record: str, field: str, problem: str
) -> None:
    data = connectivity_json()
    change(data)
    path = write_raw(tmp_path / "scanA_connectivity.json", data)  # json writes NaN/Infinity literals
    with pytest.raises(FormatError) as caught:
        load_connectivity(path)
    assert_names(caught.value, path, record, field)
    assert problem in caught.value.problem


def test_connectivity_structure_errors(tmp_path: Path) -> None:
    not_list = write_raw(tmp_path / "a_connectivity.json", {"image_id": "x"})
    with pytest.raises(FormatError, match="expected a JSON list") as caught:
        load_connectivity(not_list)
    assert_names(caught.value, not_list, None, None)

    not_object = write_raw(tmp_path / "b_connectivity.json", [connectivity_json(2)[0], ["vp"]])
    with pytest.raises(FormatError, match="expected a JSON object") as caught:
        load_connectivity(not_object)
    assert caught.value.record == 1


def test_invalid_json_names_file_and_position(tmp_path: Path) -> None:
    path = tmp_path / "c_connectivity.json"
    path.write_text('[\n  {"image_id": "a",\n   "pose": [1, 2,, 3]}\n]\n', encoding="utf-8")
    with pytest.raises(FormatError) as caught:
        load_connectivity(path)
    assert str(path) in str(caught.value)
    assert "line 3, column 18" in str(caught.value)

    binary = tmp_path / "d.json"
    binary.write_bytes(b'["\xff\xfe"]')
    with pytest.raises(FormatError, match="not UTF-8") as caught:
        read_json(binary)
    assert_names(caught.value, binary, None, None)


def test_scan_name_from_path() -> None:
    assert scan_name_from_path("/data/connectivity/17DRP5sb8fy_connectivity.json") == "17DRP5sb8fy"
    for bad in ("17DRP5sb8fy.json", "_connectivity.json", "scan_connectivity.txt"):
        with pytest.raises(FormatError, match="<scan>_connectivity.json") as caught:
            scan_name_from_path(bad)
        assert bad in str(caught.value)


def make_connectivity_dir(directory: Path, scans: list[str]) -> Path:
    directory.mkdir()
    for count, scan in enumerate(scans, start=1):
        write_raw(directory / f"{scan}_connectivity.json", connectivity_json(count))
    return directory


def test_load_connectivity_dir_scan_selection(tmp_path: Path) -> None:
    folder = make_connectivity_dir(tmp_path / "conn", ["zeta", "alpha", "mid"])
    globbed = load_connectivity_dir(folder)
    assert list(globbed) == ["alpha", "mid", "zeta"]
    assert {scan: len(records) for scan, records in globbed.items()} == {"zeta": 1, "alpha": 2, "mid": 3}

    (folder / "scans.txt").write_text("mid\n\nzeta\n", encoding="utf-8")
    assert list(load_connectivity_dir(folder)) == ["mid", "zeta"]
    assert list(load_connectivity_dir(folder, scans=["alpha"])) == ["alpha"]


def test_load_connectivity_dir_errors(tmp_path: Path) -> None:
    folder = make_connectivity_dir(tmp_path / "conn", ["alpha"])
    (folder / "scans.txt").write_text("alpha\nghost\n", encoding="utf-8")
    with pytest.raises(FormatError, match="scans.txt") as caught:
        load_connectivity_dir(folder)
    assert_names(caught.value, folder / "ghost_connectivity.json", None, None)

    with pytest.raises(FormatError) as caught:
        load_connectivity_dir(folder, scans=["nope"])
    assert_names(caught.value, folder / "nope_connectivity.json", None, None)

    (folder / "scans.txt").write_text("alpha\nalpha\n", encoding="utf-8")
    with pytest.raises(FormatError, match="already listed on line 1") as caught:
        load_connectivity_dir(folder)
    assert_names(caught.value, folder / "scans.txt", 2, "scan")

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FormatError, match="no scans.txt"):
        load_connectivity_dir(empty)
    with pytest.raises(FormatError, match="not a directory"):
        load_connectivity_dir(tmp_path / "missing")


# --------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------


def episode_json(path_id: int, **changes: Any) -> dict[str, Any]:
    record = {
        "distance": 7.27,
        "scan": "scanA",
        "path_id": path_id,
        "path": ["vp0", "vp1", "vp2"],
        "heading": 0.053,
        "instructions": ["Walk to the kitchen. ", "Go past the table and stop."],
    }
    record.update(changes)
    return record


def test_episodes_round_trip_keeps_extras(tmp_path: Path) -> None:
    data = [episode_json(5, instr_encodings=[[1, 2], [3]]), episode_json(9, heading=3, distance=0)]
    episodes = load_episodes(write_raw(tmp_path / "R2R_a.json", data))
    first, second = episodes
    assert first.path == ("vp0", "vp1", "vp2") and first.instructions[0] == "Walk to the kitchen. "
    assert first.extras == {"instr_encodings": [[1, 2], [3]]} and second.extras == {}
    assert isinstance(second.heading, float) and second.distance == 0.0

    copy = tmp_path / "R2R_b.json"
    write_episodes(copy, episodes)
    reloaded = load_episodes(copy)
    assert reloaded == episodes
    assert [e.extras for e in reloaded] == [e.extras for e in episodes]
    assert json.loads(copy.read_text())[0]["instr_encodings"] == [[1, 2], [3]]


def test_expand_instructions_uses_r2r_ids(tmp_path: Path) -> None:
    episodes = load_episodes(write_raw(tmp_path / "R2R_a.json", [episode_json(5), episode_json(7, instructions=["x"])]))
    expanded = expand_instructions(episodes)
    assert [item.instr_id for item in expanded] == ["5_0", "5_1", "7_0"]
    assert expanded[1].instruction == "Go past the table and stop."
    assert (expanded[2].path_id, expanded[2].scan, expanded[2].path) == (7, "scanA", ("vp0", "vp1", "vp2"))
    assert expanded[0].heading == 0.053 and expanded[0].distance == 7.27


def test_load_episodes_many_rejects_path_id_in_two_files(tmp_path: Path) -> None:
    train = write_raw(tmp_path / "R2R_train.json", [episode_json(1), episode_json(2)])
    val = write_raw(tmp_path / "R2R_val.json", [episode_json(3)])
    assert [e.path_id for e in load_episodes_many([train, val])] == [1, 2, 3]

    clash = write_raw(tmp_path / "R2R_clash.json", [episode_json(4), episode_json(2)])
    with pytest.raises(FormatError) as caught:
        load_episodes_many([train, clash])
    assert_names(caught.value, clash, "1 (path_id 2)", "path_id")
    assert f"{train}, record 1" in str(caught.value)


EPISODE_ERRORS = [
    ("path_id string", {"path_id": "5"}, "0", "path_id", "expected an integer"),
    ("path_id bool", {"path_id": True}, "0", "path_id", "expected an integer"),
    ("scan missing", {"scan": None}, "0 (path_id 5)", "scan", "expected a string"),
    ("path empty", {"path": []}, "0 (path_id 5)", "path", "at least one"),
    ("path entry not a string", {"path": ["vp0", 3]}, "0 (path_id 5)", "path", "entry 1"),
    ("heading NaN", {"heading": math.nan}, "0 (path_id 5)", "heading", "not finite"),
    ("heading string", {"heading": "0.5"}, "0 (path_id 5)", "heading", "expected a number"),
    ("distance negative", {"distance": -1.0}, "0 (path_id 5)", "distance", "negative"),
    ("instructions empty", {"instructions": []}, "0 (path_id 5)", "instructions", "at least one"),
    ("instruction blank", {"instructions": ["go", "  "]}, "0 (path_id 5)", "instructions", "entry 1"),
    ("instructions a string", {"instructions": "go"}, "0 (path_id 5)", "instructions", "expected a list"),
]


@pytest.mark.parametrize(
    "changes, record, field, problem", [case[1:] for case in EPISODE_ERRORS], ids=[case[0] for case in EPISODE_ERRORS]
)
def test_episode_errors_name_file_record_field(
    tmp_path: Path, changes: dict[str, Any], record: str, field: str, problem: str
) -> None:
    path = write_raw(tmp_path / "R2R_bad.json", [{**episode_json(5), **changes}])
    with pytest.raises(FormatError) as caught:
        load_episodes(path)
    assert_names(caught.value, path, record, field)
    assert problem in caught.value.problem


def test_episode_duplicates_and_missing_keys(tmp_path: Path) -> None:
    duplicate = write_raw(tmp_path / "dup.json", [episode_json(5), episode_json(6), episode_json(5)])
    with pytest.raises(FormatError, match="duplicate of record 0") as caught:
        load_episodes(duplicate)
    assert_names(caught.value, duplicate, "2 (path_id 5)", "path_id")

    record = episode_json(5)
    del record["heading"]
    missing = write_raw(tmp_path / "missing.json", [record])
    with pytest.raises(FormatError, match="missing") as caught:
        load_episodes(missing)
    assert_names(caught.value, missing, "0 (path_id 5)", "heading")


def test_write_episodes_validates(tmp_path: Path) -> None:
    bad = Episode(path_id=1, scan="s", path=(), heading=0.0, distance=1.0, instructions=("go",))
    target = tmp_path / "out.json"
    with pytest.raises(FormatError) as caught:
        write_episodes(target, [bad])
    assert_names(caught.value, target, "0 (path_id 1)", "path")
    assert not target.exists()

    unserialisable = Episode(1, "s", ("a",), 0.0, 1.0, ("go",), extras={"blob": object()})
    with pytest.raises(FormatError, match="standard JSON"):
        write_episodes(target, [unserialisable])
    assert not target.exists()


# --------------------------------------------------------------------------------------
# Submissions
# --------------------------------------------------------------------------------------


def test_submission_round_trip(tmp_path: Path) -> None:
    trajectories = {"5_0": [("vp0", 0.5, 0.0), ("vp1", 1.0, -0.1)], "5_1": [("vp0", np.float32(0.25), 0)]}
    path = tmp_path / "submit.json"
    write_submission(path, trajectories)
    raw = json.loads(path.read_text())
    assert raw[1] == {"instr_id": "5_1", "trajectory": [["vp0", 0.25, 0.0]]}
    loaded = load_submission(path)
    assert list(loaded) == ["5_0", "5_1"]
    assert loaded["5_0"] == [("vp0", 0.5, 0.0), ("vp1", 1.0, -0.1)]
    assert all(isinstance(step, tuple) and isinstance(step[2], float) for steps in loaded.values() for step in steps)


SUBMISSION_ERRORS = [
    ("instr_id not a string", {"instr_id": 5, "trajectory": [["a", 0, 0]]}, "1", "instr_id", "expected a string"),
    ("trajectory missing", {"instr_id": "x"}, "1 (instr_id 'x')", "trajectory", "missing"),
    ("trajectory empty", {"instr_id": "x", "trajectory": []}, "1 (instr_id 'x')", "trajectory", "at least one"),
    ("step too short", {"instr_id": "x", "trajectory": [["a", 0]]}, "1 (instr_id 'x')", "trajectory[0]", "[viewpoint"),
    (
        "heading string",
        {"instr_id": "x", "trajectory": [["a", 0, 0], ["b", "0", 0]]},
        "1 (instr_id 'x')",
        "trajectory[1][1] (heading)",
        "number",
    ),
    (
        "elevation NaN",
        {"instr_id": "x", "trajectory": [["a", 0, math.nan]]},
        "1 (instr_id 'x')",
        "trajectory[0][2] (elevation)",
        "finite",
    ),
    (
        "viewpoint empty",
        {"instr_id": "x", "trajectory": [["", 0, 0]]},
        "1 (instr_id 'x')",
        "trajectory[0][0] (viewpoint)",
        "empty",
    ),
    (
        "duplicate instr_id",
        {"instr_id": "1_0", "trajectory": [["a", 0, 0]]},
        "1 (instr_id '1_0')",
        "instr_id",
        "duplicate of record 0",
    ),
]


@pytest.mark.parametrize(
    "entry, record, field, problem",
    [case[1:] for case in SUBMISSION_ERRORS],
    ids=[case[0] for case in SUBMISSION_ERRORS],
)
def test_submission_errors_name_file_record_field(
    tmp_path: Path, entry: dict[str, Any], record: str, field: str, problem: str
) -> None:
    path = write_raw(tmp_path / "submit.json", [{"instr_id": "1_0", "trajectory": [["a", 0.0, 0.0]]}, entry])
    with pytest.raises(FormatError) as caught:
        load_submission(path)
    assert_names(caught.value, path, record, field)
    assert problem in caught.value.problem


def test_write_submission_validates(tmp_path: Path) -> None:
    target = tmp_path / "submit.json"
    with pytest.raises(FormatError) as caught:
        write_submission(target, {"1_0": [("a", 0.0, 0.0)], "1_1": []})
    assert_names(caught.value, target, "1 (instr_id '1_1')", "trajectory")
    assert not target.exists()


# --------------------------------------------------------------------------------------
# Feature TSV
# --------------------------------------------------------------------------------------

DIM = 8


def panorama(seed: int, dim: int = DIM) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((VIEWS, dim)).astype(np.float32)


def tsv_line(
    scan: str, viewpoint: str, features: np.ndarray | bytes, w: str = "640", h: str = "480", vfov: str = "60"
) -> bytes:
    encoded = features if isinstance(features, bytes) else base64.b64encode(features.astype("<f4").tobytes())
    return b"\t".join([scan.encode(), viewpoint.encode(), w.encode(), h.encode(), vfov.encode(), encoded]) + b"\n"


def write_lines(path: Path, lines: list[bytes]) -> Path:
    path.write_bytes(b"".join(lines))
    return path


@pytest.fixture
def feature_file(tmp_path: Path) -> Path:
    items = [("scanA", f"vp{i}", panorama(i)) for i in range(4)] + [("scanB", "vp0", panorama(10))]
    path = tmp_path / "features.tsv"
    assert write_features_tsv(path, (item for item in items)) == 5
    return path


def test_feature_tsv_round_trip(feature_file: Path) -> None:
    first_line = feature_file.read_bytes().split(b"\n")[0].split(b"\t")
    assert first_line[:5] == [b"scanA", b"vp0", b"640", b"480", b"60"]
    with FeatureStore(feature_file) as store:
        assert store.dim == DIM and len(store) == 5
        assert list(store.keys()) == [("scanA", f"vp{i}") for i in range(4)] + [("scanB", "vp0")]
        assert ("scanB", "vp0") in store and ("scanB", "vp1") not in store
        features = store.get("scanA", "vp2")
        assert features.shape == (VIEWS, DIM) and features.dtype == np.float32
        np.testing.assert_array_equal(features, panorama(2))
        np.testing.assert_array_equal(store.get("scanB", "vp0"), panorama(10))
        assert not features.flags.writeable
        with pytest.raises(KeyError, match="scanB.*vp7"):
            store.get("scanB", "vp7")
    with pytest.raises(ValueError, match="closed"):
        store.get("scanA", "vp1")


def test_feature_tsv_reads_crlf_lines_and_custom_camera(tmp_path: Path) -> None:
    path = tmp_path / "f.tsv"
    write_features_tsv(path, [("s", "a", panorama(1)), ("s", "b", panorama(2))], image_w=320, image_h=240, vfov=45.5)
    assert path.read_bytes().split(b"\t")[2:5] == [b"320", b"240", b"45.5"]
    crlf = write_lines(tmp_path / "crlf.tsv", [line + b"\n" for line in path.read_bytes().splitlines()])
    crlf.write_bytes(crlf.read_bytes().replace(b"\n", b"\r\n"))
    with FeatureStore(crlf) as store:
        np.testing.assert_array_equal(store.get("s", "b"), panorama(2))


def test_feature_store_decodes_only_on_get_and_caches(feature_file: Path, decodes: list[int]) -> None:
    store = FeatureStore(feature_file, cache_size=2)
    assert decodes == []  # the index is built without decoding anything
    store.get("scanA", "vp0")
    store.get("scanA", "vp0")
    assert len(decodes) == 1  # the second get came from the cache
    store.get("scanA", "vp1")
    store.get("scanA", "vp2")  # evicts vp0, the least recently used
    store.get("scanA", "vp1")
    assert len(decodes) == 3
    store.get("scanA", "vp0")
    assert len(decodes) == 4
    store.close()


def test_corrupt_features_fail_only_when_fetched(tmp_path: Path) -> None:
    good = base64.b64encode(panorama(1).tobytes())
    corrupt = b"!" + good[1:]  # same length, so the index accepts it
    nan_values = panorama(2)
    nan_values[4, 3] = np.nan
    with_tab = good[:8] + b"\t" + good[9:]
    path = write_lines(
        tmp_path / "f.tsv",
        [
            tsv_line("s", "ok", panorama(0)),
            tsv_line("s", "corrupt", corrupt),
            tsv_line("s", "nan", nan_values),
            tsv_line("s", "tab", with_tab),
        ],
    )
    with FeatureStore(path) as store:
        np.testing.assert_array_equal(store.get("s", "ok"), panorama(0))
        with pytest.raises(FormatError, match="invalid base64") as caught:
            store.get("s", "corrupt")
        assert_names(caught.value, path, "2 (s/corrupt)", "features")
        with pytest.raises(FormatError, match="non-finite value nan at view 4, index 3") as caught:
            store.get("s", "nan")
        assert_names(caught.value, path, "3 (s/nan)", "features")
        with pytest.raises(FormatError, match="wrong number of columns, 7") as caught:
            store.get("s", "tab")
        assert_names(caught.value, path, "4 (s/tab)", "features")


def test_feature_index_errors_at_open(tmp_path: Path) -> None:
    good = tsv_line("s", "a", panorama(0))
    odd_bytes = base64.b64encode(np.zeros(VIEWS * DIM + 1, dtype="<f4").tobytes())
    cases: list[tuple[str, list[bytes], Any, str | None, str]] = [
        ("too few columns", [good, b"s\tb\t640\t480\t60\n"], 2, "features", "wrong number of columns, 5"),
        ("blank line", [good, b"\n", good], 2, "viewpointId", "wrong number of columns, 1"),
        (
            "extra column",
            [good, tsv_line("s", "b", panorama(1)).rstrip(b"\n") + b"\textra\n"],
            "2 (s/b)",
            "features",
            "wrong number of columns, 7",
        ),
        (
            "image_w not an integer",
            [good, tsv_line("s", "b", panorama(1), w="64.0")],
            "2 (s/b)",
            "image_w",
            "positive integer",
        ),
        ("image_h not a number", [tsv_line("s", "b", panorama(1), h="tall")], "1 (s/b)", "image_h", "positive integer"),
        ("vfov not a number", [tsv_line("s", "b", panorama(1), vfov="wide")], "1 (s/b)", "vfov", "degrees"),
        ("empty viewpoint", [tsv_line("s", "", panorama(1))], 1, "viewpointId", "empty"),
        (
            "base64 length",
            [good, tsv_line("s", "b", base64.b64encode(panorama(1).tobytes())[:-1])],
            "2 (s/b)",
            "features",
            "multiple of 4",
        ),
        ("bytes not whole views", [tsv_line("s", "b", odd_bytes)], "1 (s/b)", "features", "not a multiple of 144"),
        ("inconsistent D", [good, tsv_line("s", "b", panorama(1, dim=DIM + 1))], "2 (s/b)", "features", "line 1 has 8"),
        (
            "duplicate key",
            [good, tsv_line("t", "a", panorama(1)), good],
            "3 (s/a)",
            "viewpointId",
            "duplicate of line 1",
        ),
    ]
    for name, lines, record, field, problem in cases:
        path = write_lines(tmp_path / f"{name.replace(' ', '_')}.tsv", lines)
        with pytest.raises(FormatError) as caught:
            FeatureStore(path)
        assert problem in caught.value.problem, name
        assert_names(caught.value, path, record, field)

    empty = write_lines(tmp_path / "empty.tsv", [])
    with pytest.raises(FormatError, match="empty file"):
        FeatureStore(empty)


def test_write_features_tsv_errors_leave_no_file(tmp_path: Path) -> None:
    target = tmp_path / "f.tsv"
    nan_values = panorama(1)
    nan_values[0, 0] = np.inf
    cases: list[tuple[list[Any], int, str, str]] = [
        ([("s", "a", panorama(0)), ("s", "b", np.zeros((12, DIM)))], 1, "features", "expected shape"),
        ([("s", "a", panorama(0)), ("s", "b", panorama(1, dim=DIM * 2))], 1, "features", "D = 16"),
        ([("s", "a", nan_values)], 0, "features", "non-finite"),
        ([("s", "a\tb", panorama(0))], 0, "viewpointId", "without tabs"),
        ([("s", "a", panorama(0)), ("s", "a", panorama(1))], 1, "viewpointId", "duplicate"),
        ([("s", "a", np.full((VIEWS, DIM), 1e300))], 0, "features", "non-finite"),
    ]
    for items, record, field, problem in cases:
        with pytest.raises(FormatError) as caught:
            write_features_tsv(target, items)
        assert problem in caught.value.problem
        assert_names(caught.value, target, record, field)
        assert list(tmp_path.iterdir()) == []
    with pytest.raises(FormatError) as caught:
        write_features_tsv(target, [], image_w=0)
    assert caught.value.field == "image_w"
