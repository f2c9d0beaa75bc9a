"""Where a dataset lives: connectivity graphs, episode split files, view features.

Every command takes a dataset by path, so a real R2R download, the embedded synthetic
benchmark (the default, :func:`default_dataset_dir`) and any other split file in the same
formats are used the same way:

* ``--dataset DIR --split NAME`` reads ``DIR/connectivity/``, ``DIR/R2R_NAME.json`` and,
  if present, ``DIR/features.tsv``;
* ``--connectivity DIR --episodes FILE [FILE ...] [--features TSV]`` names each part.

``--feature-source`` picks where view features come from (:mod:`graph_sim.features`); the
computed ones need no features file. :func:`path_problems` is the one place a reference path
is checked against the graphs (at start-up by :func:`check_reference_paths`, and by ``graph_sim stats``).
"""

from __future__ import annotations

import argparse
import math
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from graph_sim import formats
from graph_sim.features import (
    COMPUTED_SOURCES,
    FEATURE_SOURCES,
    ComputedFeatures,
    FeatureSpec,
    FeatureStore,
    feature_spec,
)
from graph_sim.world import World

FEATURES_FILE = "features.tsv"


def default_dataset_dir() -> Path:
    """``$SELFMON_DATA_DIR``, else ``~/.cache/selfmon_ros/synthetic`` (the generated default world)."""
    env = os.environ.get("SELFMON_DATA_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "selfmon_ros" / "synthetic"


SPLIT_FILE_PREFIX = "R2R_"


def split_file(dataset_dir: Path, split: str) -> Path:
    return Path(dataset_dir) / f"{SPLIT_FILE_PREFIX}{split}.json"


def split_name(path: Path) -> str:
    """A split's name from its file: ``R2R_val_seen.json`` -> ``val_seen``, ``walks.json`` -> ``walks``."""
    stem = Path(path).stem
    return stem[len(SPLIT_FILE_PREFIX) :] if stem.startswith(SPLIT_FILE_PREFIX) else stem


def named_episode_files(values: Sequence[str]) -> dict[str, tuple[Path, ...]]:
    """``[NAME=]FILE`` arguments -> split name -> files (NAME defaults to :func:`split_name`)."""
    named: dict[str, list[Path]] = {}
    for value in values:
        name, sep, file = str(value).partition("=")
        path = Path(file if sep else value)
        named.setdefault(name if sep else split_name(path), []).append(path)
    return {k: tuple(v) for k, v in named.items()}


@dataclass(frozen=True)
class DatasetPaths:
    """The files that make up one evaluation or training set."""

    connectivity: Path
    episodes: tuple[Path, ...]
    features: Path | None
    feature_source: str | None = None  # None: tsv from ``features`` (see graph_sim.features.feature_spec)

    def feature_spec(self, default_source: str | None = None) -> FeatureSpec:
        """The feature source: the one named, else ``default_source`` (e.g. a checkpoint's), else tsv."""
        source = self.feature_source or default_source
        if source in COMPUTED_SOURCES and self.feature_source is None:
            return FeatureSpec(source)  # a dataset directory's own features.tsv is simply not used
        return feature_spec(None if source == "tsv" else source, self.features)

    def check(self) -> None:
        """Fail early, naming the missing file, rather than deep inside a loader."""
        if not self.connectivity.is_dir():
            raise FileNotFoundError(f"connectivity directory not found: {self.connectivity}")
        for path in self.episodes:
            if not path.is_file():
                raise FileNotFoundError(f"episode file not found: {path}")
        if self.features is not None and not self.features.is_file():
            raise FileNotFoundError(f"features file not found: {self.features}")

    def load_episodes(self) -> list[formats.Episode]:
        return formats.load_episodes_many(self.episodes)

    def load_world(self, episodes: Sequence[formats.Episode] | None = None) -> World:
        """The scans the episodes use (all scans when no episodes are given)."""
        scans = sorted({e.scan for e in episodes}) if episodes is not None else None
        return World.from_connectivity_dir(self.connectivity, scans)

    def open_features(
        self, episodes: Sequence[formats.Episode] | None = None, default_source: str | None = None
    ) -> FeatureStore | ComputedFeatures:
        """A reader of the view features of the episodes' scans (all scans when none are given)."""
        spec = self.feature_spec(default_source)
        if spec.path is not None:
            return spec.open(self.connectivity, ())
        if episodes is not None:
            return spec.open(self.connectivity, {e.scan for e in episodes})
        graphs = self.connectivity.glob(f"*{formats.CONNECTIVITY_SUFFIX}")
        return spec.open(self.connectivity, {formats.scan_name_from_path(p) for p in graphs})


def add_dataset_arguments(parser: argparse.ArgumentParser, default_split: str | None = "val_unseen") -> None:
    group = parser.add_argument_group("dataset (by directory and split, or by files)")
    group.add_argument(
        "--dataset", type=Path, help="dataset directory (default: the synthetic benchmark, $SELFMON_DATA_DIR)"
    )
    split_help = f"split name: reads DATASET/R2R_<split>.json; repeatable (default: {default_split})"
    group.add_argument("--split", action="append", help=split_help)
    group.add_argument("--connectivity", type=Path, default=None, help="connectivity directory (overrides --dataset)")
    group.add_argument("--episodes", type=Path, nargs="+", default=None, help="R2R episode file(s) (override --split)")
    group.add_argument("--features", type=Path, default=None, help="view features TSV (default: DATASET/features.tsv)")
    group.add_argument(
        "--feature-source",
        choices=FEATURE_SOURCES,
        default=None,
        help="where view features come from: tsv (--features), synthetic (the embedded world), "
        "geometry or orientation (computed from the graphs, no images; see graph_sim.features)",
    )
    parser.set_defaults(_default_split=default_split)


def dataset_from_args(args: argparse.Namespace) -> DatasetPaths:
    """The dataset named by the options of :func:`add_dataset_arguments`."""
    return resolve_dataset(
        dataset=args.dataset,
        splits=args.split or ([args._default_split] if args._default_split else []),
        connectivity=args.connectivity,
        episodes=args.episodes or (),
        features=args.features,
        feature_source=getattr(args, "feature_source", None),
    )


def resolve_dataset(
    dataset: str | Path | None = None,
    splits: Sequence[str] = (),
    connectivity: str | Path | None = None,
    episodes: Sequence[str | Path] = (),
    features: str | Path | None = None,
    feature_source: str | None = None,
) -> DatasetPaths:
    """The files of a dataset, from plain keywords: what every command, node and run resolves through.

    ``dataset`` (default: the synthetic benchmark) gives ``connectivity/``, ``R2R_<split>.json``
    and ``features.tsv``; ``connectivity``, ``episodes`` and ``features`` name each part and
    override it. Only a dataset directory implies its features: graphs and episodes named by
    path never pick up the default dataset's features.tsv, and computed feature sources read
    no file at all.
    """
    root = Path(dataset) if dataset else default_dataset_dir()
    graphs = Path(connectivity) if connectivity else root / "connectivity"
    files = tuple(Path(p) for p in episodes) if episodes else tuple(split_file(root, s) for s in splits)
    chosen = Path(features) if features else None
    named_by_files = not dataset and (bool(connectivity) or bool(episodes))
    if chosen is None and not named_by_files and (root / FEATURES_FILE).is_file():
        chosen = root / FEATURES_FILE
    if feature_source in COMPUTED_SOURCES and not features:
        chosen = None
    return DatasetPaths(graphs, files, chosen, feature_source or None)


def select_episodes(
    episodes: Sequence[formats.InstructionEpisode],
    instr_ids: Sequence[str],
    max_episodes: int,
    files: str,
    option: str = "--instr-ids",
) -> list[formats.InstructionEpisode]:
    """The episodes a run serves: ``instr_ids`` in that order (all if empty), then the first ``max_episodes``.

    Errors name ``option`` (a command-line option or a node parameter) and the files.
    """
    if instr_ids:
        by_id = {e.instr_id: e for e in episodes}
        repeated = sorted(i for i, count in Counter(instr_ids).items() if count > 1)
        if repeated:
            raise ValueError(f"{option}: listed more than once: {repeated[:10]}")
        unknown = [i for i in instr_ids if i not in by_id]
        if unknown:
            raise ValueError(f"{option}: not in {files}: {unknown[:10]}")
        episodes = [by_id[i] for i in instr_ids]
    if max_episodes:
        episodes = episodes[:max_episodes]
    if not episodes:
        raise ValueError(f"no episodes to run: {files} holds none (or the selection is empty)")
    return list(episodes)


# ---------------------------------------------------------------------------------- Reference paths against the graphs


@dataclass(frozen=True)
class PathProblem:
    """One thing wrong with a reference path, located by path index and viewpoint where it has one.

    ``kind`` is ``scan`` (unknown scan), ``viewpoint`` (not in the scan's graph), ``excluded``
    (an excluded, non-navigable viewpoint), ``hop`` (consecutive viewpoints not joined by a
    navigable edge; ``index`` is the hop's first viewpoint) or ``unreachable``.
    """

    kind: str
    index: int | None
    viewpoint: str | None
    message: str


def path_problems(world: World, scan: str, path: Sequence[str]) -> list[PathProblem]:
    """Every problem of ``path`` in ``scan``, in path order; empty when the path is walkable.

    Unknown and excluded viewpoints are all listed (a hop cannot be judged next to them);
    hops are checked only when every viewpoint is a node, and only the first bad hop is
    reported. The world may hold only some scans (those of the selected episodes), so an
    unknown scan is reported as not loaded rather than as absent from the dataset.
    """
    if scan not in world:
        return [PathProblem("scan", None, None, f"scan {scan!r} is not among the {len(world)} scans loaded")]
    graph = world[scan]
    problems: list[PathProblem] = []
    for index, viewpoint in enumerate(path):
        where = f"{viewpoint!r} at index {index}"
        if viewpoint in graph.excluded:
            message = f"viewpoint {where} is excluded (not navigable) in scan {scan!r}"
            problems.append(PathProblem("excluded", index, viewpoint, message))
        elif not graph.has(viewpoint):
            problems.append(PathProblem("viewpoint", index, viewpoint, f"unknown viewpoint {where} in scan {scan!r}"))
    if problems:
        return problems
    for index, (a, b) in enumerate(zip(path, path[1:], strict=False)):
        if a != b and not graph.is_neighbor(a, b):  # staying put is a zero-length step, as in the simulator
            hop = f"hop {index} from {a!r} (index {index}) to {b!r} (index {index + 1})"
            return [PathProblem("hop", index, a, f"{hop} is not a navigable edge of scan {scan!r}")]
    # Implied by the hops above; kept so a path is never accepted that the sim cannot score.
    if path and not math.isfinite(graph.distance(path[0], path[-1])):
        last = len(path) - 1
        message = f"goal {path[-1]!r} (index {last}) is unreachable from start {path[0]!r} (index 0) in scan {scan!r}"
        return [PathProblem("unreachable", last, path[-1], message)]
    return []


def check_reference_paths(world: World, episodes: Iterable[formats.InstructionEpisode], files: str) -> None:
    """Raise :class:`formats.FormatError` (``files``, the instr_id, ``path``) at the first bad reference path.

    Called before an episode runs, so an unknown, excluded or unconnected viewpoint is
    reported naming the episode file and record instead of surfacing as a bare KeyError
    while the episode is scored. Instructions of one R2R path share it; it is checked once.
    """
    valid: set[tuple[str, tuple[str, ...]]] = set()
    for item in episodes:
        key = (item.scan, tuple(item.path))
        if key in valid:
            continue
        problems = path_problems(world, item.scan, item.path)
        if problems:
            raise formats.FormatError(str(files), item.instr_id, "path", problems[0].message)
        valid.add(key)
