"""Step batches without ROS (selfmon_ros.batch_messages): the rows of several steps and their checks."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures import CORRIDOR, STAR, feature_source, instruction, make_world
from graph_sim.env import BatchEnv
from graph_sim.panorama import ActionSet
from selfmon_ros import batch_messages
from selfmon_ros.batch_messages import StepBatch, check_cloud_layout, parse_answers, split_batch
from selfmon_ros.messages import STOP_NAME, TOPIC_CHOSEN_BATCH, Choice, Limits, MessageError

LIMITS = Limits()


@pytest.fixture(scope="module")
def steps() -> tuple[tuple[str, ActionSet], ...]:
    """Two steps of two episodes: the star's hub (several candidates) and a corridor's end."""
    env = BatchEnv(make_world(), feature_source)
    star = env.reset([instruction(STAR, ("c", "n"), instr_id="7_2")])[0]
    corridor = env.reset([instruction(CORRIDOR, ("a0", "a1", "a2"), instr_id="8_0")])[0]
    return tuple(
        (key, ActionSet.from_candidates(o.candidates, o.features)) for key, o in (("7_2/0", star), ("8_0/0", corridor))
    )


def test_a_batch_splits_back_into_its_steps_exactly(steps) -> None:
    labels, table = StepBatch("1@sim", steps).rows()
    assert len(labels) == len(table) == sum(len(a.names) for _, a in steps)
    back = split_batch("1@sim", labels, table, LIMITS)
    assert [key for key, _ in back] == [key for key, _ in steps]
    for (_, sent), (_, got) in zip(steps, back, strict=True):
        assert got.names == sent.names
        for column in ("rel_headings", "rel_elevations", "distances"):
            np.testing.assert_array_equal(getattr(got, column), getattr(sent, column))  # float64, not rounded
        assert got.features.dtype == np.float32
        np.testing.assert_array_equal(got.features, sent.features)


def test_a_bad_step_is_refused_alone_and_a_broken_structure_refuses_the_batch(steps) -> None:
    labels, table = StepBatch("1@sim", steps).rows()
    first = len(steps[0][1].names)
    duplicated = list(labels)
    duplicated[1] = (labels[1][0], labels[2][1])  # two rows of the first step name one viewpoint
    back = split_batch("1@sim", duplicated, table, LIMITS)
    assert isinstance(back[0][1], MessageError) and "appears more than once" in str(back[0][1])
    assert isinstance(back[1][1], ActionSet)
    broken = table.copy()
    broken["features"][first] = np.nan  # the second step's STOP row
    back = split_batch("1@sim", labels, broken, LIMITS)
    assert isinstance(back[0][1], ActionSet) and "not finite" in str(back[1][1])
    no_stop = list(labels)
    no_stop[first] = (labels[first][0], "somewhere")
    assert f"must be {STOP_NAME!r}" in str(split_batch("1@sim", no_stop, table, LIMITS)[1][1])

    with pytest.raises(MessageError, match="points, but /navigable_batch names"):
        split_batch("1@sim", labels[:-1], table, LIMITS)
    apart = [labels[0], *labels[first:], *labels[1:first]]  # the first step's rows not together
    with pytest.raises(MessageError, match="are not together"):
        split_batch("1@sim", apart, table[[0, *range(first, len(table)), *range(1, first)]], LIMITS)
    few = Limits(max_candidates=1)
    assert "more than max_candidates" in str(split_batch("1@sim", labels, table, few)[0][1])


def test_the_cloud_layout_is_checked_before_its_data_is_read(steps) -> None:
    _, table = StepBatch("1@sim", steps).rows()
    dtype = table.dtype
    features = dtype["features"].shape[0]
    layout = [
        ("heading", 0, batch_messages.POINT_FLOAT64, 1),
        ("elevation", 8, batch_messages.POINT_FLOAT64, 1),
        ("distance", 16, batch_messages.POINT_FLOAT64, 1),
        ("features", 24, batch_messages.POINT_FLOAT32, features),
    ]
    size = len(table) * dtype.itemsize
    assert check_cloud_layout("k", layout, dtype.itemsize, len(table), size, LIMITS) == features
    cases = {
        "fields": [layout[1], layout[0], *layout[2:]],
        "features per point": [*layout[:3], ("features", 24, batch_messages.POINT_FLOAT32, 5000)],
        "(name, offset, datatype)": [*layout[:3], ("features", 24, batch_messages.POINT_FLOAT64, features)],
    }
    for problem, fields in cases.items():
        with pytest.raises(MessageError, match=problem.replace("(", r"\(").replace(")", r"\)")):
            check_cloud_layout("k", fields, dtype.itemsize, len(table), size, LIMITS)
    with pytest.raises(MessageError, match="point_step"):
        check_cloud_layout("k", layout, dtype.itemsize + 4, len(table), size, LIMITS)
    with pytest.raises(MessageError, match="bytes for"):
        check_cloud_layout("k", layout, dtype.itemsize, len(table), size - 1, LIMITS)


def test_answers_are_checked_one_by_one_and_the_batch_key_once() -> None:
    key, answers = parse_answers("3@sim", [("7_2/0", " vp1 "), ("no key", "vp2"), ("8_0/4", "two words")])
    assert key == "3@sim" and answers[0] == Choice("7_2/0", "vp1")
    assert all(isinstance(a, MessageError) and a.topic == TOPIC_CHOSEN_BATCH for a in answers[1:])
    for bad in ("", " 3@sim", 7):
        with pytest.raises(MessageError, match="expected a batch key"):
            parse_answers(bad, [])
    with pytest.raises(MessageError, match="answers, more than"):
        parse_answers("3@sim", [("7_2/0", "x")] * (batch_messages.MAX_BATCH_STEPS + 1))


def test_progress_batch_values_are_keyed_and_in_the_unit_interval() -> None:
    checked = batch_messages.check_progress_batch("1@s", ["7_2/0", "8_0/1"], [0.25, 1.0])
    assert checked == [("7_2/0", 0.25), ("8_0/1", 1.0)]
    for names, values, problem in (
        (["7_2/0"], [0.5, 0.5], "2 values for 1 names"),
        (["7_2/0"], [1.5], "in \\[0, 1\\]"),
        (["7_2/0"], [float("nan")], "in \\[0, 1\\]"),
        (["7_2"], [0.5], "expected '<instr_id>/<step>'"),
    ):
        with pytest.raises(MessageError, match=problem):
            batch_messages.check_progress_batch("1@s", names, values)
