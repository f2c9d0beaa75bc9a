"""``evaluate --report DIR``: pictures of a recorded run, one PNG per episode and an ``index.html``.

Collects each episode's streams from the bag and writes the figures (:mod:`selfmon_ros.report_figures`)
and the page (:mod:`selfmon_ros.report_page`); what they show: README.md, "Evaluating over ROS".
An episode's streams are those of its last attempt with a result: an ``/episode_instruction`` starts an
attempt, the keyed topics (msg_docs/topics.md) fill its episode's newest attempt, the result closes it.
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from graph_sim.formats import FormatError, InstructionEpisode, atomic_output
from graph_sim.world import Scan, World
from selfmon_ros import batch_messages, episode_messages, messages, monitor_messages
from selfmon_ros.bag import BagContents
from selfmon_ros.messages import ArrayDimension, MessageError
from selfmon_ros.report_figures import PNG_SIZE, render_episode, token_labels
from selfmon_ros.report_page import THUMBNAIL_WIDTH, render_page, thumbnail_uri

__all__ = [  # PNG_SIZE, THUMBNAIL_WIDTH and token_labels are re-exported for the report's callers
    "PNG_SIZE",
    "THUMBNAIL_WIDTH",
    "EpisodeTrace",
    "ReportError",
    "backtrack_moves",
    "check_viewpoints",
    "collect_traces",
    "run_info",
    "token_labels",
    "write_report",
]

INDEX_FILE = "index.html"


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
        messages.TOPIC_PROGRESS_BATCH,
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
                announced = episode_messages.check_announcement(decoded.key, decoded.value, sys.maxsize)
                attempts.setdefault(announced.instr_id, []).append(_Attempt(announced.instruction))
            elif topic == messages.TOPIC_PROGRESS_KEYED:
                dims, data, _ = _array_fields(decoded)
                key, value = monitor_messages.check_progress_keyed(dims, data)
                instr_id, step = messages.parse_key(key, topic, "layout.dim[0].label")
                newest(instr_id).progress[step] = value
            elif topic == messages.TOPIC_PROGRESS_BATCH:
                for key, value in batch_messages.check_progress_batch(
                    decoded.header.frame_id, decoded.name, decoded.position
                ):
                    instr_id, step = messages.parse_key(key, topic, "name[]")
                    newest(instr_id).progress[step] = value
            elif topic == messages.TOPIC_TEXT_ATTENTION:
                dims, data, offset = _array_fields(decoded)
                if offset != 0:
                    raise MessageError(topic, "layout.data_offset", f"expected 0, got {offset}")
                key, weights = monitor_messages.check_text_attention(dims, data)
                instr_id, step = messages.parse_key(key, topic, "layout.dim[0].label")
                newest(instr_id).attention[step] = weights
            else:
                result = episode_messages.parse_episode_result(decoded.data)
                newest(result["instr_id"]).result = result
        except MessageError as error:
            raise FormatError(bag, index, topic, str(error)) from None

    traces = []
    for instr_id, result in results.items():
        episode = episodes[instr_id]
        # The last attempt that ended in a result (a later one without a result was cut short).
        attempt = next((a for a in reversed(attempts.get(instr_id, [])) if a.result is not None), _Attempt(None))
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


# -- the report directory -----------------------------------------------------------------


def _png_name(instr_id: str, taken: set[str]) -> str:
    """A file name of the episode's PNG that is safe in a directory and an ``href``, and not yet ``taken``."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", instr_id) or "episode"
    name, n = f"{stem}.png", 1
    while name in taken:
        n += 1
        name = f"{stem}_{n}.png"
    taken.add(name)
    return name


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
        pictures.append((name, thumbnail_uri(out_dir / name)))
    page = render_page(traces, pictures, aggregate, {**run_info, "written": f"{datetime.now():%Y-%m-%d %H:%M}"})
    with atomic_output(out_dir / INDEX_FILE) as stream:
        stream.write(page)
    return out_dir / INDEX_FILE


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
