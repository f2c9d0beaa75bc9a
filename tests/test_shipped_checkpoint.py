"""The checkpoint shipped with the package loads and navigates far better than chance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graph_sim import formats, metrics
from graph_sim.baselines import random_submission
from graph_sim.features import FeatureStore
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World
from selfmon_ros.agent.checkpoint import load_agent
from selfmon_ros.agent.inference import evaluate_result, run_inference

SHIPPED = Path(__file__).resolve().parent.parent / "selfmon_ros" / "data" / "compact_synthetic.pt"
SLICE = 90  # instructions of val_unseen: 30 paths, 3 instructions each


@pytest.fixture(scope="module")
def val_unseen(tmp_path_factory):
    """The default benchmark's val_unseen split alone (identical to the full benchmark's)."""
    out = tmp_path_factory.mktemp("default_val_unseen")
    generate(out, SyntheticConfig(), progress=False, splits=("val_unseen",))
    items = formats.expand_instructions(formats.load_episodes(out / "R2R_val_unseen.json"))[:SLICE]
    world = World.from_connectivity_dir(out / "connectivity", sorted({e.scan for e in items}), cache_dir=None)
    store = FeatureStore(out / "features.tsv", cache_size=100_000)
    yield world, store, items
    store.close()


def test_shipped_checkpoint_beats_the_random_agent(val_unseen):
    world, store, items = val_unseen
    model, checkpoint = load_agent(SHIPPED)
    assert checkpoint.config.arch == "selfmon" and checkpoint.config.progress_monitor
    result = run_inference(model, checkpoint.vocab, world, store.get, items, "greedy", checkpoint.config)
    agent_sr = evaluate_result(result, world, items)["final"]["success"]
    random_sr = np.mean(
        [
            metrics.aggregate(
                list(
                    metrics.evaluate_trajectories(
                        {k: [s[0] for s in t] for k, t in random_submission(world, items, seed=seed).items()},
                        {e.instr_id: e.path for e in items},
                        world.distance_fn,
                        {e.instr_id: e.scan for e in items},
                    ).values()
                )
            )["success"]
            for seed in range(3)
        ]
    )
    assert random_sr < 0.2
    assert agent_sr >= random_sr + 0.3, f"shipped agent SR {agent_sr:.3f} vs random {random_sr:.3f}"
