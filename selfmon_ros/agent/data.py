"""The data a training run holds in memory: world, decoded panoramas, instruction episodes.

Every panorama the splits use is decoded from the feature TSV (or computed, for the
geometry and orientation sources) once, at start-up, so an environment step is table
look-ups plus the candidate feature assembly. :class:`TrainingData` names the files of a
run (any R2R-format set, by path) and what it learned about their language.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graph_sim import formats, metrics
from graph_sim.dataset import FEATURES_FILE, DatasetPaths, split_file
from graph_sim.env import SUCCESS_RADIUS, BatchEnv
from graph_sim.features import FeatureSpec
from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.tokens import tokenize
from graph_sim.world import World
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.runlog import Stopwatch
from selfmon_ros.agent.vocab import Vocabulary

TRAIN_SPLIT = "train"
VALIDATION_SPLITS = ("val_seen", "val_unseen")
SELECTION_SPLIT = "val_unseen"  # best checkpoint by this split's SR, then SPL
FALLBACK_SELECTION_SPLIT = "val_seen"  # real R2R downloads may lack val_unseen
SplitFiles = Mapping[str, Path | Sequence[Path]]  # split name -> one or more R2R episode files


def default_selection_split(splits: Sequence[str]) -> str:
    """val_unseen, else val_seen, else the only validation split there is."""
    if SELECTION_SPLIT in splits:
        return SELECTION_SPLIT
    if FALLBACK_SELECTION_SPLIT in splits:
        return FALLBACK_SELECTION_SPLIT
    if len(splits) == 1:
        return next(iter(splits))
    raise ValueError(
        f"no validation split to select checkpoints by: need {SELECTION_SPLIT} or {FALLBACK_SELECTION_SPLIT}, "
        f"or name one (select); have {sorted(splits)}"
    )


@dataclass
class NavigationData:
    """Everything a rollout needs, loaded once: graphs, features, instructions per split."""

    world: World
    features: dict[tuple[str, str], np.ndarray]
    splits: dict[str, list[InstructionEpisode]]
    feature_label: str  # the features file, or the computed source, for messages
    load_seconds: dict[str, float] = field(default_factory=dict)  # episodes, graphs, features

    @property
    def view_dim(self) -> int:
        return next(iter(self.features.values())).shape[1]

    def feature(self, scan: str, viewpoint: str) -> np.ndarray:
        try:
            return self.features[(scan, viewpoint)]
        except KeyError:
            raise KeyError(f"{self.feature_label}: no features for scan {scan!r}, viewpoint {viewpoint!r}") from None

    def env(self, max_steps: int, progress_radius: float = SUCCESS_RADIUS) -> BatchEnv:
        return BatchEnv(self.world, self.feature, max_steps=max_steps, progress_radius=progress_radius)

    def score(self, split: str, trajectories: Mapping[str, Sequence[TrajectoryStep]]) -> dict[str, float]:
        """Aggregate graph_sim metrics of a split's trajectories (every instruction must be there)."""
        return metrics.aggregate(list(metrics.score_walks(trajectories, self.splits[split], self.world).values()))


def load_navigation_data(connectivity: Path, split_files: SplitFiles, features: FeatureSpec | Path) -> NavigationData:
    """Load the episode files (by split name) with the graphs and view features of their scans.

    ``features`` is a :class:`graph_sim.features.FeatureSpec` (a path means a TSV).
    """
    spec = features if isinstance(features, FeatureSpec) else FeatureSpec("tsv", Path(features))
    files = {
        split: [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        for split, paths in split_files.items()
    }
    spec.check()
    for path in (p for group in files.values() for p in group):
        if not path.is_file():
            raise FileNotFoundError(f"episode file not found: {path}")
    watch = Stopwatch(dict.fromkeys(("episodes", "graphs", "features"), 0.0))
    with watch("episodes"):
        episodes = {split: formats.load_episodes_many(group) for split, group in files.items()}
    scans = {episode.scan for split in episodes.values() for episode in split}
    with watch("graphs"):
        world = World.from_connectivity_dir(connectivity, sorted(scans))
    with watch("features"):
        panoramas = spec.load(Path(connectivity), scans)
    missing = sorted({(scan, v) for scan in scans for v in world[scan].viewpoints} - panoramas.keys())
    if missing:  # fail at start-up, not at the first episode that walks there
        raise KeyError(f"{spec.label}: no features for {len(missing)} viewpoints of the graphs, e.g. {missing[0]}")
    return NavigationData(
        world, panoramas, {s: formats.expand_instructions(e) for s, e in episodes.items()}, spec.label, watch.seconds
    )


def load_dataset_splits(dataset_dir: Path, splits: Sequence[str]) -> NavigationData:
    """The named splits of a dataset directory in the R2R layout (see :mod:`graph_sim.dataset`)."""
    dataset_dir = Path(dataset_dir)
    paths = DatasetPaths(dataset_dir / "connectivity", (), dataset_dir / FEATURES_FILE)
    return load_navigation_data(
        paths.connectivity, {s: split_file(dataset_dir, s) for s in splits}, paths.feature_spec()
    )


@dataclass(frozen=True)
class TrainingData:
    """What a training run reads: graphs, training episodes, validation splits, features.

    Any R2R-format files by path; :meth:`from_dataset_dir` is the R2R layout's shorthand.
    ``select`` names the validation split that picks ``best.pt`` (SR, then SPL).
    """

    connectivity: Path
    train: tuple[Path, ...]
    validation: dict[str, tuple[Path, ...]]
    features: FeatureSpec
    select: str

    def __post_init__(self) -> None:
        if not self.train:
            raise ValueError("no training episode files given")
        if not self.validation:
            raise ValueError("no validation split given: training needs one to select checkpoints by")
        if self.select not in self.validation:
            raise ValueError(
                f"selection split {self.select!r} is not one of the validation splits {sorted(self.validation)}"
            )

    @classmethod
    def from_dataset_dir(
        cls, dataset_dir: Path, feature_source: str | None = None, select: str | None = None
    ) -> TrainingData:
        """``R2R_train.json`` for training, ``val_seen`` / ``val_unseen`` (those present) for validation."""
        dataset_dir = Path(dataset_dir)
        validation = {
            s: (split_file(dataset_dir, s),) for s in VALIDATION_SPLITS if split_file(dataset_dir, s).is_file()
        }
        paths = DatasetPaths(dataset_dir / "connectivity", (), dataset_dir / FEATURES_FILE)
        train = (split_file(dataset_dir, TRAIN_SPLIT),)
        select = select or default_selection_split(validation)
        return cls(paths.connectivity, train, validation, paths.feature_spec(feature_source), select)

    def load(self) -> NavigationData:
        return load_navigation_data(self.connectivity, {TRAIN_SPLIT: self.train, **self.validation}, self.features)

    def describe(self) -> dict[str, Any]:
        """JSON-ready description, kept in the run directory's ``data.json``."""
        return {
            "connectivity": str(self.connectivity),
            "train": [str(p) for p in self.train],
            "validation": {k: [str(p) for p in v] for k, v in self.validation.items()},
            "feature_source": self.features.source,
            "features": None if self.features.path is None else str(self.features.path),
            "select": self.select,
        }


def language_report(vocab: Vocabulary, splits: Mapping[str, Sequence[InstructionEpisode]]) -> dict[str, dict[str, Any]]:
    """Per split: instruction lengths in tokens, how many were cut at ``max_words``, unknown-word rate.

    R2R instructions are free human text; this is what the tokenisation did to them.
    """
    report = {}
    for split, episodes in splits.items():
        tokens = [tokenize(e.instruction) for e in episodes]
        lengths = np.array([len(t) for t in tokens]) if tokens else np.zeros(1)
        cut = int(sum(len(t) > vocab.max_words - 1 for t in tokens))
        total = sum(len(t) for t in tokens)
        unknown = sum(w not in vocab for t in tokens for w in t)
        report[split] = {
            "instructions": len(episodes),
            "mean_tokens": float(lengths.mean()),
            "max_tokens": int(lengths.max()),
            "truncated": cut,
            "truncated_fraction": cut / max(len(episodes), 1),
            "unknown_token_fraction": unknown / max(total, 1),
        }
    return report


def check_feature_width(cfg: AgentConfig, data: NavigationData) -> None:
    """The config's candidate width must be the dataset's view width plus the orientation code."""
    width = data.view_dim + ORIENTATION_DIM
    if width != cfg.feature_dim:
        raise ValueError(
            f"{data.feature_label}: views have D = {data.view_dim}, so candidate features are {width} wide, "
            f"but the config has feature_dim = {cfg.feature_dim} (set feature_dim={width})"
        )
