"""The sim node's parameters, validated (:class:`SimConfig`), and the data it serves, loaded and checked at start.

Each parameter's meaning and default is its description in :data:`PARAMETERS`; the node is in
:mod:`selfmon_ros.sim_node`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from graph_sim import dataset, formats
from graph_sim.features import COMPUTED_SOURCES, FEATURE_SOURCES, ComputedFeatures, FeatureStore
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.world import World
from selfmon_ros import messages
from selfmon_ros.messages import STOP_NAME, Limits, check_minimums
from selfmon_ros.node_main import RECORDERS, UNRECORDED_TOPICS, ParameterSpec, minimums

JUMP, DRIVE = "jump", "drive"
MOTIONS = (JUMP, DRIVE)

# What a bad parameter or data file raises at start: the node exits 2 with the message, no traceback.
CONFIG_ERRORS = (FormatError, FileNotFoundError, ValueError, KeyError, ParameterException)


# -- parameters --------------------------------------------------------------------------


PARAMETERS: dict[str, ParameterSpec] = {
    "dataset_dir": ParameterSpec(
        "",
        "dataset directory (connectivity/, R2R_<split>.json, features.tsv); "
        "empty = graph_sim.dataset.default_dataset_dir(), the synthetic benchmark",
    ),
    "split": ParameterSpec("val_unseen", "split name: reads <dataset_dir>/R2R_<split>.json"),
    "connectivity_dir": ParameterSpec("", "connectivity directory (overrides <dataset_dir>/connectivity)"),
    "episodes_files": ParameterSpec(Parameter.Type.STRING_ARRAY, "R2R episode files (override split)"),
    "features_file": ParameterSpec(
        "",
        "view features TSV (default: <dataset_dir>/features.tsv; files named "
        "by path never pick up the default dataset's features)",
    ),
    "episodes": ParameterSpec(Parameter.Type.STRING_ARRAY, "instr_ids to run, in this order; unset or empty = all"),
    "max_episodes": ParameterSpec(0, "run at most this many of the selected episodes; 0 = all", minimum=0),
    "max_steps": ParameterSpec(20, "moves per episode before it ends with status max_steps", minimum=1),
    "step_timeout": ParameterSpec(
        5.0, "seconds (> 0) an agent has to answer one step; then the episode ends with status timeout", minimum=0.0
    ),
    "start_delay": ParameterSpec(0.5, "seconds after start before the first episode", minimum=0.0),
    "feature_source": ParameterSpec(
        "",
        "where view features come from: tsv (features_file, else the dataset's "
        "features.tsv), synthetic (the embedded world's file), geometry (D = 18) or "
        "orientation (D = 0), both computed from the connectivity graphs; empty = tsv",
    ),
    "feature_dim": ParameterSpec(
        0, "expected values per view D of the feature source; 0 = whatever it gives", minimum=0
    ),
    "exit_when_done": ParameterSpec(False, "exit after the last selected episode instead of staying idle"),
    "wait_for_agent": ParameterSpec(
        True,
        "start an episode only while an agent is connected (a subscriber of "
        "/navigable and /observation and a publisher of /chosen_viewpoint)",
    ),
    "max_instruction_characters": ParameterSpec(
        Limits.max_instruction_characters, "a longer /instruction is refused before any work", minimum=1
    ),
    "feature_check_limit": ParameterSpec(
        20000,
        "the feature lines of the selected scans are decoded and checked at start when there are at most this many "
        "panoramas; past it (a multi-GB TSV) a bad line fails only the episode that meets it",
        minimum=0,
    ),
    "motion": ParameterSpec(
        JUMP,
        "jump (a chosen viewpoint is reached at once) | drive (a simulated base turns, then drives to it at "
        "angular_speed and linear_speed, publishing /odom at 20 Hz; the next step follows on arrival)",
    ),
    "linear_speed": ParameterSpec(0.5, "drive: metres per second of the simulated base", minimum=0.001),
    "angular_speed": ParameterSpec(1.0, "drive: radians per second the simulated base turns in place", minimum=0.001),
    "arrival_tolerance": ParameterSpec(0.05, "drive: metres from the goal that count as arrived", minimum=0.0),
    "concurrent_episodes": ParameterSpec(
        1,
        f"dataset episodes served at once (1..{messages.MAX_CONCURRENT_EPISODES}; with step_batches "
        f"1..{messages.MAX_BATCHED_EPISODES}), each under its own keys, for an "
        "agent that answers several (the agent node does); motion drive and a person's /instruction run one",
        minimum=1,
    ),
    "step_batches": ParameterSpec(
        False,
        "publish the steps due at once as one batch (/navigable_batch + /observation_batch, answered on "
        "/chosen_batch) instead of a /navigable + /observation pair each, and no /agent_pose or /agent_path: "
        "for evaluations with concurrent_episodes > 1 (msg_docs/step_batches.md); not with motion drive",
    ),
    "recorders": RECORDERS,
    "unrecorded_topics": UNRECORDED_TOPICS,
}


@dataclass(frozen=True)
class SimConfig:
    """The node's parameters, validated."""

    dataset_dir: str
    split: str
    connectivity_dir: str
    episodes_files: tuple[str, ...]
    features_file: str
    feature_source: str
    episodes: tuple[str, ...]
    max_episodes: int
    max_steps: int
    step_timeout: float
    start_delay: float
    feature_dim: int
    exit_when_done: bool
    wait_for_agent: bool
    max_instruction_characters: int
    feature_check_limit: int
    motion: str = JUMP
    linear_speed: float = 0.5
    angular_speed: float = 1.0
    arrival_tolerance: float = 0.05
    concurrent_episodes: int = 1
    step_batches: bool = False
    recorders: int = 0
    unrecorded_topics: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_minimums(self, **minimums(PARAMETERS))
        messages.check_unrecorded(self.unrecorded_topics, "parameter 'unrecorded_topics'")
        if self.concurrent_episodes > messages.most_concurrent_episodes(self.step_batches):
            raise ValueError(
                f"parameter 'concurrent_episodes' must be at most {messages.MAX_CONCURRENT_EPISODES} (the depth of "
                f"the step topics' history), or {messages.MAX_BATCHED_EPISODES} with step_batches, "
                f"got {self.concurrent_episodes}"
            )
        if self.motion == DRIVE and self.concurrent_episodes != 1:
            raise ValueError(
                f"parameter 'concurrent_episodes' must be 1 with motion {DRIVE} (one base drives one episode), "
                f"got {self.concurrent_episodes}"
            )
        if self.motion == DRIVE and self.step_batches:
            raise ValueError(f"parameter 'step_batches' must be false with motion {DRIVE} (one base drives one step)")
        if self.motion not in MOTIONS:
            raise ValueError(f"parameter 'motion' must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if not self.step_timeout > 0.0:
            raise ValueError(f"parameter 'step_timeout' must be > 0 seconds, got {self.step_timeout}")
        if self.feature_source and self.feature_source not in FEATURE_SOURCES:
            raise ValueError(
                f"parameter 'feature_source' must be empty or one of {', '.join(FEATURE_SOURCES)}, "
                f"got {self.feature_source!r}"
            )
        if self.feature_source in COMPUTED_SOURCES and self.features_file:
            raise ValueError(
                f"parameter 'features_file' ({self.features_file}) is not read with feature_source "
                f"{self.feature_source}, which is computed from the connectivity graphs; leave it empty"
            )

    def dataset_paths(self) -> dataset.DatasetPaths:
        """The files to load, resolved by the same rules as every command."""
        return dataset.resolve_dataset(
            dataset=self.dataset_dir,
            splits=[self.split or PARAMETERS["split"].default],
            connectivity=self.connectivity_dir,
            episodes=self.episodes_files,
            features=self.features_file,
            feature_source=self.feature_source,
        )


# -- data ----------------------------------------------------------------------------------


@dataclass
class SimData:
    """What the node serves: the world, its features and the episodes to run, all checked."""

    world: World
    features: FeatureStore | ComputedFeatures
    feature_source: str
    episodes: list[InstructionEpisode]
    episode_files: str  # for messages


def load_sim_data(config: SimConfig) -> SimData:
    """Load and check everything at start, so a bad file fails here and not mid-run."""
    paths = config.dataset_paths()
    paths.check()
    episode_files = ", ".join(str(p) for p in paths.episodes)
    episodes = formats.expand_instructions(paths.load_episodes())
    selected = dataset.select_episodes(
        episodes, config.episodes, config.max_episodes, episode_files, option="parameter 'episodes'"
    )
    world = paths.load_world(selected)
    source = _feature_source(paths)
    store = paths.open_features(selected)  # computed sources: the panoramas of the selected scans only
    try:
        _check_selection(world, store, selected, config, episode_files, paths.connectivity)
    except BaseException:
        store.close()
        raise
    return SimData(world, store, source, selected, episode_files)


def _feature_source(paths: dataset.DatasetPaths) -> str:
    """The source that will be read; no features file at all is reported in the node's own terms."""
    try:
        return paths.feature_spec().source
    except FileNotFoundError:
        if paths.features is not None:
            raise
        raise FileNotFoundError(
            f"no view features: parameter 'features_file' is empty and the dataset has no {dataset.FEATURES_FILE}; "
            f"name a TSV, or set parameter 'feature_source' to geometry or orientation (computed from the "
            f"connectivity graphs, no images needed)"
        ) from None


def _check_selection(
    world: World,
    store: FeatureStore | ComputedFeatures,
    episodes: Sequence[InstructionEpisode],
    config: SimConfig,
    files: str,
    connectivity_dir: Path,
) -> None:
    if config.feature_dim and store.dim != config.feature_dim:
        problem = f"D = {store.dim} values per view, but parameter 'feature_dim' is {config.feature_dim}"
        raise FormatError(store.path, None, "features", problem)
    dataset.check_reference_paths(world, episodes, files)  # start, every hop, goal, reachability
    panoramas: list[tuple[str, str]] = []
    for name in sorted({e.scan for e in episodes}):
        scan = world[name]
        if STOP_NAME in scan:
            problem = f"a viewpoint named {STOP_NAME!r} clashes with the STOP action"
            raise FormatError(formats.connectivity_path(connectivity_dir, name), STOP_NAME, "image_id", problem)
        missing = [vp for vp in scan.viewpoints if (name, vp) not in store]
        if missing:
            problem = f"no features for {len(missing)} viewpoints of scan {name!r}, e.g. {missing[:3]}"
            raise FormatError(store.path, None, "viewpointId", problem)
        panoramas += [(name, vp) for vp in scan.viewpoints]
    if len(panoramas) <= config.feature_check_limit:
        store.check_lines(panoramas)
