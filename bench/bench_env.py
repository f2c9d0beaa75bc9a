#!/usr/bin/env python3
"""Benchmark the batch environment: reset + step throughput at batch 64.

Runs teacher-forced and random-action rollouts over a split of the synthetic benchmark
(the default dataset; generated into a temporary directory at ``--scale`` when absent),
or any R2R-format dataset by path with any feature source, and prints episodes/s and
steps/s, with features read from the TSV through the lazy store (cold: every panorama
decoded on first use) and from its in-memory cache (warm); computed sources (geometry,
orientation) are computed once before the clock starts, and that set-up time is printed.

    .venv/bin/python bench/bench_env.py [--dataset DIR] [--split train] [--batch 64] [--batches 20]
    .venv/bin/python bench/bench_env.py --connectivity R2R/connectivity --episodes R2R/R2R_train.json \
        --feature-source geometry
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_sim import formats  # noqa: E402
from graph_sim.dataset import add_dataset_arguments, dataset_from_args, default_dataset_dir, split_file  # noqa: E402
from graph_sim.env import BatchEnv  # noqa: E402
from graph_sim.features import FeatureStore
from graph_sim.synthetic.generate import SyntheticConfig, generate  # noqa: E402


def rollout(env: BatchEnv, batch, policy: str, rng: np.random.Generator) -> int:
    """Run one batch to the end; returns the number of env steps taken (agent-moves + stops)."""
    obs = env.reset(batch)
    steps = 0
    while not env.done:
        if policy == "teacher":
            actions = [o.teacher_action for o in obs]
        else:  # random moves, never STOP: exercises max_steps
            actions = [int(rng.integers(1, o.action_count)) if o.action_count > 1 else 0 for o in obs]
        steps += sum(not o.done for o in obs)
        obs = env.step(actions)
    return steps


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_dataset_arguments(parser, default_split="train")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--scale", type=float, default=0.25, help="scale to generate at when no dataset exists")
    args = parser.parse_args()

    tmp = None
    by_files = args.connectivity is not None or args.episodes
    if (
        not by_files
        and args.dataset is None
        and not split_file(default_dataset_dir(), (args.split or ["train"])[0]).is_file()
    ):
        cfg = SyntheticConfig(scale=args.scale)
        tmp = tempfile.TemporaryDirectory()
        generate(Path(tmp.name), cfg, progress=False)
        args.dataset = Path(tmp.name)
    paths = dataset_from_args(args)
    paths.check()
    episodes = paths.load_episodes()
    items = formats.expand_instructions(episodes)
    start = time.perf_counter()
    world = paths.load_world(episodes)
    graph_seconds = time.perf_counter() - start
    start = time.perf_counter()
    store = paths.open_features(episodes)
    feature_seconds = time.perf_counter() - start
    rng = np.random.default_rng(0)
    order = rng.permutation(len(items))
    batches = [[items[i] for i in order[k * args.batch : (k + 1) * args.batch]] for k in range(args.batches)]
    batches = [b for b in batches if b]

    rows = []
    if isinstance(store, FeatureStore):  # keep every decoded panorama for the warm pass
        store.close()
        store = FeatureStore(store.path, cache_size=len(world) * 1000)
    with store:
        for label in ("cold", "warm"):
            for policy in ("teacher", "random"):
                env = BatchEnv(world, store.get, max_steps=20)
                start = time.perf_counter()
                steps = sum(rollout(env, b, policy, rng) for b in batches)
                elapsed = time.perf_counter() - start
                episodes = sum(len(b) for b in batches)
                rows.append((label, policy, episodes / elapsed, steps / elapsed, 1e3 * elapsed / steps * args.batch))
    print(
        f"episodes {', '.join(map(str, paths.episodes))}  batch {args.batch}  batches {len(batches)}  "
        f"features {store.path} (D = {store.dim})"
    )
    print(f"set-up: graphs + shortest paths {graph_seconds:.2f} s, features opened/computed {feature_seconds:.2f} s")
    print("| features | policy | episodes/s | env steps/s | ms per batch step |")
    print("|---|---|---:|---:|---:|")
    for label, policy, eps, sps, ms in rows:
        print(f"| {label} | {policy} | {eps:,.0f} | {sps:,.0f} | {ms:.2f} |")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
