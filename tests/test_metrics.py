"""Tests for graph_sim.metrics against values worked out by hand.

Fixture graph (metres), a line with one side branch:

    A(0) --2-- B(2) --2-- C(4) --2-- D(6) --2-- E(8) --2-- F(10)
               |
               3
               |
               X

Geodesics: between line nodes |x_a - x_b|; from X, d(X, v) = 3 + |x_v - 2|.
The reference path used throughout is R = A, B, C, D (goal D, start-goal 6 m).
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from graph_sim.metrics import (
    EpisodeMetrics,
    aggregate,
    collapse_repeats,
    dtw_cost,
    episode_metrics,
    evaluate_trajectories,
    format_table,
)

REFERENCE = ["A", "B", "C", "D"]


def _distance_fn(graph: nx.Graph):
    table = dict(nx.all_pairs_dijkstra_path_length(graph, weight="weight"))
    return lambda a, b: table[a][b]


def _line_with_branch() -> nx.Graph:
    graph = nx.Graph()
    line = ["A", "B", "C", "D", "E", "F"]
    for a, b in zip(line[:-1], line[1:], strict=False):
        graph.add_edge(a, b, weight=2.0)
    graph.add_edge("B", "X", weight=3.0)
    return graph


DIST = _distance_fn(_line_with_branch())


def test_fixture_distances_are_the_ones_used_on_paper():
    assert DIST("A", "D") == 6.0
    assert DIST("X", "A") == 5.0
    assert DIST("X", "D") == 7.0
    assert DIST("F", "D") == 4.0


def test_perfect_trajectory_scores_one_everywhere():
    m = episode_metrics(REFERENCE, REFERENCE, DIST)
    # NE = d(D, D) = 0; length = 2+2+2 = 6 = shortest, so SPL = 6/6 = 1;
    # DTW = 0 (diagonal) -> nDTW = exp(0) = 1; every r is on P -> PC = 1,
    # EPL = 1*6 = 6 = PL(P) -> LS = 6/(6+0) = 1 -> CLS = 1.
    assert m.nav_error == 0.0
    assert m.oracle_nav_error == 0.0
    assert m.success is True and m.oracle_success is True
    assert m.length == pytest.approx(6.0)
    assert m.steps == 3
    assert m.spl == pytest.approx(1.0)
    assert m.ndtw == pytest.approx(1.0)
    assert m.sdtw == pytest.approx(1.0)
    assert m.cls == pytest.approx(1.0)


def test_overshoot_fails_but_is_an_oracle_success():
    m = episode_metrics(["A", "B", "C", "D", "E", "F"], REFERENCE, DIST)
    # NE = d(F, D) = 4 >= 3 -> failure; D was visited -> oracle NE 0, OSR true.
    assert m.nav_error == pytest.approx(4.0)
    assert m.success is False
    assert m.oracle_success is True
    assert m.oracle_nav_error == 0.0
    # 5 moves of 2 m; failure -> SPL = 0, SDTW = 0.
    assert m.steps == 5
    assert m.length == pytest.approx(10.0)
    assert m.spl == 0.0
    # DTW: A,B,C,D match themselves (0); E and F must both be matched to D
    # (2 + 4): DTW = 6, so nDTW = exp(-6 / (4 * 3)) = exp(-0.5).
    assert m.ndtw == pytest.approx(math.exp(-0.5))
    assert m.sdtw == 0.0
    # PC = 1 (every r on P); EPL = 6; PL(P) = 10; LS = 6 / (6 + 4) = 0.6; CLS = 0.6.
    assert m.cls == pytest.approx(0.6)


def test_detour_with_nontrivial_warping_and_longer_path():
    m = episode_metrics(["A", "B", "X", "B", "C"], REFERENCE, DIST)
    # NE = d(C, D) = 2 < 3 -> success; distances to D along the path are
    # 6, 4, 7, 4, 2 -> oracle NE = 2.
    assert m.nav_error == pytest.approx(2.0)
    assert m.oracle_nav_error == pytest.approx(2.0)
    assert m.success is True and m.oracle_success is True
    # Moves 2 + 3 + 3 + 2 = 10 m in 4 steps; SPL = 6 / max(6, 10) = 0.6.
    assert m.steps == 4
    assert m.length == pytest.approx(10.0)
    assert m.spl == pytest.approx(0.6)
    # Cost rows (r) x columns (q = A, B, X, B, C):
    #   A: 0 2 5 2 4 | B: 2 0 3 0 2 | C: 4 2 5 2 0 | D: 6 4 7 4 2
    # DP rows:  A: 0 2 7 9 13
    #           B: 2 0 3 3 5
    #           C: 6 2 5 5 3
    #           D: 12 6 9 9 5
    # DTW = 5 via (A,A)(B,B)(B,X)(B,B)(C,C)(D,C): 0+0+3+0+0+2.
    assert m.ndtw == pytest.approx(math.exp(-5.0 / 12.0))
    assert m.ndtw == pytest.approx(0.659241, abs=1e-6)
    assert m.sdtw == pytest.approx(m.ndtw)
    # d(r, P): A 0, B 0, C 0, D 2 -> PC = (3 + e^{-2/3}) / 4 = 0.878354;
    # EPL = 6 PC = 5.270126; PL(P) = 10; LS = EPL / (EPL + |EPL - 10|) = EPL / 10.
    coverage = (3.0 + math.exp(-2.0 / 3.0)) / 4.0
    assert m.cls == pytest.approx(coverage * (6.0 * coverage) / 10.0)
    assert m.cls == pytest.approx(0.462904, abs=1e-6)


def test_stopping_short_path_shorter_than_reference():
    m = episode_metrics(["A", "B"], REFERENCE, DIST)
    # NE = d(B, D) = 4 -> failure; distances to D: 6, 4 -> oracle NE 4, no OSR.
    assert m.nav_error == pytest.approx(4.0)
    assert m.success is False and m.oracle_success is False
    assert m.oracle_nav_error == pytest.approx(4.0)
    assert (m.steps, m.length, m.spl, m.sdtw) == (1, pytest.approx(2.0), 0.0, 0.0)
    # DP rows (q = A, B): A: 0 2 | B: 2 0 | C: 6 2 | D: 12 6 -> DTW = 6.
    assert m.ndtw == pytest.approx(math.exp(-6.0 / 12.0))
    # d(r, P): A 0, B 0, C 2, D 4 -> PC = (2 + e^{-2/3} + e^{-4/3}) / 4 = 0.694254;
    # EPL = 6 PC = 4.165521 > PL(P) = 2 -> LS = EPL / (2 EPL - 2) = 0.657952.
    coverage = (2.0 + math.exp(-2.0 / 3.0) + math.exp(-4.0 / 3.0)) / 4.0
    expected_length = 6.0 * coverage
    assert m.cls == pytest.approx(coverage * expected_length / (2.0 * expected_length - 2.0))
    assert m.cls == pytest.approx(0.456785, abs=1e-6)


def test_consecutive_repeats_are_collapsed_but_revisits_are_kept():
    assert collapse_repeats(["A", "A", "B", "X", "X", "B"]) == ["A", "B", "X", "B"]
    plain = episode_metrics(["A", "B", "X", "B", "C"], REFERENCE, DIST)
    # Without collapsing, the second X would add >= 3 m of warping cost and a step.
    repeated = episode_metrics(["A", "A", "B", "X", "X", "X", "B", "C", "C"], REFERENCE, DIST)
    assert repeated == plain
    assert repeated.steps == 4


def test_success_is_strict_and_radius_is_the_dtw_threshold():
    m = episode_metrics(["A", "B", "X", "B", "C"], REFERENCE, DIST, success_radius=2.0)
    # NE = 2 is not < 2 -> failure, also for the oracle (closest was 2 m).
    assert m.success is False and m.oracle_success is False
    assert m.spl == 0.0 and m.sdtw == 0.0
    # Same DTW = 5, now normalised by |R| * d_th = 4 * 2.
    assert m.ndtw == pytest.approx(math.exp(-5.0 / 8.0))


def test_edge_length_overrides_distance_for_lengths():
    m = episode_metrics(REFERENCE, REFERENCE, DIST, edge_length=lambda a, b: 2.0 * DIST(a, b))
    # Each 2 m hop now counts 4 m: length 12, SPL = 6 / 12; both paths doubled -> LS = 1.
    assert m.length == pytest.approx(12.0)
    assert m.spl == pytest.approx(0.5)
    assert m.cls == pytest.approx(1.0)
    assert m.ndtw == pytest.approx(1.0)


def test_single_viewpoint_episode():
    m = episode_metrics(["D"], ["D"], DIST)
    # Nothing to travel and nothing required: zero lengths agree, SPL = success.
    assert (m.nav_error, m.length, m.steps) == (0.0, 0.0, 0)
    assert m.spl == 1.0 and m.ndtw == 1.0 and m.cls == 1.0


def _naive_dtw(cost: np.ndarray) -> float:
    rows, cols = cost.shape
    table = [[math.inf] * (cols + 1) for _ in range(rows + 1)]
    table[0][0] = 0.0
    for i in range(1, rows + 1):
        for j in range(1, cols + 1):
            best_previous = min(table[i - 1][j], table[i][j - 1], table[i - 1][j - 1])
            table[i][j] = cost[i - 1][j - 1] + best_previous
    return table[rows][cols]


def test_vectorised_dtw_matches_textbook_recurrence():
    rng = np.random.default_rng(7)
    for _ in range(200):
        cost = rng.uniform(0.0, 10.0, size=(rng.integers(1, 9), rng.integers(1, 12)))
        assert dtw_cost(cost) == pytest.approx(_naive_dtw(cost), rel=1e-12, abs=1e-12)


def test_as_dict_has_every_field_as_float():
    d = episode_metrics(REFERENCE, REFERENCE, DIST).as_dict()
    assert set(d) == {
        "nav_error",
        "success",
        "oracle_success",
        "spl",
        "length",
        "steps",
        "ndtw",
        "sdtw",
        "cls",
        "oracle_nav_error",
    }
    assert d["success"] == 1.0 and d["steps"] == 3.0
    assert all(isinstance(v, float) for v in d.values())


def _three_episodes() -> list[EpisodeMetrics]:
    return [
        episode_metrics(REFERENCE, REFERENCE, DIST),  # NE 0, SR 1, TL 6, steps 3
        episode_metrics(["A", "B", "C", "D", "E", "F"], REFERENCE, DIST),  # NE 4, SR 0, TL 10, 5
        episode_metrics(["A", "B", "X", "B", "C"], REFERENCE, DIST),  # NE 2, SR 1, TL 10, 4
    ]


def test_aggregate_means_and_count():
    summary = aggregate(_three_episodes())
    assert summary["episodes"] == 3.0
    assert summary["nav_error"] == pytest.approx((0 + 4 + 2) / 3)
    assert summary["success"] == pytest.approx(2 / 3)
    assert summary["oracle_success"] == pytest.approx(1.0)
    assert summary["length"] == pytest.approx(26 / 3)
    assert summary["steps"] == pytest.approx(4.0)
    assert summary["spl"] == pytest.approx((1 + 0 + 0.6) / 3)
    assert summary["cls"] == pytest.approx((1 + 0.6 + 0.462904) / 3, abs=1e-6)
    assert summary["ndtw"] == pytest.approx((1 + math.exp(-0.5) + math.exp(-5 / 12)) / 3)


def test_aggregate_of_nothing_is_an_error():
    with pytest.raises(ValueError, match="zero episodes"):
        aggregate([])


def test_format_table_renders_markdown():
    summary = aggregate(_three_episodes())
    table = format_table({"val_seen": summary}, row_header="split")
    lines = table.strip().split("\n")
    assert lines[0] == "| split | NE | SR | OSR | SPL | nDTW | SDTW | CLS | TL | Steps |"
    assert lines[1] == "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    # NE 2.00 m, SR 2/3, OSR 1, SPL 1.6/3, nDTW (1 + 0.606531 + 0.659241)/3 = 0.755257,
    # SDTW (1 + 0 + 0.659241)/3 = 0.553080, CLS 0.687634, TL 26/3 m, 4 steps.
    assert lines[2] == ("| val_seen | 2.00 | 0.667 | 1.000 | 0.533 | 0.755 | 0.553 | 0.688 | 8.67 | 4.00 |")
    assert len(lines) == 3


def test_format_table_custom_columns_and_errors():
    table = format_table({"a": {"success": 0.5, "episodes": 12.0}}, columns=("success", "episodes"))
    assert "| a | 0.500 | 12 |" in table
    with pytest.raises(ValueError, match="unknown table columns"):
        format_table({"a": {"success": 0.5}}, columns=("succes",))
    with pytest.raises(ValueError, match="'a' has no value for column 'spl'"):
        format_table({"a": {"success": 0.5}}, columns=("success", "spl"))


def test_bad_episode_input_raises_clear_errors():
    with pytest.raises(ValueError, match="trajectory is empty"):
        episode_metrics([], REFERENCE, DIST)
    with pytest.raises(ValueError, match="reference path is empty"):
        episode_metrics(["A"], [], DIST)
    with pytest.raises(ValueError, match="success_radius"):
        episode_metrics(["A"], REFERENCE, DIST, success_radius=0.0)

    def disconnected(a: str, b: str) -> float:
        return math.inf if "Z" in (a, b) else DIST(a, b)

    with pytest.raises(ValueError, match=r"distance\('Z', 'D'\) = inf"):
        episode_metrics(["A", "Z"], REFERENCE, disconnected)
    with pytest.raises(ValueError, match="non-empty 2-D cost matrix"):
        dtw_cost(np.zeros((0, 3)))


def _two_scans():
    other = nx.Graph()
    other.add_edge("p", "q", weight=1.5)
    other.add_edge("q", "r", weight=1.5)
    graphs = {"scan_line": _line_with_branch(), "scan_small": other}
    calls: list[str] = []

    def distance_for(scan: str):
        calls.append(scan)
        return _distance_fn(graphs[scan])

    references = {"1_0": REFERENCE, "1_1": REFERENCE, "2_0": ["p", "q", "r"]}
    scan_of = {"1_0": "scan_line", "1_1": "scan_line", "2_0": "scan_small"}
    return distance_for, calls, references, scan_of


def test_evaluate_trajectories_per_scan_distances():
    distance_for, calls, references, scan_of = _two_scans()
    trajectories = {"1_0": REFERENCE, "1_1": ["A", "B"], "2_0": ["p", "q"]}
    results = evaluate_trajectories(trajectories, references, distance_for, scan_of)
    assert list(results) == ["1_0", "1_1", "2_0"]
    assert sorted(calls) == ["scan_line", "scan_small"]  # one distance table per scan
    assert results["1_0"].ndtw == pytest.approx(1.0)
    assert results["1_1"].nav_error == pytest.approx(4.0)
    # Small scan: stops at q, 1.5 m from goal r -> success, SPL = 3 / max(3, 1.5) = 1.
    assert results["2_0"].nav_error == pytest.approx(1.5)
    assert results["2_0"].success is True
    assert results["2_0"].spl == pytest.approx(1.0)


def test_evaluate_trajectories_rejects_unknown_and_missing_ids():
    distance_for, _, references, scan_of = _two_scans()
    with pytest.raises(ValueError, match="no reference path: '9_9'"):
        evaluate_trajectories(
            {"9_9": ["A"], **{k: v for k, v in references.items()}}, references, distance_for, scan_of
        )
    with pytest.raises(ValueError, match=r"2 of 3 reference episodes have no trajectory: '1_1', '2_0'"):
        evaluate_trajectories({"1_0": REFERENCE}, references, distance_for, scan_of)
    partial = evaluate_trajectories({"1_0": REFERENCE}, references, distance_for, scan_of, allow_missing=True)
    assert list(partial) == ["1_0"]


def test_evaluate_trajectories_names_the_failing_episode():
    distance_for, _, references, scan_of = _two_scans()
    with pytest.raises(ValueError, match="instruction '2_0' .*trajectory is empty"):
        evaluate_trajectories({"1_0": REFERENCE, "1_1": REFERENCE, "2_0": []}, references, distance_for, scan_of)
    with pytest.raises(ValueError, match="no scan known for instruction ids: '2_0'"):
        evaluate_trajectories({"2_0": ["p"]}, references, distance_for, {"1_0": "scan_line"}, allow_missing=True)
