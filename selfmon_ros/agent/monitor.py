"""How good the progress monitor is: its estimate against the true progress, and what a fall in it predicts.

The monitor is trained towards ``graph_sim.env.progress_target`` (1 - d/d0, 1 within the
checkpoint's ``progress_radius`` of the goal, 3 m by default), and is measured against it.
Over every decoder step of a run this measures how its estimate p in [-1, 1] follows that
target (Pearson and Spearman correlation, mean absolute error, a calibration table by
estimate), how well a fall of the estimate between two consecutive viewpoints predicts that
the move took the agent farther from the goal (AUROC: 0.5 is chance), and why the failed
episodes failed.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from graph_sim.env import SUCCESS_RADIUS, progress_target
from graph_sim.formats import InstructionEpisode
from graph_sim.world import World
from selfmon_ros.agent.decoding import EVENT_BACKTRACK, EVENT_MAX_STEPS, EVENT_STOP
from selfmon_ros.agent.inference import InferenceResult

CALIBRATION_BINS = np.linspace(-1.0, 1.0, 11)
PASSED, STOPPED_SHORT, NEVER_NEAR = "passed the goal without stopping", "stopped short", "never near the goal"
FAILURE_KINDS = (PASSED, STOPPED_SHORT, NEVER_NEAR)


def evaluated_steps(
    result: InferenceResult, world: World, episodes: Sequence[InstructionEpisode], radius: float = SUCCESS_RADIUS
) -> list[list[dict]]:
    """Per episode, its decoder steps in order: estimate, target and distance to the goal there.

    A record right after a walk back re-uses the estimate of the viewpoint walked back to: not a new step.
    """
    by_id = {e.instr_id: e for e in episodes}
    walks = []
    for decoded in result.episodes:
        episode = by_id[decoded.instr_id]
        scan, goal = world[episode.scan], episode.path[-1]
        start_distance = scan.distance(episode.path[0], goal)
        steps, resumed = [], False
        for record in decoded.records:
            if not resumed and record["progress"] is not None:
                distance = scan.distance(record["viewpoint"], goal)
                target = progress_target(distance, start_distance, radius)
                steps.append({"estimate": record["progress"], "target": target, "distance": distance})
            resumed = record["event"] == EVENT_BACKTRACK
        walks.append(steps)
    return walks


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for ``positive`` (ties count half); None without both classes."""
    count_positive, count_negative = int(positive.sum()), int((~positive).sum())
    if not count_positive or not count_negative:
        return None
    ranks = stats.rankdata(scores)
    return float(
        (ranks[positive].sum() - count_positive * (count_positive + 1) / 2) / (count_positive * count_negative)
    )


def failure(decoded: Any, episode: InstructionEpisode, world: World) -> str | None:
    """Why an episode failed (None if it succeeded), from its final path and how it ended."""
    scan, goal = world[episode.scan], episode.path[-1]
    distances = [scan.distance(step[0], goal) for step in decoded.final]
    if distances[-1] < SUCCESS_RADIUS:
        return None
    if min(distances) < SUCCESS_RADIUS:
        return PASSED
    ended = decoded.records[-1]["event"] if decoded.records else EVENT_MAX_STEPS
    return STOPPED_SHORT if ended == EVENT_STOP else NEVER_NEAR


def monitor_quality(
    result: InferenceResult, world: World, episodes: Sequence[InstructionEpisode], radius: float = SUCCESS_RADIUS
) -> dict[str, Any]:
    """The figures of the module docstring for one decoded split (``radius``: the target's, as trained)."""
    walks = evaluated_steps(result, world, episodes, radius)
    estimate = np.array([s["estimate"] for walk in walks for s in walk])
    target = np.array([s["target"] for walk in walks for s in walk])
    falls = np.array([a["estimate"] - b["estimate"] for walk in walks for a, b in zip(walk, walk[1:], strict=False)])
    away = np.array([b["distance"] > a["distance"] for walk in walks for a, b in zip(walk, walk[1:], strict=False)])
    bins = np.clip(np.digitize(estimate, CALIBRATION_BINS[1:-1]), 0, len(CALIBRATION_BINS) - 2)
    calibration = [
        {
            "estimate_from": float(CALIBRATION_BINS[b]),
            "estimate_to": float(CALIBRATION_BINS[b + 1]),
            "steps": int((bins == b).sum()),
            "mean_estimate": float(estimate[bins == b].mean()) if (bins == b).any() else None,
            "mean_target": float(target[bins == b].mean()) if (bins == b).any() else None,
        }
        for b in range(len(CALIBRATION_BINS) - 1)
    ]
    by_id = {e.instr_id: e for e in episodes}
    failures = Counter(failure(d, by_id[d.instr_id], world) for d in result.episodes)
    failures.pop(None, None)
    return {
        "mode": result.mode,
        "steps": int(estimate.size),
        "pearson": float(stats.pearsonr(estimate, target)[0]),
        "spearman": float(stats.spearmanr(estimate, target)[0]),
        "mean_absolute_error": float(np.abs(estimate - target).mean()),
        "moves": int(falls.size),
        "moves_away": int(away.sum()),
        "fall_predicts_away_auroc": auroc(falls, away),
        "calibration": calibration,
        "episodes": len(result.episodes),
        "failures": {kind: failures.get(kind, 0) for kind in FAILURE_KINDS},
    }


def plot_calibration(quality: dict[str, dict[str, Any]], path: Path) -> None:
    """Mean target against mean estimate per estimate bin, one line per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([-1, 1], [-1, 1], color="grey", linestyle="--", linewidth=1, label="perfectly calibrated")
    for split, figures in quality.items():
        rows = [r for r in figures["calibration"] if r["steps"]]
        ax.plot([r["mean_estimate"] for r in rows], [r["mean_target"] for r in rows], marker="o", label=split)
    ax.set_xlabel("progress monitor estimate (mean per bin)")
    ax.set_ylabel("true progress target, 1 - d/d0 (mean per bin)")
    ax.set_title("Calibration of the progress monitor")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
