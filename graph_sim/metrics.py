"""Vision-and-language navigation metrics, per episode and in aggregate.

Every metric is defined on the navigation graph, not in Euclidean space: the caller supplies
``distance(a, b)``, the geodesic (shortest-path) distance in metres between two viewpoints of
one scan, so any world class (or a plain precomputed table) works and only numpy is imported.
``d_th`` is the success radius, 3 m in R2R.

* NE   -- navigation error: geodesic distance from the final viewpoint to the goal.
* SR   -- success: ``NE < d_th`` (strict, as in the R2R evaluation script).
* OSR  -- oracle success: some visited viewpoint lies within ``d_th`` of the goal.
* SPL  -- success weighted by path length (Anderson et al. 2018, "On Evaluation of Embodied Navigation
  Agents"): ``S * l / max(l, p)``, ``l`` the geodesic start-goal distance, ``p`` the trajectory length.
* nDTW -- normalised dynamic time warping (Ilharco et al. 2019, "General Evaluation for Instruction
  Conditioned Navigation using Dynamic Time Warping"): ``exp(-DTW(R, Q) / (|R| * d_th))``; SDTW = S * nDTW.
* CLS  -- coverage weighted by length score (Jain et al. 2019, "Stay on the Path: Instruction Fidelity
  in Vision-and-Language Navigation", section 4): ``PC(P, R) = mean_{r in R} exp(-min_{p in P} d(r, p) / d_th)``,
  ``EPL = PC(P, R) * PL(R)``, ``LS(P, R) = EPL / (EPL + |EPL - PL(P)|)``, ``CLS(P, R) = PC(P, R) * LS(P, R)``.

Trajectories are collapsed first: consecutive repeats of a viewpoint (submission files repeat one
whenever the agent only turns) are merged, so turning in place changes neither steps nor warping cost.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

DistanceFn = Callable[[str, str], float]

DEFAULT_SUCCESS_RADIUS_M = 3.0  # R2R's success threshold, also d_th of nDTW and CLS

DEFAULT_TABLE_COLUMNS: tuple[str, ...] = (
    "nav_error",
    "success",
    "oracle_success",
    "spl",
    "ndtw",
    "sdtw",
    "cls",
    "length",
    "steps",
)
# A table of aggregate() rows (per split, per run, per model): the default columns and how many
# episodes each row is the mean of. Also the per-split columns of a training run's log.csv.
AGGREGATE_TABLE_COLUMNS: tuple[str, ...] = DEFAULT_TABLE_COLUMNS + ("episodes",)

# column name -> (table header, number format): rates and scores to 3 decimals, metres and mean steps to 2
_COLUMN_SPECS: dict[str, tuple[str, str]] = {
    "nav_error": ("NE", "{:.2f}"),
    "oracle_nav_error": ("ONE", "{:.2f}"),
    "success": ("SR", "{:.3f}"),
    "oracle_success": ("OSR", "{:.3f}"),
    "spl": ("SPL", "{:.3f}"),
    "ndtw": ("nDTW", "{:.3f}"),
    "sdtw": ("SDTW", "{:.3f}"),
    "cls": ("CLS", "{:.3f}"),
    "length": ("TL", "{:.2f}"),
    "steps": ("Steps", "{:.2f}"),
    "episodes": ("Episodes", "{:.0f}"),
}

_MAX_IDS_IN_MESSAGE = 10


@dataclass(frozen=True)
class EpisodeMetrics:
    """All metrics of one episode; distances and lengths in metres."""

    nav_error: float
    success: bool
    oracle_success: bool
    spl: float
    length: float
    steps: int
    ndtw: float
    sdtw: float
    cls: float
    oracle_nav_error: float

    def as_dict(self) -> dict[str, float]:
        """Plain ``{field: number}`` mapping (booleans as 0.0/1.0) for JSON or tables."""
        return {name: float(value) for name, value in asdict(self).items()}


def collapse_repeats(trajectory: Sequence[str]) -> list[str]:
    """Merge consecutive repeats of a viewpoint: turning in place is not a move."""
    return [viewpoint for viewpoint, _ in itertools.groupby(trajectory)]


def _checked_distance(distance: DistanceFn, a: str, b: str, what: str) -> float:
    """Call ``distance`` and reject values no geodesic can take (unreachable, negative)."""
    value = float(distance(a, b))
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(
            f"{what}: distance({a!r}, {b!r}) = {value}; expected a finite, non-negative "
            "geodesic distance (are both viewpoints in the same connected scan?)"
        )
    return value


def _unique_with_index(viewpoints: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """Distinct viewpoints in first-seen order and, per entry, its position among them."""
    position = {viewpoint: i for i, viewpoint in enumerate(dict.fromkeys(viewpoints))}
    return list(position), np.array([position[v] for v in viewpoints], dtype=np.intp)


def _cost_matrix(rows: Sequence[str], cols: Sequence[str], distance: DistanceFn) -> np.ndarray:
    """``cost[i, j] = distance(rows[i], cols[j])``, calling ``distance`` once per unique pair."""
    unique_rows, row_index = _unique_with_index(rows)
    unique_cols, col_index = _unique_with_index(cols)
    unique_cost = np.array(
        [[_checked_distance(distance, r, c, "cost matrix") for c in unique_cols] for r in unique_rows], dtype=float
    ).reshape(len(unique_rows), len(unique_cols))
    return unique_cost[np.ix_(row_index, col_index)]


def path_length(path: Sequence[str], edge_length: DistanceFn) -> float:
    """Sum of ``edge_length`` over consecutive viewpoints of ``path`` (0 for one viewpoint)."""
    hops = zip(path[:-1], path[1:], strict=False)
    return float(sum(_checked_distance(edge_length, a, b, "path length") for a, b in hops))


def dtw_cost(cost: np.ndarray) -> float:
    """Dynamic time warping cost of a ``|R| x |Q|`` pairwise cost matrix.

    Recurrence ``D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1])`` with
    ``D[0, 0] = 0`` and infinite borders. Each row is solved in one vectorised pass:
    with ``m[j] = min(D[i-1, j], D[i-1, j-1])`` and ``S`` the prefix sums of row ``i``,
    ``D[i, j] = S[j] + min_{k <= j} (m[k] - S[k-1])``, a running minimum.
    """
    if cost.ndim != 2 or cost.shape[0] == 0 or cost.shape[1] == 0:
        raise ValueError(f"DTW needs a non-empty 2-D cost matrix, got shape {cost.shape}")
    previous = np.full(cost.shape[1] + 1, np.inf)
    previous[0] = 0.0
    for row_cost in cost:
        from_above_or_diagonal = np.minimum(previous[1:], previous[:-1])
        prefix = np.cumsum(row_cost)
        prefix_before = np.concatenate(([0.0], prefix[:-1]))
        current = np.empty_like(previous)
        current[0] = np.inf
        current[1:] = prefix + np.minimum.accumulate(from_above_or_diagonal - prefix_before)
        previous = current
    return float(previous[-1])


def _length_score(expected_length: float, trajectory_length: float) -> float:
    """Jain et al.'s LS; two zero-length paths agree perfectly, so LS = 1 there."""
    denominator = expected_length + abs(expected_length - trajectory_length)
    return 1.0 if denominator == 0.0 else expected_length / denominator


def episode_metrics(
    trajectory: Sequence[str],
    reference: Sequence[str],
    distance: DistanceFn,
    success_radius: float = DEFAULT_SUCCESS_RADIUS_M,
    edge_length: DistanceFn | None = None,
) -> EpisodeMetrics:
    """Metrics of one episode.

    ``trajectory`` is the agent's sequence of viewpoints (consecutive repeats are
    collapsed first, see the module docstring); ``reference`` is the ground-truth path,
    whose last viewpoint is the goal. ``distance`` gives geodesic distances;
    ``edge_length`` (defaults to ``distance``, identical for graph neighbours) measures
    the trajectory and reference lengths. ``success_radius`` is both the success
    threshold and the ``d_th`` of nDTW and CLS.
    """
    if len(trajectory) == 0:
        raise ValueError("trajectory is empty: an episode needs at least its start viewpoint")
    if len(reference) == 0:
        raise ValueError("reference path is empty: it needs at least the goal viewpoint")
    if not (math.isfinite(success_radius) and success_radius > 0.0):
        raise ValueError(f"success_radius must be a positive number of metres, got {success_radius}")
    measure = distance if edge_length is None else edge_length

    path = collapse_repeats(trajectory)
    reference = list(reference)
    goal = reference[-1]

    goal_distances = np.array([_checked_distance(distance, viewpoint, goal, "distance to goal") for viewpoint in path])
    nav_error = float(goal_distances[-1])
    oracle_nav_error = float(goal_distances.min())
    success = nav_error < success_radius
    oracle_success = oracle_nav_error < success_radius

    length = path_length(path, measure)
    shortest = _checked_distance(distance, reference[0], goal, "start-goal distance")
    # Start is the goal and the agent never moved: 0/0, and the episode is simply a success.
    longer = max(shortest, length)
    spl = float(success) if longer == 0.0 else float(success) * shortest / longer

    cost = _cost_matrix(reference, path, distance)
    ndtw = math.exp(-dtw_cost(cost) / (len(reference) * success_radius))

    coverage = float(np.mean(np.exp(-cost.min(axis=1) / success_radius)))
    expected_length = coverage * path_length(reference, measure)
    cls = coverage * _length_score(expected_length, length)

    return EpisodeMetrics(
        nav_error=nav_error,
        success=success,
        oracle_success=oracle_success,
        spl=spl,
        length=length,
        steps=len(path) - 1,
        ndtw=ndtw,
        sdtw=float(success) * ndtw,
        cls=cls,
        oracle_nav_error=oracle_nav_error,
    )


def aggregate(metrics: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Mean of every metric over episodes (rates as fractions), plus ``episodes``, the count."""
    if len(metrics) == 0:
        raise ValueError("cannot aggregate zero episodes: the means are undefined")
    names = [field.name for field in fields(EpisodeMetrics)]
    values = np.array([[float(getattr(m, name)) for name in names] for m in metrics], dtype=float)
    summary = {name: float(mean) for name, mean in zip(names, values.mean(axis=0), strict=False)}
    summary["episodes"] = float(len(metrics))
    return summary


def format_table(
    rows: Mapping[str, Mapping[str, float]], columns: Sequence[str] = DEFAULT_TABLE_COLUMNS, row_header: str = ""
) -> str:
    """Markdown table, one row per entry of ``rows`` (e.g. per split or per model).

    Headers follow the VLN literature (NE, SR, OSR, SPL, nDTW, SDTW, CLS, TL, Steps);
    rates and scores are printed as fractions with three decimals, metres with two.
    """
    unknown = [column for column in columns if column not in _COLUMN_SPECS]
    if unknown:
        raise ValueError(f"unknown table columns {unknown}; known: {sorted(_COLUMN_SPECS)}")
    headers = [row_header] + [_COLUMN_SPECS[column][0] for column in columns]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|"]
    for row_name, values in rows.items():
        cells = [str(row_name)]
        for column in columns:
            if column not in values:
                raise ValueError(f"table row {row_name!r} has no value for column {column!r}")
            cells.append(_COLUMN_SPECS[column][1].format(float(values[column])))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _id_list(ids: Sequence[str]) -> str:
    """Readable, bounded list of ids for error messages."""
    shown = ", ".join(repr(i) for i in ids[:_MAX_IDS_IN_MESSAGE])
    hidden = len(ids) - _MAX_IDS_IN_MESSAGE
    return shown + (f" and {hidden} more" if hidden > 0 else "")


def evaluate_trajectories(
    trajectories: Mapping[str, Sequence[str]],
    references: Mapping[str, Sequence[str]],
    distance_for: Callable[[str], DistanceFn],
    scan_of: Mapping[str, str],
    allow_missing: bool = False,
) -> dict[str, EpisodeMetrics]:
    """Metrics of every episode of a submission, keyed by instruction id.

    ``distance_for(scan)`` is called once per scan and reused, since building a scan's
    distance table is the expensive part.
    A trajectory whose id has no reference is an error; references without a
    trajectory are an error too unless ``allow_missing``, because silently averaging
    over a subset inflates the reported numbers.
    """
    unknown = [instr_id for instr_id in trajectories if instr_id not in references]
    if unknown:
        raise ValueError(f"trajectories for instruction ids with no reference path: {_id_list(unknown)}")
    missing = [instr_id for instr_id in references if instr_id not in trajectories]
    if missing and not allow_missing:
        raise ValueError(
            f"{len(missing)} of {len(references)} reference episodes have no trajectory: "
            f"{_id_list(missing)} (pass allow_missing=True to evaluate the rest)"
        )
    no_scan = [instr_id for instr_id in trajectories if instr_id not in scan_of]
    if no_scan:
        raise ValueError(f"no scan known for instruction ids: {_id_list(no_scan)}")

    distances: dict[str, DistanceFn] = {}
    results: dict[str, EpisodeMetrics] = {}
    for instr_id, trajectory in trajectories.items():
        scan = scan_of[instr_id]
        if scan not in distances:
            distances[scan] = distance_for(scan)
        try:
            results[instr_id] = episode_metrics(trajectory, references[instr_id], distances[scan])
        except ValueError as error:
            raise ValueError(f"instruction {instr_id!r} (scan {scan!r}): {error}") from error
    return results


def score_walks(
    trajectories: Mapping[str, Sequence[Any]], episodes: Iterable[Any], world: Any, allow_missing: bool = False
) -> dict[str, EpisodeMetrics]:
    """Per-instruction metrics of walks against their episodes: the one adapter every caller uses.

    ``trajectories`` maps instr_id to ``[(viewpoint, heading, elevation), ...]`` (a submission,
    an inference result) or to plain viewpoint ids; ``episodes`` are ``InstructionEpisode``-like
    (``instr_id``, ``scan``, ``path``), each of which must have a walk unless ``allow_missing``;
    ``world`` gives ``distance_fn``.
    """
    items = {e.instr_id: e for e in episodes}
    return evaluate_trajectories(
        {k: [step if isinstance(step, str) else step[0] for step in t] for k, t in trajectories.items()},
        {k: e.path for k, e in items.items()},
        world.distance_fn,
        {k: e.scan for k, e in items.items()},
        allow_missing=allow_missing,
    )
