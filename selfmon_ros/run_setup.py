"""What an ``evaluate`` run gives its nodes and its bag, from the command line (no ROS, no torch).

The dataset with its feature source settled, the episodes the sim will select, what the
checkpoint allows, each node's parameters, and the bag's metadata (the dataset read back
from it by ``--from-bag`` and bench/bench_ros.py). Options: README, "Evaluating over ROS".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from graph_sim import dataset, formats
from graph_sim.features import COMPUTED_SOURCES, SOURCE_DIMS
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import ORIENTATION_DIM
from selfmon_ros import messages
from selfmon_ros.agent.checkpoint_header import checkpoint_file, read_config
from selfmon_ros.agent.modes import max_moves

if TYPE_CHECKING:
    from selfmon_ros.bag import BagContents

CUSTOM_PREFIX = "selfmon_ros."  # metadata.yaml custom_data keys written by evaluate


# -- dataset ----------------------------------------------------------------------------


@dataclass
class Selection:
    """The dataset files and the episodes to run, as the sim will select them."""

    paths: dataset.DatasetPaths
    selected: list[InstructionEpisode]


def select_episodes(paths: dataset.DatasetPaths, instr_ids: Sequence[str] | None, max_episodes: int) -> Selection:
    """The episodes the sim will run, by its rules (:func:`graph_sim.dataset.select_episodes`)."""
    paths.check()
    episodes = formats.expand_instructions(paths.load_episodes())
    files = ", ".join(str(p) for p in paths.episodes)
    return Selection(paths, dataset.select_episodes(episodes, instr_ids or (), max_episodes, files))


def resolve_features(
    paths: dataset.DatasetPaths, view_features: str, features_option: Path | None = None
) -> dataset.DatasetPaths:
    """``paths`` with the feature source settled: the one named, else the checkpoint's ``view_features``.

    The result names its source and file explicitly, so the sim reads exactly what the bag
    records. ``features_option`` is an explicit ``--features``: with no ``--feature-source``
    and a checkpoint trained on a computed source it would be silently unread, so it is refused.
    """
    if paths.feature_source is None and view_features in COMPUTED_SOURCES and features_option is not None:
        raise ValueError(
            f"--features {features_option} is not read: the checkpoint's view_features is "
            f"{view_features!r} (computed from the graphs); add --feature-source tsv to use the file"
        )
    spec = paths.feature_spec(view_features)
    spec.check()
    return dataclasses.replace(paths, features=spec.path, feature_source=spec.source)


def check_view_width(paths: dataset.DatasetPaths, view_dim: int, view_features: str) -> None:
    """A computed source's D against the checkpoint's, before any process starts (a file's D the sim checks)."""
    source = paths.feature_source
    if source in COMPUTED_SOURCES and SOURCE_DIMS[source] != view_dim:
        raise ValueError(
            f"--feature-source {source} gives D = {SOURCE_DIMS[source]} values per view, but the "
            f"checkpoint expects D = {view_dim} (feature_dim {view_dim + ORIENTATION_DIM}, "
            f"view_features {view_features!r})"
        )


def dataset_given(args: argparse.Namespace) -> bool:
    """Whether a dataset option was given (``--from-bag`` then scores against it, not the bag's)."""
    return any(getattr(args, name) is not None for name in ("dataset", "split", "connectivity", "episodes", "features"))


# -- the bag's metadata -------------------------------------------------------------------


def bag_metadata(
    mode: str, checkpoint: Path, paths: dataset.DatasetPaths, instr_ids: Sequence[str], domain_id: int
) -> dict[str, str]:
    """The run as the bag's custom data: enough to score it again without the command line."""
    return {
        CUSTOM_PREFIX + "mode": mode,
        CUSTOM_PREFIX + "checkpoint": str(checkpoint.resolve()),
        CUSTOM_PREFIX + "connectivity": str(paths.connectivity.resolve()),
        CUSTOM_PREFIX + "episode_files": json.dumps([str(p.resolve()) for p in paths.episodes]),
        CUSTOM_PREFIX + "features": "" if paths.features is None else str(paths.features.resolve()),
        CUSTOM_PREFIX + "feature_source": paths.feature_source or "",
        CUSTOM_PREFIX + "episodes": str(len(instr_ids)),
        CUSTOM_PREFIX + "instr_ids": json.dumps(list(instr_ids)),  # the order figures are summed in, from the bag too
        CUSTOM_PREFIX + "domain_id": str(domain_id),
    }


def recorded_paths(custom: Mapping[str, str]) -> dataset.DatasetPaths | None:
    """The dataset a bag's run used (its metadata's custom data), or None if it is not recorded."""
    try:
        features = custom.get(CUSTOM_PREFIX + "features") or None
        return dataset.DatasetPaths(
            Path(custom[CUSTOM_PREFIX + "connectivity"]),
            tuple(Path(p) for p in json.loads(custom[CUSTOM_PREFIX + "episode_files"])),
            Path(features) if features else None,
            custom.get(CUSTOM_PREFIX + "feature_source") or None,
        )
    except (KeyError, ValueError, TypeError):
        return None


def recorded_order(contents: BagContents, dataset_ids: Collection[str]) -> list[str]:
    """The dataset's ids in the live run's order, the order its figures were summed in, then the rest.

    An older bag does not record the order: then the order the sim announced its episodes in.
    """
    recorded = contents.custom_data.get(CUSTOM_PREFIX + "instr_ids")
    if recorded is not None:
        announced = dict.fromkeys(json.loads(recorded))
    else:
        announced = dict.fromkeys(m.decode().key for m in contents.on(messages.TOPIC_EPISODE_INSTRUCTION))
    return [*(i for i in announced if i in dataset_ids), *(i for i in dataset_ids if i not in announced)]


# -- the checkpoint and the nodes' parameters ---------------------------------------------


@dataclass(frozen=True)
class CheckpointLimits:
    """What the run takes from the agent's checkpoint."""

    path: Path
    max_steps: int  # the sim's: enough for the agent to finish every episode
    view_features: str  # the feature source it was trained on
    view_dim: int  # D, the view part of its candidate features


def checkpoint_limits(args: argparse.Namespace) -> CheckpointLimits:
    """The checkpoint to give the agent, the sim's max_steps that lets it finish every episode, its features."""
    path = checkpoint_file(args.checkpoint or "", "--checkpoint")
    cfg = read_config(path)
    backtracks = None if args.max_backtracks < 0 else args.max_backtracks
    moves = max_moves(cfg.max_steps, args.mode, backtracks, args.rollback_width)
    return CheckpointLimits(path, args.max_steps or moves, cfg.view_features, cfg.view_dim)


def sim_parameters(
    selection: Selection,
    args: argparse.Namespace,
    max_steps: int,
    view_dim: int = 0,
    instr_ids: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The sim's parameters; ``view_dim`` > 0 makes it check the features' D (0 = no check).

    ``instr_ids`` (a restarted sim: the episodes without a result yet) replaces the selection options.
    """
    paths = selection.paths
    parameters: dict[str, Any] = {
        "connectivity_dir": str(paths.connectivity),
        "episodes_files": [str(p) for p in paths.episodes],
        "max_episodes": 0 if instr_ids is not None else args.max_episodes,
        "max_steps": max_steps,
        "step_timeout": float(args.step_timeout),
        "exit_when_done": True,
        "concurrent_episodes": args.concurrent_episodes,
        "step_batches": args.step_batches,
        "recorders": 1,  # evaluate's own: the sim waits until it reads every topic
        "start_delay": 0.0,  # it waits for the agent and the recorder: no fixed delay on top
        **_unrecorded(args),
    }
    if paths.features is not None:
        parameters["features_file"] = str(paths.features)
    if paths.feature_source is not None:
        parameters["feature_source"] = paths.feature_source
    if view_dim > 0:
        parameters["feature_dim"] = view_dim
    episodes = instr_ids if instr_ids is not None else args.instr_ids
    if episodes:
        parameters["episodes"] = list(episodes)
    return parameters


def agent_parameters(args: argparse.Namespace, checkpoint: Path) -> dict[str, Any]:
    return {
        "checkpoint": str(checkpoint),
        "mode": args.mode,
        "device": args.device,
        "max_backtracks": args.max_backtracks,
        "progress_margin": float(args.progress_margin),
        "rollback_width": args.rollback_width,
        "threads": args.agent_threads,
        "cache_mb": float(args.agent_cache_mb),
        "weight_precision": args.weight_precision,
        "concurrent_episodes": args.concurrent_episodes,
        "recorders": 1,  # evaluate's own: the agent advertises its answers once it reads every topic
        **_unrecorded(args),
    }


def _unrecorded(args: argparse.Namespace) -> dict[str, Any]:
    """The topics evaluate's recorder leaves out, as a node parameter (absent when none: an empty
    list in a params file has no type)."""
    return {"unrecorded_topics": list(args.exclude_topics)} if args.exclude_topics else {}
