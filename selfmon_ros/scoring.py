"""The figures of an ``evaluate`` run from its ``/episode_result`` messages (no ROS).

Live, the sim's own metrics are summed (:func:`score_recorded`); from a bag they are
recomputed from the trajectories the sim accepted (:func:`score_trajectories`), by the one
rule both use, :func:`selfmon_ros.episode_messages.score_episode`. The failure rule:
msg_docs/episode_result.md.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from graph_sim import metrics
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.world import World
from selfmon_ros import episode_messages, messages
from selfmon_ros.bag import BagContents
from selfmon_ros.episode_messages import STATUS_ERROR
from selfmon_ros.messages import MessageError


@dataclass(frozen=True)
class Scored:
    """The figures of one run: per-episode metrics (in episode order) and their means."""

    per_episode: dict[str, dict[str, float]]
    aggregate: dict[str, float]
    statuses: dict[str, int]

    def to_json(self, **extra: Any) -> dict[str, Any]:
        return {**extra, "aggregate": self.aggregate, "statuses": self.statuses, "episodes": self.per_episode}


def dataset_results(results: Sequence[Mapping[str, Any]], dataset_ids: Sequence[str]) -> dict[str, Mapping[str, Any]]:
    """The result of every dataset episode, in the order of ``dataset_ids``; a repeated id keeps its last result.

    Not in the order they finished: with concurrent episodes that varies, and aggregates
    summed in another order differ in their last bits. Free episodes (started by a human,
    no reference path) and ids outside the dataset are left out.
    """
    latest = {result["instr_id"]: result for result in results}
    return {instr_id: latest[instr_id] for instr_id in dataset_ids if instr_id in latest}


def score_recorded(results: Mapping[str, Mapping[str, Any]]) -> Scored:
    """The figures the sim published (the live evaluation).

    A result without metrics (an ``error`` the sim could not score) counts in the statuses only.
    """
    missing = [i for i, r in results.items() if "metrics" not in r and r["status"] != STATUS_ERROR]
    if missing:
        raise ValueError(f"{messages.TOPIC_EPISODE_RESULT} without metrics for dataset episodes {missing[:5]}")
    return _scored({i: dict(r["metrics"]) for i, r in results.items() if "metrics" in r}, results)


def score_trajectories(
    results: Mapping[str, Mapping[str, Any]], episodes: Mapping[str, InstructionEpisode], world: World
) -> tuple[Scored, list[str]]:
    """The figures recomputed from the trajectories; also the ids whose recorded metrics differ."""
    per_episode: dict[str, dict[str, float]] = {}
    for instr_id, result in results.items():
        episode = episodes[instr_id]
        if result["scan"] != episode.scan:
            problem = f"{result['scan']!r}, but the dataset's episode is in scan {episode.scan!r}"
            raise FormatError(messages.TOPIC_EPISODE_RESULT, instr_id, "scan", problem)
        trajectory = [step[0] for step in result["trajectory"]]
        scores = episode_messages.score_episode(
            trajectory, episode.path, world.distance_fn(episode.scan), result["status"]
        )
        per_episode[instr_id] = scores.as_dict()
    disagreeing = [i for i, r in results.items() if "metrics" in r and r["metrics"] != per_episode[i]]
    return _scored(per_episode, results), disagreeing


def _scored(per_episode: dict[str, dict[str, float]], results: Mapping[str, Mapping[str, Any]]) -> Scored:
    if not per_episode:
        raise ValueError("no dataset episode finished: nothing to score")
    aggregate = metrics.aggregate([metrics.EpisodeMetrics(**values) for values in per_episode.values()])
    statuses = dict(Counter(result["status"] for result in results.values()))
    return Scored(per_episode, aggregate, statuses)


def results_in_bag(contents: BagContents) -> list[dict[str, Any]]:
    """The bag's decoded ``/episode_result`` JSON texts; a malformed one is an error naming the bag."""
    results = []
    for index, message in enumerate(contents.on(messages.TOPIC_EPISODE_RESULT)):
        try:
            results.append(episode_messages.parse_episode_result(message.decode().data))
        except MessageError as error:
            raise FormatError(str(contents.path), index, messages.TOPIC_EPISODE_RESULT, str(error)) from None
    return results


def format_table(name: str, scored: Scored) -> str:
    return metrics.format_table({name: scored.aggregate}, columns=metrics.AGGREGATE_TABLE_COLUMNS)


def write_json(path: Path | None, scored: Scored, **extra: Any) -> None:
    """``--metrics-json``: written beside and then renamed, so a reader never sees half a file."""
    if path is None:
        return
    partial_path = path.with_name(path.name + ".partial")
    partial_path.write_text(json.dumps(scored.to_json(**extra), indent=1) + "\n")
    partial_path.replace(path)
