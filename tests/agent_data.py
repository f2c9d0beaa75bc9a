"""Fixtures shared by the agent's ROS-free tests: a tiny generated dataset and its parts.

A module imports the fixtures it needs by name (pytest collects fixtures from a test
module's namespace); those reading ``dataset`` either import the one here or define
their own with a dataset of the shape they need (:func:`generated`).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from graph_sim import formats
from graph_sim.features import FeatureStore
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.vocab import Vocabulary

VIEW_DIM = 16
# One training house (8 + 2 paths) and one held-out house per evaluation split (4 paths).
TRAINING_DATASET = SyntheticConfig(
    scale=0.05, dim=VIEW_DIM, train_paths_per_house=8, val_seen_paths_per_house=2, eval_paths_per_house=4
)
# The same houses with half the training paths: enough for a vocabulary, for the decoding tests.
DECODING_DATASET = SyntheticConfig(
    scale=0.05, dim=VIEW_DIM, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=4
)
# A compact-preset agent of a few thousand parameters for ``dataset``: a training run takes a second or two.
TINY_TRAINING = dict(
    feature_dim=VIEW_DIM + ORIENTATION_DIM,
    word_embedding=16,
    hidden=32,
    projected=32,
    batch_size=8,
    max_steps=6,
    iterations=6,
    eval_every=3,
)


def tiny_config(**overrides) -> AgentConfig:
    """The compact preset with :data:`TINY_TRAINING`, then ``overrides``."""
    return AgentConfig.preset("compact", **{**TINY_TRAINING, **overrides})


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The models are tiny: a second intra-op thread only adds contention on a busy machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def generated(tmp_path_factory: pytest.TempPathFactory, config: SyntheticConfig) -> Path:
    """A fresh directory holding the benchmark ``config`` generates, for a module's ``dataset``."""
    root = tmp_path_factory.mktemp("synthetic")
    generate(root, config, progress=False)
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generated(tmp_path_factory, TRAINING_DATASET)


@pytest.fixture(scope="module", name="dataset")
def decoding_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:data:`DECODING_DATASET`, the ``dataset`` of a module that imports this one instead."""
    return generated(tmp_path_factory, DECODING_DATASET)


@pytest.fixture(autouse=True)
def graph_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SELFMON_CACHE_DIR", str(tmp_path / "graph-cache"))


@pytest.fixture(scope="module")
def world(dataset: Path) -> World:
    return World.from_connectivity_dir(dataset / "connectivity", cache_dir=None)


@pytest.fixture(scope="module")
def store(dataset: Path):
    with FeatureStore(dataset / "features.tsv") as features:
        yield features


@pytest.fixture(scope="module")
def episodes(dataset: Path) -> list[formats.InstructionEpisode]:
    """Every instruction of the requesting module's ``dataset`` evaluation splits (seen, then unseen)."""
    splits = [dataset / "R2R_val_seen.json", dataset / "R2R_val_unseen.json"]
    return formats.expand_instructions(formats.load_episodes_many(splits))


@pytest.fixture(scope="module")
def vocab(dataset: Path) -> Vocabulary:
    """The vocabulary of the requesting module's ``dataset`` training split."""
    train = formats.expand_instructions(formats.load_episodes(dataset / "R2R_train.json"))
    return Vocabulary.build([e.instruction for e in train])
