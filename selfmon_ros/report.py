"""``evaluate --report DIR``: pictures of a recorded run, one PNG per episode and an ``index.html``.

From a bag alone (what ``evaluate`` recorded) and the dataset its metadata names:

* per episode ``DIR/<instr_id>.png`` (:data:`PNG_SIZE` pixels): the house graph seen from
  above (the floor the reference path is on drawn prominently, the other floors faint; equal
  axis scales, metres), the reference path, the agent's walk with its walk-backs (a move back
  to the viewpoint of two entries earlier: dashed red), start, goal, the 3 m success circle
  and where the agent stopped; beside it the progress monitor's estimate per step
  (``/progress_keyed``) against the target computed from the distances, and below both the
  textual attention of every step over the instruction's tokens (``/text_attention``).
* ``DIR/index.html``, self-contained (thumbnails as data URIs, inline CSS and JS, no
  network): the aggregate metrics with their full names and units, and one row per episode,
  sortable by clicking a column header, each thumbnail linking to its PNG.

The streams of an episode are those of its last attempt that has a result: an
``/episode_instruction`` announcement starts an attempt, the keyed topics
(``"<instr_id>/<step>"``) fill the newest attempt of their episode, and the result closes it.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
import sys
import textwrap
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from graph_sim.env import SUCCESS_RADIUS, progress_target
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.map_frame import floor_levels
from graph_sim.tokens import tokenize
from graph_sim.world import Scan, World
from selfmon_ros import messages
from selfmon_ros.bag import BagContents
from selfmon_ros.messages import ArrayDimension, MessageError

INDEX_FILE = "index.html"
EOS_LABEL = "<eos>"
UNKNOWN_TOKEN_LABEL = "?"  # a weight beyond the instruction's tokens (the bag's text is not what the agent read)
FIG_SIZE_IN = (14.0, 10.0)
FIG_DPI = 100
PNG_SIZE = (int(FIG_SIZE_IN[0] * FIG_DPI), int(FIG_SIZE_IN[1] * FIG_DPI))  # (width, height) of every episode PNG
THUMBNAIL_WIDTH = 360
INSTRUCTION_WRAP = 170  # characters per line of the instruction in a PNG's title
MAP_MARGIN_M = 1.5

# Colours of the episode picture (also named in the page's legend).
REFERENCE_COLOUR = "#2ca02c"
WALK_COLOUR = "#1f77b4"
BACKTRACK_COLOUR = "#d62728"
GOAL_COLOUR = "#ff9f1c"
STOP_COLOUR = "#7b2cbf"

# Aggregate metrics: key of graph_sim's metrics -> (abbreviation, full name, unit, meaning, number format).
METRICS: dict[str, tuple[str, str, str, str, str]] = {
    "nav_error": (
        "NE",
        "Navigation error",
        "metres",
        "geodesic distance (along the graph) from where the agent stopped to the goal; lower is better",
        "{:.2f}",
    ),
    "success": (
        "SR",
        "Success rate",
        "fraction of episodes (0–1)",
        f"episodes that stopped with NE < {SUCCESS_RADIUS:g} m",
        "{:.3f}",
    ),
    "oracle_success": (
        "OSR",
        "Oracle success rate",
        "fraction of episodes (0–1)",
        f"episodes whose walk came within {SUCCESS_RADIUS:g} m of the goal at some step",
        "{:.3f}",
    ),
    "spl": (
        "SPL",
        "Success weighted by (normalised inverse) path length",
        "score (0–1)",
        "success × shortest-path length / max(walked length, shortest-path length)",
        "{:.3f}",
    ),
    "ndtw": (
        "nDTW",
        "Normalised dynamic time warping",
        "score (0–1)",
        "how closely the walk follows the reference path, in order",
        "{:.3f}",
    ),
    "sdtw": (
        "SDTW",
        "Success weighted by nDTW",
        "score (0–1)",
        "nDTW of the successful episodes, 0 otherwise",
        "{:.3f}",
    ),
    "cls": (
        "CLS",
        "Coverage weighted by length score",
        "score (0–1)",
        "how much of the reference path the walk covers, penalising a walk of another length",
        "{:.3f}",
    ),
    "length": ("TL", "Trajectory length", "metres", "length of the walk, walk-backs included", "{:.2f}"),
    "steps": ("Steps", "Number of steps", "moves per episode", "moves the agent made, walk-backs included", "{:.2f}"),
}


class ReportError(ValueError):
    """The report cannot be written (the message names the file or directory)."""


# -- the streams of an episode (no plotting) ----------------------------------------------


@dataclass
class EpisodeTrace:
    """What the bag recorded of one dataset episode: its walk and the agent's per-step estimates."""

    instr_id: str
    scan: str
    instruction: str  # the announced text (what the agent read); the dataset's if none was recorded
    instruction_recorded: bool
    viewpoints: list[str]  # the trajectory as the sim accepted it: the start, then one entry per move
    status: str
    reference: tuple[str, ...]
    metrics: dict[str, float] | None
    progress: dict[int, float] = field(default_factory=dict)  # step -> estimate in [0, 1]
    attention: dict[int, np.ndarray] = field(default_factory=dict)  # step -> weights over the tokens and <eos>

    @property
    def backtracks(self) -> list[int]:
        """Trajectory indices ``i`` whose move (made at step ``i - 1``) walked back to entry ``i - 2``."""
        return backtrack_moves(self.viewpoints)

    @property
    def step_count(self) -> int:
        """Rows of the per-step pictures: every step the walk has, and every step a stream names."""
        keyed = max([*self.progress, *self.attention], default=-1) + 1
        return max(len(self.viewpoints), keyed)


@dataclass
class _Attempt:
    instruction: str | None
    progress: dict[int, float] = field(default_factory=dict)
    attention: dict[int, np.ndarray] = field(default_factory=dict)
    result: Mapping[str, Any] | None = None


def backtrack_moves(viewpoints: Sequence[str]) -> list[int]:
    """Indices ``i >= 2`` whose move walked back (``viewpoints[i] == viewpoints[i - 2]``): progress inference.

    A walk back undoes the move before it, so the move right after a walk back is a new
    choice even when it returns to where the walk back started (``a b a b``: only entry 2).
    """
    moves: list[int] = []
    for i in range(2, len(viewpoints)):
        returns = viewpoints[i] == viewpoints[i - 2] and viewpoints[i] != viewpoints[i - 1]
        if returns and (not moves or moves[-1] != i - 1):
            moves.append(i)
    return moves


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


def _array_fields(message: Any) -> tuple[list[ArrayDimension], np.ndarray, int]:
    dims = [ArrayDimension(d.label, int(d.size), int(d.stride)) for d in message.layout.dim]
    return dims, np.asarray(message.data, dtype=np.float32), int(message.layout.data_offset)


def collect_traces(
    contents: BagContents,
    results: Mapping[str, Mapping[str, Any]],
    episodes: Mapping[str, InstructionEpisode],
    per_episode: Mapping[str, Mapping[str, float]],
) -> list[EpisodeTrace]:
    """The trace of every episode of ``results`` (id -> its last ``/episode_result``), in that order.

    A malformed message is a :class:`FormatError` naming the bag, the topic's message index and the field.
    """
    bag = str(contents.path)
    attempts: dict[str, list[_Attempt]] = {}
    counts: Counter[str] = Counter()

    def newest(instr_id: str) -> _Attempt:
        if not attempts.get(instr_id):
            attempts[instr_id] = [_Attempt(None)]  # streams before any recorded announcement
        return attempts[instr_id][-1]

    topics = (
        messages.TOPIC_EPISODE_INSTRUCTION,
        messages.TOPIC_PROGRESS_KEYED,
        messages.TOPIC_TEXT_ATTENTION,
        messages.TOPIC_EPISODE_RESULT,
    )
    for message in contents.messages:
        topic = message.topic
        if topic not in topics:
            continue
        index = counts[topic]
        counts[topic] += 1
        try:
            decoded = message.decode()
        except Exception as error:  # rosbags raises assorted errors on bytes that are not the type's CDR
            raise FormatError(bag, index, topic, f"cannot decode a {message.msgtype}: {error}") from None
        try:
            if topic == messages.TOPIC_EPISODE_INSTRUCTION:
                announced = messages.check_announcement(decoded.key, decoded.value, sys.maxsize)
                attempts.setdefault(announced.instr_id, []).append(_Attempt(announced.instruction))
            elif topic == messages.TOPIC_PROGRESS_KEYED:
                dims, data, _ = _array_fields(decoded)
                key, value = messages.check_progress_keyed(dims, data)
                instr_id, step = messages.parse_key(key, topic, "layout.dim[0].label")
                newest(instr_id).progress[step] = value
            elif topic == messages.TOPIC_TEXT_ATTENTION:
                dims, data, offset = _array_fields(decoded)
                if offset != 0:
                    raise MessageError(topic, "layout.data_offset", f"expected 0, got {offset}")
                key, weights = messages.check_text_attention(dims, data)
                instr_id, step = messages.parse_key(key, topic, "layout.dim[0].label")
                newest(instr_id).attention[step] = weights
            else:
                result = messages.parse_episode_result(decoded.data)
                newest(result["instr_id"]).result = result
        except MessageError as error:
            raise FormatError(bag, index, topic, str(error)) from None

    traces = []
    for instr_id, result in results.items():
        episode = episodes[instr_id]
        # The last attempt that ended in a result (a later one without a result was cut short).
        attempt = next((a for a in reversed(attempts.get(instr_id, [])) if a.result is not None), None)
        if attempt is None:
            attempt = _Attempt(None)
        if result["scan"] != episode.scan:
            problem = f"{result['scan']!r}, but the dataset's episode is in scan {episode.scan!r}"
            raise FormatError(bag, instr_id, f"{messages.TOPIC_EPISODE_RESULT} scan", problem)
        metrics = per_episode.get(instr_id)
        traces.append(
            EpisodeTrace(
                instr_id=instr_id,
                scan=result["scan"],
                instruction=attempt.instruction if attempt.instruction is not None else episode.instruction,
                instruction_recorded=attempt.instruction is not None,
                viewpoints=[str(step[0]) for step in result["trajectory"]],
                status=result["status"],
                reference=tuple(episode.path),
                metrics=None if metrics is None else dict(metrics),
                progress=dict(sorted(attempt.progress.items())),
                attention=dict(sorted(attempt.attention.items())),
            )
        )
    return traces


def check_viewpoints(trace: EpisodeTrace, scan: Scan, bag: str) -> None:
    """Every viewpoint of the walk and of the reference path is one of the scan's."""
    for what, viewpoints in (("trajectory", trace.viewpoints), ("reference path", trace.reference)):
        unknown = [vp for vp in viewpoints if vp not in scan.index]
        if unknown:
            problem = f"{what} viewpoint {unknown[0]!r} is not a viewpoint of scan {trace.scan!r}"
            raise FormatError(bag, trace.instr_id, messages.TOPIC_EPISODE_RESULT, problem)


# -- one episode's picture ----------------------------------------------------------------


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

    ref = np.array([xy[scan.index[vp]] for vp in trace.reference])
    ax.plot(*ref.T, color=REFERENCE_COLOUR, linewidth=6, alpha=0.45, solid_capstyle="round", zorder=3)
    ax.plot([], [], color=REFERENCE_COLOUR, linewidth=6, alpha=0.45, label="reference path")

    walk = np.array([xy[scan.index[vp]] for vp in trace.viewpoints])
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
        ax.text(0.5, 0.5, "no /progress_keyed recorded", transform=ax.transAxes, ha="center", color="0.4")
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
        ax.text(0.5, 0.5, "no /text_attention recorded", transform=ax.transAxes, ha="center", color="0.4")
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


# -- the page -----------------------------------------------------------------------------


def _png_name(instr_id: str, taken: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", instr_id) or "episode"
    name, n = f"{stem}.png", 1
    while name in taken:
        n += 1
        name = f"{stem}_{n}.png"
    taken.add(name)
    return name


def _thumbnail_uri(path: Path) -> str:
    from PIL import Image

    with Image.open(path) as image:
        image.thumbnail((THUMBNAIL_WIDTH, THUMBNAIL_WIDTH * image.height // image.width), Image.Resampling.LANCZOS)
        buffer = io.BytesIO()
        # A palette of 256 colours (octree: keeps the thin coloured lines) makes it ~5x smaller.
        image.convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE).save(buffer, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.2em 1.6em; color: #222; }
h1 { font-size: 1.4em; margin-bottom: 0.2em; }
h2 { font-size: 1.15em; margin-top: 1.4em; }
p.run { color: #555; font-size: 0.9em; margin-top: 0; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.55em; vertical-align: middle; }
th { background: #f0f0f0; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.sortable th { cursor: pointer; user-select: none; }
table.sortable th:hover { background: #e2e8f0; }
th .arrow { color: #888; font-size: 0.8em; }
tr.ok td.success { background: #e3f5e1; }
tr.fail td.success { background: #fbe3e3; }
td.instruction { max-width: 26em; font-size: 0.85em; color: #333; }
td.picture img { display: block; border: 1px solid #ddd; }
.legend span { display: inline-block; margin-right: 1.2em; }
.swatch { display: inline-block; width: 1.6em; height: 0.35em; vertical-align: middle; margin-right: 0.3em; }
"""

_JS = """
document.querySelectorAll("table.sortable").forEach(function (table) {
  table.querySelectorAll("th").forEach(function (th, column) {
    if (th.dataset.sort === "none") return;
    th.addEventListener("click", function () {
      var ascending = th.dataset.order !== "asc";
      table.querySelectorAll("th").forEach(function (h) {
        h.dataset.order = ""; var a = h.querySelector(".arrow"); if (a) a.textContent = "";
      });
      th.dataset.order = ascending ? "asc" : "desc";
      th.querySelector(".arrow").textContent = ascending ? " ▲" : " ▼";
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var key = function (row) {
        var c = row.cells[column];
        return c.dataset.value !== undefined ? c.dataset.value : c.textContent;
      };
      rows.sort(function (a, b) {
        var x = key(a), y = key(b), nx = parseFloat(x), ny = parseFloat(y);
        var c = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y, undefined, {numeric: true});
        return ascending ? c : -c;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
  // index.html#sort=KEY or #sort=KEY:desc opens the page sorted (KEY: a header's data-key).
  var wanted = /^#sort=([a-z_]+)(:desc)?$/.exec(location.hash);
  var th = wanted && table.querySelector('th[data-key="' + wanted[1] + '"]');
  if (th) { th.click(); if (wanted[2]) th.click(); }
});
"""


def _aggregate_table(aggregate: Mapping[str, float]) -> str:
    rows = []
    for key, (abbreviation, name, unit, meaning, number) in METRICS.items():
        value = aggregate.get(key)
        shown = "–" if value is None else number.format(float(value))
        rows.append(
            f"<tr><td><b>{html.escape(abbreviation)}</b></td><td>{html.escape(name)}</td>"
            f'<td class="num">{shown}</td><td>{html.escape(unit)}</td><td>{html.escape(meaning)}</td></tr>'
        )
    episodes = aggregate.get("episodes")
    if episodes is not None:
        rows.append(
            f'<tr><td><b>Episodes</b></td><td>Episodes scored</td><td class="num">{episodes:.0f}</td>'
            "<td>count</td><td>dataset episodes with a result in the bag</td></tr>"
        )
    head = "<tr><th>Abbreviation</th><th>Metric</th><th>Mean over episodes</th><th>Unit</th><th>Meaning</th></tr>"
    return f'<table class="aggregate">\n<thead>{head}</thead>\n<tbody>\n' + "\n".join(rows) + "\n</tbody></table>"


# (key for index.html#sort=KEY[:desc], header, tooltip) of the episode table's sortable columns.
EPISODE_COLUMNS = (
    ("instr_id", "instr_id", "the R2R instruction id"),
    ("scan", "scan", "the Matterport3D scan (house)"),
    ("status", "status", "how the episode ended: stopped, max_steps, timeout, error or cancelled"),
    ("success", "success (SR)", f"success: stopped within {SUCCESS_RADIUS:g} m of the goal (geodesic)"),
    ("ne", "NE (m)", "navigation error: geodesic distance from where it stopped to the goal, metres"),
    ("spl", "SPL", "success weighted by path length, 0–1"),
    ("steps", "steps", "moves the agent made"),
    ("walkbacks", "walk-backs", "moves back to the viewpoint two entries earlier (progress inference's backtracks)"),
    ("instruction", "instruction", "the instruction the agent followed"),
)


def _episode_row(trace: EpisodeTrace, png: str, thumbnail: str) -> str:
    m = trace.metrics or {}

    def number(key: str, fmt: str) -> str:
        if key not in m:
            return '<td class="num" data-value="">–</td>'
        return f'<td class="num" data-value="{float(m[key])!r}">{fmt.format(float(m[key]))}</td>'

    success = m.get("success")
    verdict = "–" if success is None else ("yes" if success else "no")
    row_class = "" if success is None else (' class="ok"' if success else ' class="fail"')
    cells = [
        f"<td>{html.escape(trace.instr_id)}</td>",
        f"<td>{html.escape(trace.scan)}</td>",
        f"<td>{html.escape(trace.status)}</td>",
        f'<td class="success" data-value="{"" if success is None else float(success)!r}">{verdict}</td>',
        number("nav_error", "{:.2f}"),
        number("spl", "{:.3f}"),
        number("steps", "{:.0f}"),
        f'<td class="num">{len(trace.backtracks)}</td>',
        f'<td class="instruction">{html.escape(trace.instruction)}</td>',
        f'<td class="picture"><a href="{html.escape(png)}" title="full picture: {html.escape(png)}">'
        f'<img src="{thumbnail}" width="{THUMBNAIL_WIDTH}" alt="{html.escape(trace.instr_id)}"></a></td>',
    ]
    return f"<tr{row_class}>" + "".join(cells) + "</tr>"


def _legend() -> str:
    items = [
        (REFERENCE_COLOUR, "reference path"),
        (WALK_COLOUR, "agent's walk"),
        (BACKTRACK_COLOUR, "walk-back (dashed, curved)"),
        (GOAL_COLOUR, f"goal (★) with its {SUCCESS_RADIUS:g} m success circle"),
        (STOP_COLOUR, "where the agent stopped (✕); ○ start"),
    ]
    spans = "".join(f'<span><i class="swatch" style="background:{c}"></i>{html.escape(t)}</span>' for c, t in items)
    return f'<p class="legend">{spans}</p>'


def render_page(
    traces: Sequence[EpisodeTrace],
    pictures: Sequence[tuple[str, str]],
    aggregate: Mapping[str, float],
    run_info: Mapping[str, str],
) -> str:
    """The self-contained ``index.html``: ``pictures`` holds (PNG file name, thumbnail data URI) per trace."""
    info = " · ".join(f"{html.escape(k)}: {html.escape(str(v))}" for k, v in run_info.items() if v)
    headers = "".join(
        f'<th data-key="{key}" title="{html.escape(tip)}">{html.escape(name)}<span class="arrow"></span></th>'
        for key, name, tip in EPISODE_COLUMNS
    )
    headers += '<th data-sort="none">picture (click for the full PNG)</th>'
    rows = "\n".join(_episode_row(t, png, uri) for t, (png, uri) in zip(traces, pictures, strict=True))
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>Self-monitoring agent: episode report</title>
<style>{_CSS}</style>
</head>
<body>
<h1>Self-monitoring navigation agent: episode report</h1>
<p class="run">{info}</p>
<h2>Aggregate metrics</h2>
{_aggregate_table(aggregate)}
<h2>Episodes ({len(traces)})</h2>
<p>Click a column header to sort (again to reverse; <code>index.html#sort=success:desc</code> opens
it sorted). Each picture: the house graph from above
(the goal's floor prominent, other floors faint), the progress monitor per step and the
text attention per step over the instruction's words.</p>
{_legend()}
<table class="sortable episodes">
<thead><tr>{headers}</tr></thead>
<tbody>
{rows}
</tbody>
</table>
<script>{_JS}</script>
</body>
</html>
"""


def write_report(
    out_dir: Path,
    traces: Sequence[EpisodeTrace],
    world: World,
    aggregate: Mapping[str, float],
    run_info: Mapping[str, str],
    bag: str,
    progress: bool = True,
) -> Path:
    """One PNG per trace and ``index.html`` in ``out_dir`` (created if missing); the page's path."""
    from tqdm import tqdm

    if not traces:
        raise ReportError(f"{bag}: no dataset episode to draw")
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportError(f"{out_dir}: exists and is not a directory (the report is a directory)")
    for trace in traces:
        if trace.scan not in world:
            raise FormatError(bag, trace.instr_id, messages.TOPIC_EPISODE_RESULT, f"unknown scan {trace.scan!r}")
        check_viewpoints(trace, world[trace.scan], bag)
    out_dir.mkdir(parents=True, exist_ok=True)
    taken: set[str] = {INDEX_FILE}
    pictures = []
    for trace in tqdm(traces, desc="report", unit="episode", file=sys.stderr, disable=not progress):
        name = _png_name(trace.instr_id, taken)
        render_episode(trace, world[trace.scan], out_dir / name)
        pictures.append((name, _thumbnail_uri(out_dir / name)))
    page = render_page(traces, pictures, aggregate, {**run_info, "written": f"{datetime.now():%Y-%m-%d %H:%M}"})
    index = out_dir / INDEX_FILE
    partial = out_dir / (INDEX_FILE + ".partial")
    partial.write_text(page, encoding="utf-8")
    partial.replace(index)
    return index


def run_info(contents: BagContents, custom_prefix: str, feature_source: str) -> dict[str, str]:
    """The run's labels for the page's header, from the bag's metadata."""
    custom = contents.custom_data
    files = custom.get(custom_prefix + "episode_files", "")
    try:
        episode_files = ", ".join(Path(p).name for p in json.loads(files)) if files else ""
    except (ValueError, TypeError):
        episode_files = files
    return {
        "bag": str(contents.path) + ("" if contents.complete else " (incomplete: " + str(contents.problem) + ")"),
        "mode": custom.get(custom_prefix + "mode", ""),
        "checkpoint": Path(custom.get(custom_prefix + "checkpoint", "")).name,
        "episodes file": episode_files,
        "features": feature_source,
    }
