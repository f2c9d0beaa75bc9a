"""Cost per episode of every decoding mode on one checkpoint, rounds interleaved.

    python bench/bench_decode.py [--checkpoint PT] [--split val_unseen] [--episodes 270] [--repeats 5]
                                 [--batch-size 64 1] [--clock wall|cpu]
                                 [--progress-margin 0] [--rollback-width 5] [--device cpu|cuda]
                                 [--modes greedy "greedy, on device" ...]

Prints, per batch size and mode, the median milliseconds per episode over the repeats with
their min-max, and each mode's ratio to greedy taken within the same round (median and
min-max of those ratios), so machine noise that hits a whole round cancels. One torch
thread. "greedy, on device" is greedy with the world on the model's device and no read
back per step (selfmon_ros/agent/device_greedy.py), the default on a GPU; plain
"greedy" observes on the host. ``--clock cpu`` counts the process's CPU time, which other work on a busy machine
disturbs less than the wall clock.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from graph_sim import dataset, formats
from selfmon_ros.agent.checkpoint import DEFAULT_CHECKPOINT, load_agent
from selfmon_ros.agent.decoding import BEAM, GREEDY, PROGRESS, ROLLBACK, ROLLBACK_WIDTH
from selfmon_ros.agent.inference import evaluate_result, run_inference

ON_DEVICE, EARLY_STOP = "greedy, on device", "beam, early stop"
ROWS = [GREEDY, ON_DEVICE, PROGRESS, ROLLBACK, BEAM, EARLY_STOP]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--episodes", type=int, default=270, help="instructions decoded per round")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--beam-size", type=int, default=15)
    parser.add_argument("--progress-margin", type=float, default=0.0, help="the text rule's margin (progress)")
    parser.add_argument("--rollback-width", type=int, default=ROLLBACK_WIDTH, help="candidates (rollback)")
    parser.add_argument("--batch-size", type=int, nargs="+", help="instructions per batch (default: the checkpoint's)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    parser.add_argument("--device", default="cpu", help="where the model runs (cpu, cuda)")
    parser.add_argument("--modes", nargs="+", choices=ROWS, default=ROWS, help="rows to time (greedy always)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    model, checkpoint = load_agent(args.checkpoint, torch.device(args.device))
    cfg = checkpoint.config.replace(beam_size=args.beam_size)
    paths = dataset.resolve_dataset(splits=(args.split,))
    instructions = formats.expand_instructions(paths.load_episodes())
    episodes = dataset.select_episodes(instructions, (), args.episodes, str(paths.episodes[0]))
    world = paths.load_world(episodes)
    features = paths.open_features(episodes)
    # row label -> (decoding mode, settings, on_device): greedy observing on the host and on the
    # model's device; beam twice, the paper's exhaustive search and early stop
    rows = {
        GREEDY: (GREEDY, cfg, False),
        ON_DEVICE: (GREEDY, cfg, True),
        PROGRESS: (PROGRESS, cfg, None),
        ROLLBACK: (ROLLBACK, cfg, None),
        BEAM: (BEAM, cfg, None),
        EARLY_STOP: (BEAM, cfg.replace(beam_early_stop=True), None),
    }
    modes = {row: rows[row] for row in rows if row == GREEDY or row in args.modes}
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    setting = (
        f"{len(episodes)} episodes, beam {args.beam_size}, rollback width {args.rollback_width}, "
        f"progress margin {args.progress_margin:g}, {args.repeats} rounds"
    )
    print(f"{args.checkpoint.name} on {args.split}: {setting}, {args.clock} clock")
    print("| batch | mode | ms / episode, median [min-max] | x greedy, same round: median [min-max] | SR |")
    print("|---:|---|---:|---:|---:|")
    for batch_size in args.batch_size or [cfg.batch_size]:
        seconds: dict[str, list[float]] = {m: [] for m in modes}
        success: dict[str, float] = {}
        finals: dict[str, dict] = {}
        for round_index in range(args.repeats + 1):  # round 0 warms the feature reader's cache
            for row in list(modes) if round_index % 2 else list(modes)[::-1]:
                mode, settings, on_device = modes[row]
                start = clock()
                result = run_inference(
                    model,
                    checkpoint.vocab,
                    world,
                    features.get,
                    episodes,
                    mode,
                    settings,
                    batch_size=batch_size,
                    progress_margin=args.progress_margin,
                    rollback_width=args.rollback_width,
                    on_device=on_device,
                )
                elapsed = clock() - start
                if round_index:
                    seconds[row].append(elapsed)
                success[row] = evaluate_result(result, world, episodes)["final"]["success"]
                finals[row] = result.final_trajectories()
        greedy = np.array(seconds[GREEDY])
        for mode in modes:
            per_episode = np.array(seconds[mode]) / len(episodes) * 1e3
            ratio = np.array(seconds[mode]) / greedy
            print(
                f"| {batch_size} | {mode} | {np.median(per_episode):.2f} "
                f"[{per_episode.min():.2f}-{per_episode.max():.2f}] | "
                f"{np.median(ratio):.2f}x [{ratio.min():.2f}-{ratio.max():.2f}] | {success[mode]:.3f} |",
                flush=True,
            )
        for row, reference in ((EARLY_STOP, BEAM), (ON_DEVICE, GREEDY)):
            if row in finals and reference in finals:
                same = finals[row] == finals[reference]
                print(f"batch {batch_size}: {row} found {'the same' if same else 'OTHER'} final paths as {reference}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
