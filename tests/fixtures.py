"""Tiny hand-made navigation datasets for tests (no real data needed).

Each layout is a few viewpoints at known positions, so every heading, distance and
shortest path a test expects can be worked out by hand. :func:`write_dataset` writes a
layout in the R2R on-disk formats (connectivity JSON, R2R episode JSON, features TSV)
with the :mod:`graph_sim.formats` writers, the layout the CLI reads.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from graph_sim import formats
from graph_sim.features import write_features_tsv
from graph_sim.formats import Episode, InstructionEpisode, ViewpointRecord
from graph_sim.world import Scan, World

CAMERA_HEIGHT = 1.5
FEATURE_DIM = 4
VIEWS = 36
SCAN_OFFSET = 1000.0  # feature value offset per scan, so panoramas of scans differ
VIEWPOINT_OFFSET = 100.0  # feature value offset per viewpoint within a scan

Position = tuple[float, float, float]


def make_record(image_id: str, position: Position, flags: Sequence[bool], included: bool = True) -> ViewpointRecord:
    """A connectivity record with an identity rotation at ``position``."""
    x, y, z = position
    pose = (1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0)
    return ViewpointRecord(image_id, pose, included, tuple(flags), tuple(flags), CAMERA_HEIGHT)


def make_records(
    positions: Mapping[str, Position],
    edges: Iterable[tuple[str, str]],
    excluded: Iterable[str] = (),
    symmetric: bool = True,
) -> list[ViewpointRecord]:
    """Records in ``positions`` order with symmetric unobstructed flags for ``edges``.

    With ``symmetric`` False a pair (a, b) sets ``unobstructed[a][b]`` only.
    """
    names = list(positions)
    flags = {name: [False] * len(names) for name in names}
    for a, b in edges:
        flags[a][names.index(b)] = True
        if symmetric:
            flags[b][names.index(a)] = True
    excluded = set(excluded)
    return [make_record(name, positions[name], flags[name], name not in excluded) for name in names]


# ---------------------------------------------------------------------------- layouts

# "corridor": a0 -2- a1 -2- a2 -3- a3 -4- a4 -2.5- a5, north (+y) then east (+x) then
# north again. "ax" is excluded (flagged unobstructed to a1, so it must not become a node).
#
#            a5 (3, 10.5)
#            |
#            a4 (3, 8)
#            |
#   a2 ----- a3 (3, 4)
#   |
#   a1   ax (excluded)
#   |
#   a0 (0, 0)
CORRIDOR = "corridor"
CORRIDOR_POSITIONS: dict[str, Position] = {
    "a0": (0.0, 0.0, 0.0),
    "a1": (0.0, 2.0, 0.0),
    "a2": (0.0, 4.0, 0.0),
    "a3": (3.0, 4.0, 0.0),
    "a4": (3.0, 8.0, 0.0),
    "a5": (3.0, 10.5, 0.0),
    "ax": (1.0, 2.0, 0.0),
}
CORRIDOR_EDGES = [("a0", "a1"), ("a1", "a2"), ("a2", "a3"), ("a3", "a4"), ("a4", "a5"), ("a1", "ax")]
CORRIDOR_EXCLUDED = ("ax",)

# "deadend": b0 whose only neighbour b1 lies straight behind an agent facing +y (south),
# and b2, an isolated viewpoint with no neighbour at all.
DEADEND = "deadend"
DEADEND_POSITIONS: dict[str, Position] = {"b0": (0.0, 0.0, 0.0), "b1": (0.0, -2.0, 0.0), "b2": (10.0, 10.0, 0.0)}
DEADEND_EDGES = [("b0", "b1")]

# "star": a hub c with neighbours in every direction, two in one view (e, e_far), one
# above and one below the horizon. Records deliberately not in view order.
STAR = "star"
STAR_POSITIONS: dict[str, Position] = {
    "c": (0.0, 0.0, 0.0),
    "w": (-2.0, 0.0, 0.0),  # heading 3pi/2, view 21
    "up": (0.0, 2.0, 1.2),  # heading 0, elevation atan(0.6) = +31 deg, view 24
    "e_far": (4.0, 0.0, 0.0),  # heading pi/2, view 15, 4 m
    "s": (0.0, -3.0, 0.0),  # heading pi, view 18
    "down": (2.0, 0.0, -1.2),  # heading pi/2, elevation -31 deg, view 3
    "n": (0.0, 2.0, 0.0),  # heading 0, view 12
    "e": (2.0, 0.0, 0.0),  # heading pi/2, view 15, 2 m
}
STAR_EDGES = [("c", name) for name in STAR_POSITIONS if name != "c"]

LAYOUTS: dict[str, tuple[dict[str, Position], list[tuple[str, str]], tuple[str, ...]]] = {
    CORRIDOR: (CORRIDOR_POSITIONS, CORRIDOR_EDGES, CORRIDOR_EXCLUDED),
    DEADEND: (DEADEND_POSITIONS, DEADEND_EDGES, ()),
    STAR: (STAR_POSITIONS, STAR_EDGES, ()),
}


def layout_records(name: str) -> list[ViewpointRecord]:
    positions, edges, excluded = LAYOUTS[name]
    return make_records(positions, edges, excluded)


def make_scan(name: str) -> Scan:
    return Scan.from_records(name, layout_records(name))


def make_world(names: Sequence[str] = (CORRIDOR, DEADEND, STAR)) -> World:
    return World({name: make_scan(name) for name in names})


# ---------------------------------------------------------------------------- features


def panorama(scan: str, viewpoint: str, dim: int = FEATURE_DIM) -> np.ndarray:
    """(36, D) float32 whose row ``k`` is all ``k + offsets``: which view a row came from,
    and of which viewpoint, can be read back from any value of it."""
    positions = LAYOUTS[scan][0]
    offset = SCAN_OFFSET * list(LAYOUTS).index(scan) + VIEWPOINT_OFFSET * list(positions).index(viewpoint)
    return np.repeat(np.arange(VIEWS, dtype=np.float32)[:, None] + np.float32(offset), dim, axis=1)


def feature_source(scan: str, viewpoint: str) -> np.ndarray:
    """A :data:`graph_sim.env.FeatureSource` over :func:`panorama`."""
    return panorama(scan, viewpoint)


# ---------------------------------------------------------------------------- episodes


def episode(
    path_id: int,
    scan: str,
    path: Sequence[str],
    heading: float = 0.0,
    distance: float | None = None,
    instructions: Sequence[str] = ("walk ahead",),
) -> Episode:
    """An R2R episode; ``distance`` defaults to the path's true length on the graph."""
    if distance is None:
        distance = make_scan(scan).path_length(list(path))
    return Episode(path_id, scan, tuple(path), float(heading), float(distance), tuple(instructions))


def instruction(scan: str, path: Sequence[str], heading: float = 0.0, instr_id: str = "0_0") -> InstructionEpisode:
    """One instruction episode, the unit the environment and the baselines run."""
    path_id = int(instr_id.split("_")[0])
    length = make_scan(scan).path_length(list(path))
    return InstructionEpisode(instr_id, path_id, scan, tuple(path), float(heading), length, "walk ahead")


def write_dataset(
    root: Path,
    splits: Mapping[str, Sequence[Episode]],
    scans: Sequence[str] = (CORRIDOR, DEADEND),
    with_features: bool = True,
) -> Path:
    """Write ``root/connectivity/*``, ``root/R2R_<split>.json`` and ``root/features.tsv``."""
    root = Path(root)
    for scan in scans:
        formats.write_connectivity(formats.connectivity_path(root / "connectivity", scan), layout_records(scan))
    (root / "connectivity" / formats.SCANS_LIST_NAME).write_text("".join(f"{scan}\n" for scan in scans))
    for split, episodes in splits.items():
        formats.write_episodes(root / f"R2R_{split}.json", episodes)
    if with_features:
        items = [(scan, viewpoint, panorama(scan, viewpoint)) for scan in scans for viewpoint in LAYOUTS[scan][0]]
        write_features_tsv(root / "features.tsv", items)
    return root


def per_seed_results(rng: np.random.Generator, episodes: Sequence[str], rate: float, seeds: int = 3) -> list[dict]:
    """An ablation row's ``per_seed`` results: each episode succeeds with probability ``rate``, SPL 0.9 x success."""
    per_seed = []
    for _ in range(seeds):
        success = (rng.random(len(episodes)) < rate).astype(float)
        scores = {"success": float(success.mean()), "spl": float(success.mean() * 0.9)}
        per_seed.append(
            {"final": scores, "per_episode": {e: [s, s * 0.9] for e, s in zip(episodes, success, strict=True)}}
        )
    return per_seed
