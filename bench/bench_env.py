#!/usr/bin/env python3
"""Benchmark the batch environment against its per-episode predecessor: env steps/s.

Runs teacher-forced and random-action rollouts over a split of the synthetic benchmark
(the default dataset; generated into a temporary directory at ``--scale`` when absent),
or any R2R-format dataset by path with any feature source, through today's vectorised
:class:`graph_sim.env.BatchEnv` and :class:`LegacyBatchEnv` (the per-episode
implementation it replaced, kept here verbatim as the baseline), at each ``--batch`` size,
``--repeats`` times, alternating the two in every repeat; prints env steps/s (agent moves
and stops per second of time spent inside ``reset``/``step``; the policy's own time is not
counted) and the ratio of the two, both as the median over the repeats. Features are read
from the TSV through the lazy store, cold (a fresh store: every panorama decoded on first
use) and warm (its in-memory cache filled); computed sources (geometry, orientation) are
computed once before the clock starts, and that set-up time is printed. The policy
``random+cands`` also reads every observation's ``candidates`` (built lazily by the
vectorised env) and counts that as env time.

Then, unless ``--train-iterations 0``, it trains the compact preset for that many
iterations with each environment and prints the env share of a training iteration (the
runlog's ``train.env_s`` over the time per iteration).

    .venv/bin/python bench/bench_env.py [--dataset DIR] [--split train] [--batch 64 1] [--batches 20]
    .venv/bin/python bench/bench_env.py --connectivity R2R/connectivity --episodes R2R/R2R_train.json \
        --feature-source geometry
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import io
import statistics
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
from graph_sim.features import FeatureStore  # noqa: E402
from graph_sim.synthetic.generate import SyntheticConfig, generate  # noqa: E402

POLICIES = ("teacher", "random", "random+cands")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from legacy_env import LegacyBatchEnv  # noqa: E402  (the implementation before vectorising)

ENVIRONMENTS: dict[str, type] = {"legacy": LegacyBatchEnv, "vectorised": BatchEnv}


# --------------------------------------------------------------------------- the baseline


def rollout(env, batch, policy: str, rng: np.random.Generator) -> tuple[int, float]:
    """Run one batch to the end; returns env steps taken (agent moves + stops) and seconds inside the env."""
    start = time.perf_counter()
    obs = env.reset(batch)
    if policy == "random+cands":
        [o.candidates for o in obs]
    env_seconds = time.perf_counter() - start
    steps = 0
    while not env.done:
        if policy == "teacher":
            actions = [o.teacher_action for o in obs]
        else:  # random moves, never STOP: exercises max_steps
            actions = [int(rng.integers(1, o.action_count)) if o.action_count > 1 else 0 for o in obs]
        steps += sum(not o.done for o in obs)
        start = time.perf_counter()
        obs = env.step(actions)
        if policy == "random+cands":
            [o.candidates for o in obs]
        env_seconds += time.perf_counter() - start
    return steps, env_seconds


def steps_per_second(env, batches, policy: str, seed: int) -> float:
    rng = np.random.default_rng(seed)  # the same actions for every environment
    steps = seconds = 0.0
    for batch in batches:
        n, s = rollout(env, batch, policy, rng)
        steps, seconds = steps + n, seconds + s
    return steps / seconds


def training_env_share(
    dataset: Path, iterations: int, env_class: type, seed: int, on_device: bool = False
) -> tuple[float, float, float]:
    """Train the compact preset with ``env_class`` (or a DeviceEnv): (env, batching, total) s per iteration."""
    import torch

    from selfmon_ros.agent import data as agent_data
    from selfmon_ros.agent.config import AgentConfig
    from selfmon_ros.agent.train import train

    torch.set_num_threads(1)
    cfg = AgentConfig.preset("compact", iterations=iterations, eval_every=iterations, seed=seed, device="cpu")
    saved = agent_data.BatchEnv
    agent_data.BatchEnv = env_class  # what NavigationData.env builds
    gc.collect()
    gc.freeze()  # the rollouts' leftovers: no collector pauses over them inside the timed phases
    try:
        with tempfile.TemporaryDirectory() as out, contextlib.redirect_stdout(io.StringIO()):  # its per-window log
            result = train(cfg, dataset, Path(out), progress=False, on_device=on_device)
    finally:
        agent_data.BatchEnv = saved
        gc.unfreeze()
    row = result.history[-1]
    per_iteration = 1.0 / row["iterations_per_s"]
    return row["train"]["env_s"], row["train"]["batching_s"], per_iteration


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_dataset_arguments(parser, default_split="train")
    parser.add_argument("--batch", type=int, nargs="+", default=[64, 1], help="batch sizes (default 64 1)")
    parser.add_argument("--batches", type=int, default=20, help="batches of the first --batch size (same episodes)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scale", type=float, default=0.25, help="scale to generate at when no dataset exists")
    parser.add_argument("--train-iterations", type=int, default=20, help="compact-preset iterations; 0 to skip")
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
    order = np.random.default_rng(0).permutation(len(items))
    chosen = [items[i] for i in order[: args.batch[0] * args.batches]]

    def fresh_store():
        if isinstance(store, FeatureStore):  # cold: nothing decoded yet; kept: every decoded panorama
            return FeatureStore(store.path, cache_size=len(world) * 1000)
        return store

    rows = []
    for batch_size in args.batch:
        batches = [chosen[k : k + batch_size] for k in range(0, len(chosen), batch_size)]
        for label in ("cold", "warm"):
            for policy in POLICIES:
                rates: dict[str, list[float]] = {name: [] for name in ENVIRONMENTS}
                for repeat in range(args.repeats):
                    names = list(ENVIRONMENTS) if repeat % 2 == 0 else list(reversed(ENVIRONMENTS))
                    for name in names:
                        features = fresh_store()
                        if label == "warm":
                            steps_per_second(ENVIRONMENTS[name](world, features.get, 20), batches, policy, repeat)
                        env = ENVIRONMENTS[name](world, features.get, max_steps=20)
                        rates[name].append(steps_per_second(env, batches, policy, repeat))
                        if features is not store:
                            features.close()
                ratios = [v / legacy for v, legacy in zip(rates["vectorised"], rates["legacy"], strict=True)]
                rows.append((label, policy, batch_size, rates, ratios))

    print(
        f"episodes {', '.join(map(str, paths.episodes))}  batches of {'/'.join(map(str, args.batch))} over "
        f"{len(chosen)} instructions  repeats {args.repeats}  features {store.path} (D = {store.dim})"
    )
    print(f"set-up: graphs + shortest paths {graph_seconds:.2f} s, features opened/computed {feature_seconds:.2f} s")
    print("env steps/s: agent moves + stops per second inside reset/step; median over the repeats [min-max]")
    print("| features | policy | batch | legacy env steps/s | vectorised env steps/s | ratio [min-max] |")
    print("|---|---|---:|---:|---:|---:|")
    for label, policy, batch_size, rates, ratios in rows:
        legacy, vectorised = rates["legacy"], rates["vectorised"]
        print(
            f"| {label} | {policy} | {batch_size} | {statistics.median(legacy):,.0f} | "
            f"{statistics.median(vectorised):,.0f} | {statistics.median(ratios):.2f}x "
            f"[{min(ratios):.2f}-{max(ratios):.2f}] |"
        )
    store.close()

    if args.train_iterations > 0:
        dataset = args.dataset if args.dataset is not None else default_dataset_dir()
        if not split_file(dataset, "train").is_file():
            print(f"no training split in {dataset}: skipping the training iteration share")
        else:
            print(
                f"\ntraining iteration, compact preset, {args.train_iterations} iterations on {dataset} "
                "(runlog train.env_s and train.batching_s over 1 / iterations_per_s; a DeviceEnv builds the "
                "observations in batching)"
            )
            print("| env | env s / iteration | batching s / iteration | s / iteration | env share | env + batching |")
            print("|---|---:|---:|---:|---:|---:|")
            runs = [(name, env_class, False) for name, env_class in ENVIRONMENTS.items()]
            for name, env_class, on_device in [*runs, ("device (DeviceEnv, cpu)", ENVIRONMENTS["vectorised"], True)]:
                env_s, batching_s, per_iteration = training_env_share(
                    dataset, args.train_iterations, env_class, seed=5, on_device=on_device
                )
                print(
                    f"| {name} | {env_s:.4f} | {batching_s:.4f} | {per_iteration:.4f} | "
                    f"{100 * env_s / per_iteration:.1f}% | {100 * (env_s + batching_s) / per_iteration:.1f}% |"
                )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
