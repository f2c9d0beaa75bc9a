"""One episode's picture (matplotlib, Agg): its walk on the house graph seen from above, the progress
monitor per step and the text attention per step over the instruction's tokens.

What each panel shows: README.md, "Evaluating over ROS"; the streams: msg_docs/progress_keyed.md and
msg_docs/text_attention.md.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from graph_sim.env import SUCCESS_RADIUS, progress_target
from graph_sim.map_frame import floor_levels
from graph_sim.tokens import tokenize
from graph_sim.world import Scan

if TYPE_CHECKING:
    from selfmon_ros.report import EpisodeTrace

EOS_LABEL = "<eos>"
UNKNOWN_TOKEN_LABEL = "?"  # a weight beyond the instruction's tokens (the bag's text is not what the agent read)
FIG_SIZE_IN = (14.0, 10.0)
FIG_DPI = 100
PNG_SIZE = (int(FIG_SIZE_IN[0] * FIG_DPI), int(FIG_SIZE_IN[1] * FIG_DPI))  # (width, height) of every episode PNG
INSTRUCTION_WRAP = 170  # characters per line of the instruction in a PNG's title
MAP_MARGIN_M = 1.5

# Colours of the episode picture (also named in the page's legend).
REFERENCE_COLOUR = "#2ca02c"
WALK_COLOUR = "#1f77b4"
BACKTRACK_COLOUR = "#d62728"
GOAL_COLOUR = "#ff9f1c"
STOP_COLOUR = "#7b2cbf"


def token_labels(instruction: str, length: int) -> list[str]:
    """Column labels of ``length`` attention weights: the instruction's tokens, the last one ``<eos>``.

    The agent encodes at most ``max_words - 1`` tokens then ``<eos>``, so a shorter vector
    (a truncated instruction) labels the tokens it kept. A longer one than the text has
    tokens for labels the extra columns ``?``.
    """
    if length <= 0:
        return []
    tokens = tokenize(instruction)[: length - 1]
    return tokens + [UNKNOWN_TOKEN_LABEL] * (length - 1 - len(tokens)) + [EOS_LABEL]


def _episode_floors(levels: np.ndarray, scan: Scan, trace: EpisodeTrace) -> tuple[int, list[int]]:
    """The goal's floor (drawn prominently), and the other floors the reference path or the walk reach."""
    goal_floor = int(levels[scan.index[trace.reference[-1]]])
    used = {int(levels[scan.index[vp]]) for vp in (*trace.reference, *trace.viewpoints)}
    return goal_floor, sorted(used - {goal_floor})


def render_episode(trace: EpisodeTrace, scan: Scan, path: Path) -> None:
    """Write the episode's picture (:data:`PNG_SIZE`) to ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.25, 1.0), height_ratios=(1.7, 1.0))
    _draw_map(fig.add_subplot(grid[0, 0]), trace, scan)
    _draw_progress(fig.add_subplot(grid[0, 1]), trace, scan)
    _draw_attention(fig, fig.add_subplot(grid[1, :]), trace)
    fig.suptitle(_title(trace), fontsize=11, x=0.01, horizontalalignment="left")
    fig.savefig(path, dpi=FIG_DPI, format="png", metadata={"Software": "selfmon_ros.report"})


def _title(trace: EpisodeTrace) -> str:
    m = trace.metrics
    if m is None:
        outcome = "no metrics"
    else:
        verdict = "success" if m["success"] else "failure"
        outcome = (
            f"{verdict}: NE {m['nav_error']:.2f} m, SPL {m['spl']:.3f}, TL {m['length']:.2f} m, {m['steps']:.0f} moves"
        )
    walkbacks = len(trace.backtracks)
    head = f"{trace.instr_id}   scan {trace.scan}   ended {trace.status}   {outcome}, {walkbacks} walk-back"
    head += "" if walkbacks == 1 else "s"
    source = "" if trace.instruction_recorded else " (the dataset's text: the bag recorded no /episode_instruction)"
    wrapped = textwrap.fill(f"“{trace.instruction}”{source}", INSTRUCTION_WRAP)
    return f"{head}\n{wrapped}"


def _draw_map(ax: Any, trace: EpisodeTrace, scan: Scan) -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    levels = floor_levels(scan)
    floor, also = _episode_floors(levels, scan, trace)
    on_floor = levels == floor
    xy = scan.positions[:, :2]
    edges = scan.edges
    prominent = on_floor[edges[:, 0]] & on_floor[edges[:, 1]] if len(edges) else np.zeros(0, dtype=bool)
    if (~prominent).any():
        ax.add_collection(LineCollection(xy[edges[~prominent]], colors="0.8", linewidths=0.5, alpha=0.45, zorder=1))
        ax.scatter(*xy[~on_floor].T, s=5, color="0.75", alpha=0.45, zorder=1, linewidths=0)
    if prominent.any():
        ax.add_collection(LineCollection(xy[edges[prominent]], colors="0.55", linewidths=0.9, zorder=2))
    ax.scatter(*xy[on_floor].T, s=10, color="0.4", zorder=2, linewidths=0, label="viewpoint (navigation graph)")

    ref = _points(xy, scan, trace.reference)
    ax.plot(*ref.T, color=REFERENCE_COLOUR, linewidth=6, alpha=0.45, solid_capstyle="round", zorder=3)
    ax.plot([], [], color=REFERENCE_COLOUR, linewidth=6, alpha=0.45, label="reference path")

    walk = _points(xy, scan, trace.viewpoints)
    backtracks = set(trace.backtracks)
    for i in range(1, len(walk)):
        back = i in backtracks
        style = {
            "arrowstyle": "-|>",
            "color": BACKTRACK_COLOUR if back else WALK_COLOUR,
            "linewidth": 2.0 if back else 2.2,
            "linestyle": (0, (3, 2)) if back else "-",
            "shrinkA": 4,
            "shrinkB": 4,
            "mutation_scale": 13,
            "connectionstyle": "arc3,rad=0.35" if back else "arc3,rad=0.0",
        }
        ax.annotate("", xy=walk[i], xytext=walk[i - 1], arrowprops=style, zorder=5 if back else 4)
    ax.plot([], [], color=WALK_COLOUR, linewidth=2.2, label="agent's walk (arrows: moves)")
    if backtracks:
        ax.plot([], [], color=BACKTRACK_COLOUR, linewidth=2.0, linestyle=(0, (3, 2)), label="walk-back (backtrack)")
    _label_steps(ax, trace.viewpoints, walk)

    goal = ref[-1]
    ax.add_patch(Circle(goal, SUCCESS_RADIUS, facecolor=REFERENCE_COLOUR, alpha=0.08, edgecolor="none", zorder=0))
    ax.add_patch(
        Circle(
            goal,
            SUCCESS_RADIUS,
            fill=False,
            edgecolor=REFERENCE_COLOUR,
            linestyle="--",
            linewidth=1.2,
            zorder=3,
            label=f"success circle ({SUCCESS_RADIUS:g} m around the goal)",
        )
    )
    ax.scatter(*walk[0], s=140, facecolor="white", edgecolor="black", linewidths=1.8, zorder=6, label="start")
    ax.scatter(*goal, s=320, marker="*", color=GOAL_COLOUR, edgecolor="black", linewidths=0.8, zorder=6, label="goal")
    stop_label = "where it stopped" + ("" if trace.metrics is None else f" (NE {trace.metrics['nav_error']:.2f} m)")
    ax.scatter(
        *walk[-1], s=150, marker="X", color=STOP_COLOUR, edgecolor="white", linewidths=0.8, zorder=7, label=stop_label
    )

    # The view: the episode's floor, the walk and the success circle, with a margin.
    shown = np.vstack([xy[on_floor], walk, ref, goal + SUCCESS_RADIUS, goal - SUCCESS_RADIUS])
    low, high = shown.min(axis=0) - MAP_MARGIN_M, shown.max(axis=0) + MAP_MARGIN_M
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, color="0.92", linewidth=0.6, zorder=0)
    floors = int(levels.max()) + 1 if len(levels) else 1
    height = float(np.mean(scan.positions[on_floor, 2] - scan.heights[on_floor]))
    if floors > 1:
        title = f"Top-down: floor {floor + 1} of {floors}, the goal's (floor at z ≈ {height:.1f} m); other floors faint"
    else:
        title = f"Top-down (one floor, at z ≈ {height:.1f} m)"
    if also:
        title += "\nthe episode also goes through floor " + ", ".join(str(f + 1) for f in also)
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=4, fontsize=7.5, frameon=False)


def _points(xy: np.ndarray, scan: Scan, viewpoints: Sequence[str]) -> np.ndarray:
    return np.array([xy[scan.index[vp]] for vp in viewpoints])


def _nothing_recorded(ax: Any, topic: str) -> None:
    ax.text(0.5, 0.5, f"no {topic} recorded", transform=ax.transAxes, ha="center", color="0.4")


def _label_steps(ax: Any, viewpoints: Sequence[str], walk: np.ndarray) -> None:
    """The step numbers at each viewpoint of the walk (``2,4`` where it stood twice)."""
    steps: dict[str, list[int]] = {}
    for t, vp in enumerate(viewpoints):
        steps.setdefault(vp, []).append(t)
    first = {vp: viewpoints.index(vp) for vp in steps}
    for vp, ts in steps.items():
        x, y = walk[first[vp]]
        text = ",".join(str(t) for t in ts)
        ax.annotate(
            text,
            (x, y),
            xytext=(5, 5),
            textcoords="offset points",
            fontsize=7.5,
            color="0.1",
            zorder=8,
            bbox={"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "none", "alpha": 0.7},
        )


def _target_progress(trace: EpisodeTrace, scan: Scan) -> np.ndarray:
    """The monitor's training target at each viewpoint of the walk, on the published scale ((target + 1) / 2)."""
    goal = trace.reference[-1]
    start_to_goal = scan.distance(trace.reference[0], goal)
    targets = [progress_target(scan.distance(vp, goal), start_to_goal) for vp in trace.viewpoints]
    return np.clip((np.asarray(targets, dtype=float) + 1.0) / 2.0, 0.0, 1.0)


def _draw_progress(ax: Any, trace: EpisodeTrace, scan: Scan) -> None:
    from matplotlib.ticker import MaxNLocator

    steps = trace.step_count
    target = _target_progress(trace, scan)
    ax.plot(
        np.arange(len(target)),
        target,
        color="0.45",
        linestyle="--",
        linewidth=1.4,
        marker=".",
        label="target: 1 − d(viewpoint, goal) / d(start, goal), rescaled like the estimate",
    )
    if trace.progress:
        estimate = np.full(steps, np.nan)
        for step, value in trace.progress.items():
            estimate[step] = value
        ax.plot(
            np.arange(steps),
            estimate,
            color=WALK_COLOUR,
            linewidth=2.0,
            marker="o",
            markersize=5,
            label="agent's progress estimate (/progress_keyed)",
        )
    else:
        _nothing_recorded(ax, "/progress_keyed")
    for k, i in enumerate(trace.backtracks):
        ax.axvspan(
            i - 1.5,
            i - 0.5,
            color=BACKTRACK_COLOUR,
            alpha=0.10,
            linewidth=0,
            label="walk-back move (made at this step)" if k == 0 else None,
        )
    ax.set_xlim(-0.5, max(steps, 1) - 0.5)
    ax.set_ylim(-0.03, 1.05)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("step t (the agent stands at trajectory entry t)")
    ax.set_ylabel("progress towards the goal (0 = none, 1 = there)")
    ax.set_title("Progress monitor", fontsize=10)
    ax.grid(True, color="0.9", linewidth=0.6)
    ax.legend(loc="lower right", fontsize=7.5, framealpha=0.85)


def _draw_attention(fig: Any, ax: Any, trace: EpisodeTrace) -> None:
    import matplotlib

    steps = trace.step_count
    length = max((len(w) for w in trace.attention.values()), default=0)
    ax.set_title("Text attention αₜ over the instruction's tokens (one row per step, each row sums to 1)", fontsize=10)
    if not length:
        _nothing_recorded(ax, "/text_attention")
        ax.set_xticks([])
        ax.set_yticks([])
        return
    matrix = np.full((steps, length), np.nan)
    for step, weights in trace.attention.items():
        matrix[step, : len(weights)] = weights
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.88")
    image = ax.imshow(np.ma.masked_invalid(matrix), aspect="auto", cmap=cmap, vmin=0.0, interpolation="nearest")
    labels = token_labels(trace.instruction, length)
    ax.set_xticks(np.arange(length))
    ax.set_xticklabels(labels, rotation=90, fontsize=9 if length <= 45 else 7.5 if length <= 70 else 6.5)
    ax.set_yticks(np.arange(steps) if steps <= 30 else np.arange(0, steps, 5))
    ax.tick_params(axis="y", labelsize=8)
    ax.set_ylabel("step t")
    if np.isnan(matrix).all(axis=1).any():
        ax.set_xlabel(
            "tokens of the instruction (grey rows: no decoder run at that step, e.g. right after a walk-back)"
        )
    else:
        ax.set_xlabel("tokens of the instruction")
    fig.colorbar(image, ax=ax, label="attention weight", fraction=0.025, pad=0.01)
