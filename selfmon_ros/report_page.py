"""The report's self-contained ``index.html``: the aggregate metrics spelled out and one sortable row
per episode, its thumbnail linking to the episode's PNG (no network: data URIs, inline CSS and JS).

What the page shows: README.md, "Evaluating over ROS".
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path
from typing import TYPE_CHECKING

from graph_sim.env import SUCCESS_RADIUS
from selfmon_ros.report_figures import BACKTRACK_COLOUR, GOAL_COLOUR, REFERENCE_COLOUR, STOP_COLOUR, WALK_COLOUR

if TYPE_CHECKING:
    from selfmon_ros.report import EpisodeTrace

THUMBNAIL_WIDTH = 360
_SCORE = "score (0–1)"
_FRACTION = "fraction of episodes (0–1)"

# Aggregate metrics: key of graph_sim's metrics -> (abbreviation, full name, unit, meaning, number format).
METRICS: dict[str, tuple[str, str, str, str, str]] = {
    "nav_error": (
        "NE",
        "Navigation error",
        "metres",
        "geodesic distance (along the graph) from where the agent stopped to the goal; lower is better",
        "{:.2f}",
    ),
    "success": ("SR", "Success rate", _FRACTION, f"episodes that stopped with NE < {SUCCESS_RADIUS:g} m", "{:.3f}"),
    "oracle_success": (
        "OSR",
        "Oracle success rate",
        _FRACTION,
        f"episodes whose walk came within {SUCCESS_RADIUS:g} m of the goal at some step",
        "{:.3f}",
    ),
    "spl": (
        "SPL",
        "Success weighted by (normalised inverse) path length",
        _SCORE,
        "success × shortest-path length / max(walked length, shortest-path length)",
        "{:.3f}",
    ),
    "ndtw": (
        "nDTW",
        "Normalised dynamic time warping",
        _SCORE,
        "how closely the walk follows the reference path, in order",
        "{:.3f}",
    ),
    "sdtw": ("SDTW", "Success weighted by nDTW", _SCORE, "nDTW of the successful episodes, 0 otherwise", "{:.3f}"),
    "cls": (
        "CLS",
        "Coverage weighted by length score",
        _SCORE,
        "how much of the reference path the walk covers, penalising a walk of another length",
        "{:.3f}",
    ),
    "length": ("TL", "Trajectory length", "metres", "length of the walk, walk-backs included", "{:.2f}"),
    "steps": ("Steps", "Number of steps", "moves per episode", "moves the agent made, walk-backs included", "{:.2f}"),
}


def thumbnail_uri(path: Path) -> str:
    """The PNG at ``path`` as a :data:`THUMBNAIL_WIDTH` pixels wide data URI."""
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
            f"<tr><td><b>{escape(abbreviation)}</b></td><td>{escape(name)}</td>"
            f'<td class="num">{shown}</td><td>{escape(unit)}</td><td>{escape(meaning)}</td></tr>'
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
        value = float(m[key])
        return f'<td class="num" data-value="{value!r}">{fmt.format(value)}</td>'

    success = m.get("success")
    verdict = "–" if success is None else ("yes" if success else "no")
    row_class = "" if success is None else (' class="ok"' if success else ' class="fail"')
    cells = [
        f"<td>{escape(trace.instr_id)}</td>",
        f"<td>{escape(trace.scan)}</td>",
        f"<td>{escape(trace.status)}</td>",
        f'<td class="success" data-value="{"" if success is None else float(success)!r}">{verdict}</td>',
        number("nav_error", "{:.2f}"),
        number("spl", "{:.3f}"),
        number("steps", "{:.0f}"),
        f'<td class="num">{len(trace.backtracks)}</td>',
        f'<td class="instruction">{escape(trace.instruction)}</td>',
        f'<td class="picture"><a href="{escape(png)}" title="full picture: {escape(png)}">'
        f'<img src="{thumbnail}" width="{THUMBNAIL_WIDTH}" alt="{escape(trace.instr_id)}"></a></td>',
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
    spans = "".join(f'<span><i class="swatch" style="background:{c}"></i>{escape(t)}</span>' for c, t in items)
    return f'<p class="legend">{spans}</p>'


def render_page(
    traces: Sequence[EpisodeTrace],
    pictures: Sequence[tuple[str, str]],
    aggregate: Mapping[str, float],
    run_info: Mapping[str, str],
) -> str:
    """The self-contained ``index.html``: ``pictures`` holds (PNG file name, thumbnail data URI) per trace."""
    info = " · ".join(f"{escape(k)}: {escape(str(v))}" for k, v in run_info.items() if v)
    headers = "".join(
        f'<th data-key="{key}" title="{escape(tip)}">{escape(name)}<span class="arrow"></span></th>'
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
