"""The ROS-free half of the topic contract (selfmon_ros.messages), on hand-made scans."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fixtures import CORRIDOR, STAR, feature_source, instruction, make_world
from graph_sim.env import BatchEnv
from graph_sim.panorama import ORIENTATION_DIM, navigable
from selfmon_ros import episode_messages, messages, monitor_messages
from selfmon_ros.episode_messages import episode_result_json, parse_episode_result, status_line
from selfmon_ros.messages import (
    STOP_NAME,
    TOPIC_CHOSEN_VIEWPOINT,
    TOPIC_EPISODE_RESULT,
    TOPIC_NAVIGABLE,
    TOPIC_OBSERVATION,
    ArrayDimension,
    MessageError,
    check_navigable,
    flatten_features,
    make_key,
    navigable_fields,
    pair,
    parse_choice,
    parse_key,
    unflatten_features,
)

KEY = "7_2/3"


@pytest.fixture(scope="module")
def world():
    return make_world()


@pytest.fixture
def star_observation(world):
    """The hub of the star layout: several candidates around the agent."""
    env = BatchEnv(world, feature_source)
    return env.reset([instruction(STAR, ("c", "n"), instr_id="7_2")])[0]


def navigable_values(count: int = 3) -> dict:
    return {
        "key": KEY,
        "names": [STOP_NAME] + [f"vp{i}" for i in range(1, count)],
        "position": [0.0] + [0.5] * (count - 1),
        "velocity": [0.0] * count,
        "effort": [0.0] + [2.0] * (count - 1),
    }


# ------------------------------------------------------------------------------------ key


def test_key_round_trips_and_splits_at_the_last_separator() -> None:
    assert make_key("7_2", 3) == KEY
    assert parse_key(KEY, TOPIC_NAVIGABLE, "header.frame_id") == ("7_2", 3)
    assert parse_key(make_key("house/7_2", 0), TOPIC_NAVIGABLE, "header.frame_id") == ("house/7_2", 0)


@pytest.mark.parametrize("bad_key", ["7_2", "7_2/", "/3", "7_2/-1", "7_2/x", "7_2/\u0663", ""])
def test_malformed_key_names_topic_and_field(bad_key: str) -> None:
    with pytest.raises(MessageError, match=r"topic /navigable, field 'header.frame_id': expected '<instr_id>/<step>'"):
        parse_key(bad_key, TOPIC_NAVIGABLE, "header.frame_id")


@pytest.mark.parametrize(("instr_id", "step"), [("", 0), (" 7_2", 0), ("7_2", -1), ("7_2", True), ("7_2", 1.0)])
def test_make_key_rejects_bad_parts(instr_id: str, step: object) -> None:
    with pytest.raises(ValueError):
        make_key(instr_id, step)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ /navigable


def test_navigable_fields_follow_the_candidates_with_stop_first(world, star_observation) -> None:
    candidates = navigable(world[STAR], "c", 0.0)
    fields = navigable_fields(KEY, candidates)
    assert fields.names == (STOP_NAME, *(c.viewpoint for c in candidates))
    assert fields.viewpoints == tuple(c.viewpoint for c in candidates)
    np.testing.assert_array_equal(fields.actions.rel_headings, [0.0] + [c.rel_heading for c in candidates])
    np.testing.assert_array_equal(fields.actions.rel_elevations, [0.0] + [c.rel_elevation for c in candidates])
    np.testing.assert_array_equal(fields.actions.distances, [0.0] + [c.distance for c in candidates])
    assert len(fields.names) == star_observation.action_count


def test_navigable_without_candidates_is_stop_alone() -> None:
    fields = navigable_fields(KEY, [])
    assert fields.names == (STOP_NAME,) and fields.actions.rel_headings.tolist() == [0.0]


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("velocity", [0.0, 0.1], "field 'velocity': has 2 entries, expected 3"),
        ("effort", [0.0, 1.0, 2.0, 3.0], "field 'effort': has 4 entries, expected 3"),
        ("position", [0.0, math.nan, 0.1], "field 'position': entry 1 is not finite: nan"),
        ("effort", [0.0, 1.0, math.inf], "field 'effort': entry 2 is not finite: inf"),
        ("velocity", [0.0, -math.inf, 0.0], "field 'velocity': entry 1 is not finite: -inf"),
        ("position", [0.0, 4.0, 0.0], "field 'position': entry 1 = 4.0 rad is outside (-pi, pi]"),
        ("position", [0.0, -math.pi, 0.0], "outside (-pi, pi]"),
        ("effort", [0.0, -1.0, 2.0], "field 'effort': entry 1 is a negative distance"),
        ("position", [0.2, 0.5, 0.5], "field 'position': entry 0 (STOP) must be 0"),
        ("names", ["vp1", "vp2", STOP_NAME], "field 'name': entry 0 must be 'STOP'"),
        ("names", [STOP_NAME, "vp1", "vp1"], "field 'name': viewpoint 'vp1' appears more than once"),
        ("names", [STOP_NAME, "vp1", " "], "field 'name': entry 2 is not a viewpoint id"),
        ("key", "7_2", "field 'header.frame_id'"),
    ],
)
def test_bad_navigable_values_are_named_by_topic_field_and_key(field: str, value: object, problem: str) -> None:
    values = navigable_values()
    values[field] = value
    with pytest.raises(MessageError) as raised:
        check_navigable(values["key"], values["names"], values["position"], values["velocity"], values["effort"])
    assert str(raised.value).startswith("topic /navigable")
    assert problem in str(raised.value)
    if field != "key":
        assert f"key {KEY!r}" in str(raised.value)


# ----------------------------------------------------------------------------- /observation


def test_features_flatten_row_major_and_unflatten_exactly(star_observation) -> None:
    features = star_observation.features
    rows, columns = features.shape
    fields = flatten_features(KEY, features)
    assert fields.key == KEY
    assert fields.dims == (ArrayDimension(KEY, rows, rows * columns), ArrayDimension("feature", columns, columns))
    assert fields.data.dtype == np.float32 and fields.data.shape == (rows * columns,)
    np.testing.assert_array_equal(fields.data[columns : 2 * columns], features[1])  # row-major: row 1 after row 0
    key, matrix = unflatten_features(fields.dims, fields.data)
    assert key == KEY
    np.testing.assert_array_equal(matrix, features)
    assert columns == 4 + ORIENTATION_DIM  # fixtures' D = 4, plus the 128 orientation values


@pytest.mark.parametrize("bad_value", [math.nan, math.inf, -math.inf])
def test_non_finite_features_are_refused_naming_row_and_column(star_observation, bad_value: float) -> None:
    features = star_observation.features.copy()
    features[2, 5] = bad_value
    with pytest.raises(
        MessageError, match=r"topic /observation, key '7_2/3', field 'data': value at row 2, column 5 is not finite"
    ):
        flatten_features(KEY, features)
    fields = flatten_features(KEY, star_observation.features)
    corrupted = fields.data.copy()
    corrupted[2 * features.shape[1] + 5] = bad_value
    with pytest.raises(MessageError, match="row 2, column 5 is not finite"):
        unflatten_features(fields.dims, corrupted)


def test_stop_row_must_be_zeros(star_observation) -> None:
    features = star_observation.features.copy()
    features[0, 0] = 1.0
    with pytest.raises(MessageError, match=r"field 'data': row 0 \(STOP\) must be all zeros"):
        flatten_features(KEY, features)


@pytest.mark.parametrize("shape", [(0, 4), (3,), (2, 0), (1, 2, 3)])
def test_flatten_needs_a_non_empty_matrix(shape: tuple[int, ...]) -> None:
    with pytest.raises(MessageError, match=r"field 'data': expected a non-empty \(K \+ 1\) x F matrix"):
        flatten_features(KEY, np.zeros(shape, dtype=np.float32))


def test_unflatten_checks_every_layout_field(star_observation) -> None:
    fields = flatten_features(KEY, star_observation.features)
    rows_dim, feature_dim = fields.dims
    rows, columns = rows_dim.size, feature_dim.size
    cases = [
        ((rows_dim,), fields.data, 0, "field 'layout.dim': expected 2 dimensions"),
        ((rows_dim, feature_dim, feature_dim), fields.data, 0, "expected 2 dimensions"),
        ((ArrayDimension("7_2", rows, rows * columns), feature_dim), fields.data, 0, "field 'layout.dim[0].label'"),
        ((rows_dim, ArrayDimension("image", columns, columns)), fields.data, 0, "field 'layout.dim[1].label'"),
        ((rows_dim, ArrayDimension("feature", columns, columns + 1)), fields.data, 0, "field 'layout.dim[1].stride'"),
        ((ArrayDimension(KEY, rows, rows), feature_dim), fields.data, 0, "field 'layout.dim[0].stride'"),
        (fields.dims, fields.data[:-1], 0, f"field 'data': has {rows * columns - 1} values, layout says"),
        (fields.dims, np.concatenate([fields.data, [0.0]]), 0, f"has {rows * columns + 1} values"),
        (fields.dims, fields.data, 4, "field 'layout.data_offset': expected 0"),
    ]
    for dims, data, offset, problem in cases:
        with pytest.raises(MessageError) as raised:
            unflatten_features(dims, data, offset)
        assert str(raised.value).startswith(f"topic {TOPIC_OBSERVATION}")
        assert problem in str(raised.value), (problem, str(raised.value))


def test_the_two_halves_must_agree(world, star_observation) -> None:
    fields = navigable_fields(KEY, star_observation.candidates)
    pair(fields, KEY, star_observation.features)
    with pytest.raises(MessageError, match="key differs from /navigable's '7_2/3'"):
        pair(fields, "7_2/4", star_observation.features)
    with pytest.raises(MessageError, match=r"field 'layout.dim\[0\].size': .* rows, but /navigable names"):
        pair(fields, KEY, star_observation.features[:-1])


def test_corridor_features_reach_the_matrix_unchanged(world) -> None:
    env = BatchEnv(world, feature_source)
    observation = env.reset([instruction(CORRIDOR, ("a0", "a1", "a2"))])[0]
    fields = flatten_features(KEY, observation.features)
    _, matrix = unflatten_features(fields.dims, fields.data)
    assert matrix.dtype == np.float32
    np.testing.assert_array_equal(matrix, observation.features)


# ------------------------------------------------------------------------ /chosen_viewpoint


def test_choice_is_one_token_with_surrounding_blanks_removed_under_the_step_key() -> None:
    assert parse_choice(KEY, "abc123") == messages.Choice(KEY, "abc123")
    assert parse_choice(KEY, "  STOP\n").viewpoint == STOP_NAME


@pytest.mark.parametrize(
    ("key", "text", "field", "problem"),
    [
        (KEY, "", "value", "empty"),
        (KEY, " \t\n", "value", "empty"),
        (KEY, "two words", "value", "expected one viewpoint id or 'STOP', got 'two words'"),
        (KEY, "a\x00b", "value", "expected one viewpoint id"),
        (KEY, "x" * (messages.MAX_VIEWPOINT_ID_LENGTH + 1), "value", "longer than any viewpoint id"),
        (KEY, 42, "value", "expected a string, got int"),
        ("7_2", "STOP", "key", "expected '<instr_id>/<step>'"),
        ("", "STOP", "key", "expected '<instr_id>/<step>'"),
        (None, "STOP", "key", "expected a string, got NoneType"),
        ("k" * 100_000 + "/1", "STOP", "key", "longer than any step key"),
    ],
)
def test_malformed_choices_are_refused(key: object, text: object, field: str, problem: str) -> None:
    with pytest.raises(MessageError) as raised:
        parse_choice(key, text)
    assert str(raised.value).startswith(f"topic {TOPIC_CHOSEN_VIEWPOINT}, ")
    assert f"field '{field}'" in str(raised.value) and problem in str(raised.value)
    assert len(str(raised.value)) < 600  # outside text is quoted, never whole


def test_outside_text_is_quoted_to_200_characters_with_its_length() -> None:
    assert messages.quote("short") == "'short'"
    quoted = messages.quote("x" * 1_000_000)
    assert quoted.startswith("'" + "x" * 200 + "'...") and "(1000000 characters)" in quoted
    with pytest.raises(MessageError) as raised:
        messages.parse_key("y" * 50_000, "/navigable", "header.frame_id")
    assert len(str(raised.value)) < 400 and "50000 characters" in str(raised.value)


def test_announcements_and_instructions_are_bounded() -> None:
    announced = episode_messages.check_announcement("7_2", "walk to the kitchen", 100)
    assert announced == episode_messages.EpisodeAnnouncement("7_2", "walk to the kitchen")
    for key, value, problem in [
        ("", "go", "field 'key'"),
        (" 7_2", "go", "field 'key'"),
        ("7_2", "  ", "empty instruction"),
        ("7_2", "x" * 101, "101 characters"),
    ]:
        with pytest.raises(MessageError, match=problem):
            episode_messages.check_announcement(key, value, 100)
    with pytest.raises(MessageError, match="topic /instruction, field 'data': 2000 characters, more than the limit"):
        episode_messages.check_instruction("w" * 2000, 1000)


def test_limits_refuse_oversized_steps_before_reading_them() -> None:
    limits = messages.Limits(max_candidates=4, max_feature_values=8, max_instruction_characters=10)
    limits.check_observation_size(KEY, 5, 8, 40)
    with pytest.raises(MessageError, match="5 candidate rows, more than max_candidates = 4"):
        limits.check_observation_size(KEY, 6, 8, 48)
    with pytest.raises(MessageError, match="9 values per row, more than max_feature_values = 8"):
        limits.check_observation_size(KEY, 2, 9, 18)
    with pytest.raises(MessageError, match="more than \\(max_candidates \\+ 1\\) x max_feature_values"):
        limits.check_observation_size(KEY, 2, 8, 10_000_000)
    with pytest.raises(MessageError, match="field 'name': 5 candidates, more than max_candidates = 4"):
        limits.check_navigable_size(KEY, 6)
    with pytest.raises(ValueError, match="parameter 'max_candidates' must be >= 1"):
        messages.Limits(max_candidates=0)


def test_keyed_progress_and_sim_identity_round_trip() -> None:
    fields = monitor_messages.progress_keyed_fields(KEY, 0.25)
    assert monitor_messages.check_progress_keyed(fields.dims, fields.data) == (KEY, 0.25)
    with pytest.raises(MessageError, match="expected a finite value in \\[0, 1\\]"):
        monitor_messages.progress_keyed_fields(KEY, 1.5)
    text = episode_messages.identity_json("host:1:ab", "host", 1, "R2R_x.json")
    assert episode_messages.parse_identity(text)["id"] == "host:1:ab"
    with pytest.raises(MessageError, match="topic /sim_identity"):
        episode_messages.parse_identity("{}")


# -------------------------------------------------------------------------- /episode_result


TRAJECTORY = [("a0", 0.0, 0.0), ("a1", 0.0, 0.0), ("a2", 0.0, 0.0)]


def test_episode_result_round_trips_and_omits_metrics_without_a_reference() -> None:
    text = episode_result_json(
        "7_2", CORRIDOR, TRAJECTORY, episode_messages.STATUS_STOPPED, {"success": True, "spl": 0.5}
    )
    result = parse_episode_result(text)
    assert result == {
        "instr_id": "7_2",
        "scan": CORRIDOR,
        "trajectory": [list(step) for step in TRAJECTORY],
        "status": "stopped",
        "metrics": {"success": 1.0, "spl": 0.5},
    }
    free = parse_episode_result(
        episode_result_json("free_1", CORRIDOR, TRAJECTORY[:1], episode_messages.STATUS_TIMEOUT)
    )
    assert "metrics" not in free


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"status": "crashed"}, "field 'status': expected one of"),
        ({"trajectory": []}, "field 'trajectory': expected a non-empty list"),
        ({"trajectory": [["a0", 0.0]]}, "field 'trajectory': entry 0 is not [viewpoint, heading, elevation]"),
        ({"trajectory": [["a0", "north", 0.0]]}, "entry 0 is not [viewpoint, heading, elevation]"),
        ({"metrics": {"spl": "high"}}, "field 'metrics.spl': expected a finite number"),
        ({"metrics": {"spl": True}}, "field 'metrics.spl'"),
        ({"scan": ""}, "field 'scan': expected a non-empty string"),
    ],
)
def test_bad_episode_results_are_refused(change: dict, problem: str) -> None:
    result = {"instr_id": "7_2", "scan": CORRIDOR, "trajectory": [["a0", 0.0, 0.0]], "status": "stopped"}
    result.update(change)
    with pytest.raises(MessageError) as raised:
        parse_episode_result(json.dumps(result))
    assert str(raised.value).startswith(f"topic {TOPIC_EPISODE_RESULT}, field ")
    assert problem in str(raised.value)


def test_episode_result_json_refuses_non_finite_metrics_and_bad_text() -> None:
    with pytest.raises(MessageError, match=r"field 'metrics.nav_error': expected a finite number, got nan"):
        episode_result_json("7_2", CORRIDOR, TRAJECTORY, episode_messages.STATUS_STOPPED, {"nav_error": math.nan})
    with pytest.raises(MessageError, match="field 'data': invalid JSON at character 0"):
        parse_episode_result("not json")
    with pytest.raises(MessageError, match="field 'instr_id': missing"):
        parse_episode_result(json.dumps({"scan": CORRIDOR}))


# ------------------------------------------------------------------------ /sim_status, QoS


def test_status_line_starts_with_its_event() -> None:
    line = status_line(episode_messages.EVENT_REJECTED, KEY, "viewpoint 'x' is not navigable")
    assert line == "rejected 7_2/3: viewpoint 'x' is not navigable"
    with pytest.raises(ValueError, match="unknown status event"):
        status_line("exploded", KEY, "no")


def test_qos_table_matches_the_topic_design() -> None:
    expected = {
        "/instruction": ("reliable", "volatile", 10),
        "/episode_instruction": ("reliable", "transient_local", 256),  # the sim's writer: concurrent_episodes
        "/sim_identity": ("reliable", "transient_local", 1),
        "/navigable": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/observation": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/chosen_viewpoint": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/progress": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/progress_keyed": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/text_attention": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/episode_result": ("reliable", "transient_local", 512),
        "/sim_status": ("reliable", "volatile", 10),
        "/house_markers": ("reliable", "transient_local", 1),
        "/agent_pose": ("reliable", "transient_local", 32),  # one stamped pose per step: none overwritten unread
        "/agent_path": ("reliable", "transient_local", 1),
        "/candidate_markers": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/goal_pose": ("reliable", "volatile", 32),  # two steps of each of 16 concurrent episodes
        "/diagnostics": ("reliable", "volatile", 10),
        "/odom": ("reliable", "volatile", 10),
        "/panorama_views": ("reliable", "volatile", 72),
        **dict.fromkeys(messages.BATCH_TOPICS, ("reliable", "volatile", 4)),  # one batch in flight at a time
    }
    assert {t: (q.reliability, q.durability, q.depth) for t, q in messages.TOPIC_QOS.items()} == expected


# ------------------------------------------------------------ /progress, /text_attention


def test_text_attention_is_one_weight_per_token_under_the_step_key() -> None:
    weights = np.array([0.1, 0.6, 0.3], dtype=np.float32)
    fields = monitor_messages.text_attention_fields(KEY, weights)
    assert fields.key == KEY and fields.dims == (ArrayDimension(KEY, 3, 3),)
    key, back = monitor_messages.check_text_attention(fields.dims, fields.data)
    assert key == KEY
    np.testing.assert_array_equal(back, weights)


@pytest.mark.parametrize(
    ("weights", "problem"),
    [
        ([], "empty: expected one weight per instruction token"),
        ([0.5, math.nan, 0.5], "entry 1 is not a finite non-negative weight: nan"),
        ([1.5, -0.5], "entry 1 is not a finite non-negative weight: -0.5"),
        ([0.5, 0.4], "weights sum to 0.900000, expected 1"),
    ],
)
def test_bad_text_attention_is_refused(weights: list[float], problem: str) -> None:
    with pytest.raises(MessageError) as raised:
        monitor_messages.text_attention_fields(KEY, weights)
    assert str(raised.value).startswith("topic /text_attention, key '7_2/3', field 'data': ")
    assert problem in str(raised.value)
    with pytest.raises(MessageError, match=r"field 'layout.dim\[0\]': size/stride 3/3 but 2 values"):
        monitor_messages.check_text_attention([ArrayDimension(KEY, 3, 3)], [0.5, 0.5])


@pytest.mark.parametrize(
    ("value", "ok"),
    [
        (0.25, True),
        (-1.0, True),
        (1.0, True),
        (1.5, False),
        (math.nan, False),
        (math.inf, False),
        (True, False),
        ("0.5", False),
    ],
)
def test_progress_is_a_finite_value_in_minus_one_to_one(value: object, ok: bool) -> None:
    if ok:
        assert monitor_messages.check_progress(value) == value
    else:
        with pytest.raises(MessageError, match="topic /progress, field 'data': expected"):
            monitor_messages.check_progress(value)


# ---------------------------------------------------------------------- msg_docs pages

TOPIC_TYPES = {
    "/instruction": ("std_msgs/msg/String", {"data"}),
    "/navigable": ("sensor_msgs/msg/JointState", {"header", "name", "position", "velocity", "effort"}),
    "/observation": ("std_msgs/msg/Float32MultiArray", {"layout", "data"}),
    "/chosen_viewpoint": ("diagnostic_msgs/msg/KeyValue", {"key", "value"}),
    "/episode_instruction": ("diagnostic_msgs/msg/KeyValue", {"key", "value"}),
    "/sim_identity": ("std_msgs/msg/String", {"data"}),
    "/progress": ("std_msgs/msg/Float32", {"data"}),
    "/progress_keyed": ("std_msgs/msg/Float32MultiArray", {"layout", "data"}),
    "/text_attention": ("std_msgs/msg/Float32MultiArray", {"layout", "data"}),
    "/episode_result": ("std_msgs/msg/String", {"data"}),
    "/sim_status": ("std_msgs/msg/String", {"data"}),
    "/house_markers": ("visualization_msgs/msg/MarkerArray", {"markers"}),
    "/agent_pose": ("geometry_msgs/msg/PoseStamped", {"header", "pose"}),
    "/agent_path": ("nav_msgs/msg/Path", {"header", "poses"}),
    "/candidate_markers": ("visualization_msgs/msg/MarkerArray", {"markers"}),
    "/goal_pose": ("geometry_msgs/msg/PoseStamped", {"header", "pose"}),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", {"header", "status"}),
    "/odom": ("nav_msgs/msg/Odometry", {"header", "child_frame_id", "pose", "twist"}),
    "/panorama_views": (
        "sensor_msgs/msg/Image",
        {"header", "height", "width", "encoding", "is_bigendian", "step", "data"},
    ),
    "/navigable_batch": ("diagnostic_msgs/msg/DiagnosticStatus", {"level", "name", "message", "hardware_id", "values"}),
    "/observation_batch": (
        "sensor_msgs/msg/PointCloud2",
        {"header", "height", "width", "fields", "is_bigendian", "point_step", "row_step", "data", "is_dense"},
    ),
    "/chosen_batch": ("diagnostic_msgs/msg/DiagnosticStatus", {"level", "name", "message", "hardware_id", "values"}),
    "/progress_batch": ("sensor_msgs/msg/JointState", {"header", "name", "position", "velocity", "effort"}),
}


def _yaml_samples(page: str) -> list[dict]:
    import yaml

    blocks = page.split("```yaml\n")[1:]
    return [doc for block in blocks for doc in yaml.safe_load_all(block.split("```")[0]) if doc is not None]


@pytest.mark.parametrize("topic", sorted(messages.TOPIC_QOS))
def test_every_topic_has_a_page_with_type_qos_conventions_and_an_echo_sample(repo_root, topic: str) -> None:
    page = (repo_root / "msg_docs" / f"{topic.strip('/')}.md").read_text(encoding="utf-8")
    type_name, fields = TOPIC_TYPES[topic]
    qos = messages.TOPIC_QOS[topic]
    assert page.startswith(f"# `{topic}`")
    assert f"`{type_name}`" in page
    assert f"keep last {qos.depth}" in page and qos.durability.replace("_", "-") in page
    assert "](conventions.md)" in page
    samples = _yaml_samples(page)
    assert samples, "no ros2 topic echo sample"
    for sample in samples:
        assert set(sample) == fields
    if topic == TOPIC_EPISODE_RESULT:
        for sample in samples:
            parse_episode_result(sample["data"])
    if topic == TOPIC_NAVIGABLE:
        sample = samples[0]
        check_navigable(
            sample["header"]["frame_id"], sample["name"], sample["position"], sample["velocity"], sample["effort"]
        )


def test_only_unscored_topics_may_be_left_out_of_a_recording() -> None:
    assert messages.check_unrecorded(list(messages.UNSCORED_TOPICS), "x") == messages.UNSCORED_TOPICS
    for scored in (messages.TOPIC_EPISODE_RESULT, messages.TOPIC_PROGRESS_KEYED, "/no_such_topic"):
        with pytest.raises(ValueError, match=f"parameter 'unrecorded_topics': '{scored}' cannot be left out"):
            messages.check_unrecorded([scored], "parameter 'unrecorded_topics'")
