#!/usr/bin/env python3
"""Benchmark the features node's network: ms per 36-view panorama on CPU, by threads and batch size.

The work of :meth:`selfmon_ros.camera.PanoramaEncoder.encode` for one step: 36 uint8 RGB
views -> (36, 2048) ResNet-152 pool5 features, ``batch_size`` views per forward pass. The
baseline in each table is one view per pass (batch 1). Views are random 224 x 224 images
(``image_size`` 224: no resize) and, on a second table, 640 x 480 camera frames resized to
298 x 224 (the R2R views' size and aspect). Weights are random: the time does not depend on
them. Timings are best-of-N with the median alongside, the configurations interleaved round
by round, because the machine may be shared.

    .venv/bin/python bench/bench_features.py [--threads 1 2] [--batch-sizes 1 6 12 36] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_sim.panorama import N_VIEWS  # noqa: E402
from selfmon_ros import camera  # noqa: E402

VIEW_SHAPES = {"224 x 224": (224, 224), "640 x 480 -> 298 x 224": (480, 640)}


def time_once(encoder: camera.PanoramaEncoder, views: np.ndarray, threads: int) -> float:
    torch.set_num_threads(threads)
    started = time.perf_counter()
    features = encoder.encode(views)
    elapsed = time.perf_counter() - started
    assert features.shape == (len(views), camera.FEATURE_DIM)
    return elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 6, 12, 36])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shapes", nargs="+", choices=list(VIEW_SHAPES), default=list(VIEW_SHAPES))
    args = parser.parse_args(argv)

    model = camera.init_random(camera.ResNet152(), seed=0).eval()
    rng = np.random.default_rng(0)
    print(
        f"ResNet-152 pool5 ({camera.parameter_count(model):,} parameters without fc), torch {torch.__version__}, "
        f"CPU; one panorama = {N_VIEWS} views; best of {args.repeats} (median)"
    )
    for shape_name in args.shapes:
        height, width = VIEW_SHAPES[shape_name]
        views = rng.integers(0, 256, (N_VIEWS, height, width, 3), dtype=np.uint8)
        configurations = [(t, b) for t in args.threads for b in args.batch_sizes]
        encoders = {b: camera.PanoramaEncoder(model, camera.DEFAULT_IMAGE_SIZE, b) for b in args.batch_sizes}
        for threads, batch in configurations:  # warm-up: first-call allocations and kernel choice
            time_once(encoders[batch], views[:batch], threads)
        times: dict[tuple[int, int], list[float]] = {c: [] for c in configurations}
        for _ in range(args.repeats):
            for threads, batch in configurations:
                times[(threads, batch)].append(time_once(encoders[batch], views, threads))
        torch.set_num_threads(args.threads[0])
        prepare = min(_timed(lambda: encoders[args.batch_sizes[0]].prepare(views)) for _ in range(args.repeats))
        print(
            f"\nviews {shape_name}: resize + normalise alone {prepare * 1e3:.0f} ms per panorama "
            f"({args.threads[0]} thread(s)), included below"
        )
        print(f"| threads | batch | ms per panorama | median | ms per view | vs batch {args.batch_sizes[0]} |")
        print("|---:|---:|---:|---:|---:|---:|")
        for threads, batch in configurations:
            best, median = min(times[(threads, batch)]), statistics.median(times[(threads, batch)])
            baseline = min(times[(threads, args.batch_sizes[0])])
            print(
                f"| {threads} | {batch} | {best * 1e3:.0f} | {median * 1e3:.0f} | {best * 1e3 / N_VIEWS:.0f} | "
                f"{baseline / best:.2f}x |"
            )
    return 0


def _timed(function) -> float:
    started = time.perf_counter()
    function()
    return time.perf_counter() - started


if __name__ == "__main__":
    sys.exit(main())
