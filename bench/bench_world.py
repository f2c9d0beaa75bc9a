#!/usr/bin/env python3
"""Benchmark the world model: all-pairs tables vs networkx, and the on-disk cache.

Reads ``../shared/r2r/connectivity`` (relative to the repository root) when it exists,
else writes a generated world of random geometric graphs with the same overall size as
the Matterport3D set (about 10,000 viewpoints in 90 scans) and reads that. Each timing
is the best of ``--repeat`` runs, in seconds.

    .venv/bin/python bench/bench_world.py [--connectivity DIR] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

import networkx as nx
import numpy as np
import scipy.sparse.csgraph

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_sim import formats, world  # noqa: E402  (needs REPO_ROOT on sys.path)
from graph_sim.formats import ViewpointRecord  # noqa: E402
from graph_sim.world import Scan  # noqa: E402

DEFAULT_CONNECTIVITY = REPO_ROOT.parent / "shared" / "r2r" / "connectivity"

# Generated world: sizes chosen to resemble the Matterport3D buildings.
SYNTHETIC_SCANS = 90
SYNTHETIC_VIEWPOINTS = 10_000
SYNTHETIC_MIN_SCAN_SIZE = 8
SYNTHETIC_EXCLUDED_FRACTION = 0.02
SYNTHETIC_SPACING_M = 2.0  # typical distance between neighbouring panoramas
SYNTHETIC_LINK_RADIUS_M = 2.6  # pairs closer than this are candidates for an extra edge
SYNTHETIC_LINK_PROBABILITY = 0.5  # the rest are blocked by walls (mean degree near the real 4)
SYNTHETIC_FLOOR_HEIGHT_M = 3.0
SYNTHETIC_FLOORS = 3
CAMERA_HEIGHT_M = 1.5

Result = TypeVar("Result")


def _record(image_id: str, position: np.ndarray, included: bool, flags: np.ndarray) -> ViewpointRecord:
    x, y, z = (float(value) for value in position)
    pose = (1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0)
    as_tuple = tuple(flags.tolist())
    return ViewpointRecord(image_id, pose, included, as_tuple, as_tuple, CAMERA_HEIGHT_M)


def generate_world(seed: int, scans: int, viewpoints: int) -> dict[str, list[ViewpointRecord]]:
    """Connected random geometric graphs, one per scan, with a few excluded viewpoints."""
    rng = np.random.default_rng(seed)
    weights = rng.lognormal(mean=0.0, sigma=0.6, size=scans)
    sizes = np.maximum(SYNTHETIC_MIN_SCAN_SIZE, np.round(weights / weights.sum() * viewpoints)).astype(int)
    result: dict[str, list[ViewpointRecord]] = {}
    for scan_number, size in enumerate(sizes):
        floors = rng.integers(1, SYNTHETIC_FLOORS + 1)
        side = SYNTHETIC_SPACING_M * np.sqrt(size / floors)
        positions = np.column_stack(
            [
                rng.uniform(0.0, side, size),
                rng.uniform(0.0, side, size),
                rng.integers(0, floors, size) * SYNTHETIC_FLOOR_HEIGHT_M,
            ]
        )
        gaps = np.linalg.norm(positions[:, None] - positions[None], axis=2)
        # A Euclidean spanning tree keeps each building connected (its shortest links between
        # floors play the stairs); nearby pairs then add the loops of corridors and rooms.
        tree = scipy.sparse.csgraph.minimum_spanning_tree(gaps).toarray() > 0
        nearby = np.triu(gaps < SYNTHETIC_LINK_RADIUS_M, k=1) & (rng.random((size, size)) < SYNTHETIC_LINK_PROBABILITY)
        linked = tree | nearby
        flags = linked | linked.T
        included = rng.random(size) >= SYNTHETIC_EXCLUDED_FRACTION
        ids = [f"{scan_number:03d}{index:05d}{rng.integers(1 << 60):016x}" for index in range(size)]
        result[f"synthetic{scan_number:03d}"] = [
            _record(ids[i], positions[i], bool(included[i]), flags[i]) for i in range(size)
        ]
    return result


def best_of(repeat: int, task: Callable[[], Result], before: Callable[[], None] | None = None) -> tuple[float, Result]:
    """Smallest wall time over ``repeat`` runs (``before`` runs untimed each time)."""
    best = float("inf")
    result: Result
    for _ in range(repeat):
        if before is not None:
            before()
        start = time.perf_counter()
        result = task()
        best = min(best, time.perf_counter() - start)
    return best, result


def build_all(records: Mapping[str, Sequence[ViewpointRecord]], cache_dir: Path | None) -> dict[str, Scan]:
    return {name: Scan.from_records(name, scan_records, cache_dir) for name, scan_records in records.items()}


def networkx_baseline(graphs: Sequence[nx.Graph]) -> int:
    """Plain networkx all-pairs Dijkstra lengths, fully materialised; returns pair count."""
    pairs = 0
    for graph in graphs:
        lengths = dict(nx.all_pairs_dijkstra_path_length(graph, weight="weight"))
        pairs += sum(len(row) for row in lengths.values())
    return pairs


def solve_only(scans: Sequence[Scan]) -> int:
    for scan in scans:
        world._solve_all_pairs(scan.adjacency)
    return len(scans)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--connectivity",
        type=Path,
        default=DEFAULT_CONNECTIVITY if DEFAULT_CONNECTIVITY.is_dir() else None,
        help="directory of <scan>_connectivity.json files (default: ../shared/r2r/connectivity if present, "
        "else a generated world)",
    )
    parser.add_argument("--synthetic", action="store_true", help="use the generated world even if real data exists")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per measurement (best is shown)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated world")
    parser.add_argument("--scans", type=int, default=SYNTHETIC_SCANS, help="scans in the generated world")
    parser.add_argument(
        "--viewpoints", type=int, default=SYNTHETIC_VIEWPOINTS, help="viewpoints in the generated world"
    )
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    if args.synthetic:
        args.connectivity = None
    elif args.connectivity is not None and not args.connectivity.is_dir():
        parser.error(f"--connectivity {args.connectivity} is not a directory")

    with tempfile.TemporaryDirectory(prefix="bench_world-") as scratch:
        scratch_dir = Path(scratch)
        if args.connectivity is None:
            source = scratch_dir / "connectivity"
            source.mkdir()
            for name, scan_records in generate_world(args.seed, args.scans, args.viewpoints).items():
                formats.write_connectivity(formats.connectivity_path(source, name), scan_records)
            label = f"generated (seed {args.seed}, {args.scans} scans)"
        else:
            source = args.connectivity
            label = str(source)

        load_s, records = best_of(args.repeat, lambda: formats.load_connectivity_dir(source))
        build_s, scans = best_of(args.repeat, lambda: build_all(records, None))
        solve_s, _ = best_of(args.repeat, lambda: solve_only(list(scans.values())))
        graphs = [scan.graph for scan in scans.values()]
        baseline_s, pair_count = best_of(args.repeat, lambda: networkx_baseline(graphs))

        cache_dir = scratch_dir / "cache"

        def clear_cache() -> None:
            for stale in cache_dir.glob("*.npz") if cache_dir.is_dir() else ():
                stale.unlink()

        cold_s, _ = best_of(args.repeat, lambda: build_all(records, cache_dir), before=clear_cache)
        warm_s, cached = best_of(args.repeat, lambda: build_all(records, cache_dir))
        cache_bytes = sum(path.stat().st_size for path in cache_dir.glob("*.npz"))

        mismatched = [name for name in scans if not np.array_equal(scans[name].next_hop, cached[name].next_hop)]
        if mismatched:
            print(f"cached tables differ from computed ones for {mismatched}", file=sys.stderr)
            return 1
        finite = sum(int(np.isfinite(scan.distances).sum()) for scan in scans.values())
        if finite != pair_count:
            print(f"reachable pairs differ: ours {finite}, networkx {pair_count}", file=sys.stderr)
            return 1

        in_files = sum(len(scan_records) for scan_records in records.values())
        included = sum(len(scan) for scan in scans.values())
        edges = sum(len(scan.edges) for scan in scans.values())
        largest = max(len(scan) for scan in scans.values())
        rows = [
            ("source", label),
            ("scans", f"{len(scans)}"),
            ("viewpoints in files / included", f"{in_files} / {included} (largest scan {largest})"),
            ("undirected edges", f"{edges}"),
            ("reachable ordered pairs", f"{finite}"),
            ("JSON load (formats.load_connectivity_dir)", f"{load_s:.3f} s"),
            ("networkx all_pairs_dijkstra_path_length", f"{baseline_s:.3f} s"),
            ("ours: Scan.from_records, no cache", f"{build_s:.3f} s"),
            ("  of which distances + next_hop solve", f"{solve_s:.3f} s"),
            ("ratio networkx / ours (no cache)", f"{baseline_s / build_s:.1f}x"),
            ("cold cache (compute + write .npz)", f"{cold_s:.3f} s"),
            ("cached reload (from .npz)", f"{warm_s:.3f} s"),
            ("cache size", f"{cache_bytes / 2**20:.1f} MiB"),
        ]
        width = max(len(name) for name, _ in rows)
        print(f"bench_world (best of {args.repeat})")
        for name, value in rows:
            print(f"  {name:<{width}}  {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
