"""Facts about a dataset, checked against the data's own claims.

For the connectivity graphs: scans, viewpoints (all / included), undirected navigable
edges. For each episode file: episodes, instructions, scans used, path hops and length,
and the consistency checks every R2R episode must pass — its ``distance`` equals the
length of its reference path on the graph, consecutive path viewpoints are neighbours,
and no path uses an excluded or unknown viewpoint. For a features TSV (``--features``):
every line's features field is decoded, as an agent would decode it, so a corrupt line is
found here rather than in the middle of an evaluation.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graph_sim import formats
from graph_sim.dataset import PathProblem, path_problems
from graph_sim.features import FeatureStore
from graph_sim.world import World

# R2R files store distances rounded to 2 decimals; anything beyond rounding is a mismatch.
DISTANCE_TOLERANCE = 0.0051


@dataclass
class EpisodeFileStats:
    path: Path
    episodes: int = 0
    instructions: int = 0
    scans: int = 0
    mean_hops: float = 0.0
    mean_distance: float = 0.0
    distance_mismatches: list[str] = field(default_factory=list)
    broken_paths: list[str] = field(default_factory=list)  # consecutive viewpoints not neighbours
    excluded_viewpoints: list[str] = field(default_factory=list)
    unknown: list[str] = field(default_factory=list)  # unknown scan or viewpoint

    @property
    def problems(self) -> list[str]:
        """Every problem found, by kind: distance mismatches, broken paths, excluded, unknown."""
        return self.distance_mismatches + self.broken_paths + self.excluded_viewpoints + self.unknown

    @property
    def checked(self) -> int:
        """Episodes whose distance could be compared (valid paths of known viewpoints)."""
        return self.episodes - len(self.broken_paths) - len(self.excluded_viewpoints) - len(self.unknown)


def check_episodes(world: World, path: Path, episodes: Sequence[formats.Episode]) -> EpisodeFileStats:
    """Counts and consistency problems of one episode file; paths are judged by :func:`path_problems`."""
    stats = EpisodeFileStats(
        Path(path), len(episodes), sum(len(e.instructions) for e in episodes), len({e.scan for e in episodes})
    )
    hops: list[int] = []
    lengths: list[float] = []
    for ep in episodes:
        label = f"path_id {ep.path_id}"
        problems = path_problems(world, ep.scan, ep.path)
        by_kind: dict[str, list[PathProblem]] = {}
        for problem in problems:
            by_kind.setdefault(problem.kind, []).append(problem)
        if "scan" in by_kind:
            stats.unknown.append(f"{label}: scan {ep.scan}")
        if "excluded" in by_kind:
            stats.excluded_viewpoints.append(f"{label}: {', '.join(p.viewpoint or '' for p in by_kind['excluded'])}")
        if "viewpoint" in by_kind:
            stats.unknown.append(f"{label}: viewpoint {', '.join(p.viewpoint or '' for p in by_kind['viewpoint'])}")
        for kind in ("hop", "unreachable"):
            stats.broken_paths.extend(f"{label}: {p.message}" for p in by_kind.get(kind, ()))
        if problems:
            continue
        length = world[ep.scan].path_length(ep.path)
        hops.append(len(ep.path) - 1)
        lengths.append(length)
        if abs(length - ep.distance) > DISTANCE_TOLERANCE:
            stats.distance_mismatches.append(f"{label}: distance {ep.distance} but path length {length:.4f}")
    stats.mean_hops = float(np.mean(hops)) if hops else 0.0
    stats.mean_distance = float(np.mean(lengths)) if lengths else 0.0
    return stats


def per_scan_table(
    records: dict[str, list[formats.ViewpointRecord]], world: World, episodes: Sequence[formats.Episode] = ()
) -> str:
    """One line per scan: viewpoints (all / included / excluded), edges, episodes using it."""
    used = Counter(ep.scan for ep in episodes)
    lines = ["| scan | viewpoints | included | excluded | edges | episodes |", "|---|---:|---:|---:|---:|---:|"]
    for scan in sorted(records):
        total = len(records[scan])
        included = len(world[scan]) if scan in world else 0
        edges = len(world[scan].edges) if scan in world else 0
        lines.append(f"| {scan} | {total} | {included} | {total - included} | {edges} | {used[scan]} |")
    return "\n".join(lines)


def format_report(world: World, total_records: int, files: Sequence[EpisodeFileStats], show: int = 5) -> str:
    included = world.viewpoint_count
    lines = [
        f"scans:       {len(world)}",
        f"viewpoints:  {total_records} ({included} included, {total_records - included} excluded)",
        f"edges:       {world.edge_count} undirected navigable edges between included viewpoints",
    ]
    for s in files:
        mismatches = len(s.distance_mismatches)
        agree = f"NO, {mismatches} of {s.checked}" if mismatches else f"yes, all {s.checked}"
        lines += [
            f"{s.path.name}:",
            f"  episodes {s.episodes}, instructions {s.instructions}, scans {s.scans}, "
            f"mean hops {s.mean_hops:.2f}, mean path length {s.mean_distance:.2f} m",
            f"  distance == reference path length: {agree} checked",
            f"  broken paths {len(s.broken_paths)}, excluded viewpoints used {len(s.excluded_viewpoints)}, "
            f"unknown scans/viewpoints {len(s.unknown)}  -> {'PROBLEMS' if s.problems else 'OK'}",
        ]
        lines += [f"    {problem}" for problem in s.problems[:show]]
    return "\n".join(lines)


@dataclass
class FeatureFileStats:
    path: Path
    lines: int = 0
    dim: int | None = None
    checked: int = 0  # lines whose features field was decoded and found valid
    problem: str | None = None  # the first FormatError: file, line, field
    missing: list[tuple[str, str]] = field(default_factory=list)  # included viewpoints without a line


def check_features(path: Path, world: World | None = None, progress: bool = False) -> FeatureFileStats:
    """Decode every line of a features TSV; a malformed one is recorded as ``problem``, not raised.

    Lines without a graph and graph viewpoints without a line are not errors (a file may
    cover a subset of the scans); the included viewpoints of ``world`` without a line are
    listed, because an agent cannot be run in them.
    """
    stats = FeatureFileStats(Path(path))
    try:
        with FeatureStore(path, cache_size=0) as store:
            stats.lines, stats.dim = len(store), store.dim
            if world is not None:
                stats.missing = [(name, v) for name in world for v in world[name].viewpoints if (name, v) not in store]
            stats.checked = store.check_lines(progress=progress)
    except formats.FormatError as error:
        stats.problem = str(error)
    return stats


def format_features_report(stats: FeatureFileStats, show: int = 5) -> str:
    if stats.problem is not None:
        counts = f"{stats.lines} lines, D = {stats.dim}, " if stats.lines else ""
        return f"features {stats.path.name}:\n  {counts}a line does not decode  -> PROBLEMS\n    {stats.problem}"
    lines = [
        f"features {stats.path.name}:",
        f"  {stats.lines} lines, D = {stats.dim}, all {stats.checked} features fields decode to finite values  -> OK",
        f"  included viewpoints of the graphs without a line: {len(stats.missing)}",
    ]
    lines += [f"    {scan}/{viewpoint}" for scan, viewpoint in stats.missing[:show]]
    return "\n".join(lines)
