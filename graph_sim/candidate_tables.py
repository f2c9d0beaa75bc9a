"""Navigable candidates tabulated once per scan, so :class:`graph_sim.env.BatchEnv` observes a batch by gathers.

Each scan's neighbours are laid out in CSR over its viewpoints, in the order
:func:`graph_sim.panorama.navigable` lists them (neighbour ids, world headings and
elevations, distances, view indices); the orientation codes and feature matrices built
from those rows are value for value what :func:`~graph_sim.panorama.candidate_features`
gives pose by pose (``tests/test_env.py`` checks both).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from graph_sim.panorama import ORIENTATION_DIM, ORIENTATION_REPEAT, Candidate, view_index
from graph_sim.world import Scan, elevation_between, heading_between


@dataclass(frozen=True)
class ScanTable:
    """One scan's navigable neighbours, node by node in CSR layout, in ``navigable`` order."""

    counts: np.ndarray  # (N,) candidates per viewpoint
    neighbours: np.ndarray  # (C,) scan-local index of each candidate
    headings: np.ndarray  # (C,) world heading towards it
    elevations: np.ndarray  # (C,) world elevation towards it
    distances: np.ndarray  # (C,) metres
    views: np.ndarray  # (C,) view index 0..35
    names: tuple[str, ...]  # (C,) candidate viewpoint ids


@lru_cache(maxsize=1024)
def scan_table(scan: Scan) -> ScanTable:
    """The values :func:`graph_sim.panorama._geometry` gives viewpoint by viewpoint, for all at once.

    The same elementwise numpy operations on every edge of the scan (``tests/test_env.py``
    checks the table against ``_geometry`` value for value); the stable sort by (viewpoint,
    view, distance) keeps ``_geometry``'s tie order.
    """
    counts = np.diff(scan.neighbor_indptr).astype(np.int64)
    rows = np.repeat(np.arange(len(scan), dtype=np.int64), counts)
    columns = np.asarray(scan.neighbor_indices, dtype=np.int64)
    here, there = scan.positions[rows], scan.positions[columns]
    headings = np.asarray(heading_between(here, there), dtype=np.float64).reshape(-1)
    elevations = np.asarray(elevation_between(here, there), dtype=np.float64).reshape(-1)
    distances = np.linalg.norm(there - here, axis=-1).reshape(-1)
    views = np.asarray(view_index(headings, elevations)).reshape(-1).astype(np.int64)
    order = np.lexsort((distances, views, rows))
    neighbours = columns[order]
    return ScanTable(
        counts=counts,
        neighbours=neighbours,
        headings=headings[order],
        elevations=elevations[order],
        distances=distances[order],
        views=views[order],
        names=tuple(scan.viewpoints[i] for i in neighbours.tolist()),
    )


@dataclass(frozen=True)
class Tables:
    """Every registered scan's table, concatenated: global node ids, global candidate rows.

    Registering a scan builds a new instance (append-only, ids never change), so an
    observation that still holds an old one stays valid.
    """

    node_names: tuple[str, ...]  # (N,) viewpoint id of each global node
    indptr: np.ndarray  # (N + 1,) candidates of node g are rows indptr[g]:indptr[g + 1]
    neighbours: np.ndarray  # (C,) global node id of each candidate
    headings: np.ndarray
    elevations: np.ndarray
    distances: np.ndarray
    views: np.ndarray
    names: tuple[str, ...]  # (C,) candidate viewpoint ids

    @classmethod
    def empty(cls) -> Tables:
        floats, ints = np.zeros(0, dtype=np.float64), np.zeros(0, dtype=np.int64)
        return cls((), np.zeros(1, dtype=np.int64), ints, floats, floats, floats, ints, ())

    def extended(self, scans: Sequence[Scan]) -> Tables:
        tables = [scan_table(scan) for scan in scans]
        offsets = np.cumsum([len(self.node_names), *(len(scan) for scan in scans)])[:-1]
        counts = np.concatenate([t.counts for t in tables])
        indptr = np.concatenate([self.indptr, self.indptr[-1] + np.cumsum(counts)])
        return Tables(
            node_names=self.node_names + tuple(name for scan in scans for name in scan.viewpoints),
            indptr=indptr,
            neighbours=np.concatenate(
                [self.neighbours, *(t.neighbours + o for t, o in zip(tables, offsets, strict=True))]
            ),
            headings=np.concatenate([self.headings, *(t.headings for t in tables)]),
            elevations=np.concatenate([self.elevations, *(t.elevations for t in tables)]),
            distances=np.concatenate([self.distances, *(t.distances for t in tables)]),
            views=np.concatenate([self.views, *(t.views for t in tables)]),
            names=self.names + tuple(name for t in tables for name in t.names),
        )


class StepView:
    """The candidate rows of one observed batch, kept for building candidate lists on demand."""

    __slots__ = ("ends", "flat", "rel_elevation", "rel_heading", "starts", "tables")

    def __init__(self, tables: Tables, flat, rel_heading, rel_elevation, starts: list, ends: list) -> None:
        self.tables = tables
        self.flat = flat  # (T,) global candidate row of each observed candidate
        self.rel_heading = rel_heading
        self.rel_elevation = rel_elevation
        self.starts = starts  # observation b's candidates are flat[starts[b]:ends[b]]
        self.ends = ends


class PendingCandidates:
    """An observation's candidate list, not built yet."""

    __slots__ = ("row", "view")

    def __init__(self, view: StepView, row: int) -> None:
        self.view = view
        self.row = row

    @property
    def count(self) -> int:
        return self.view.ends[self.row] - self.view.starts[self.row]

    def __reduce__(self) -> tuple[type, tuple[list[Candidate]]]:
        return (list, (self.build(),))  # pickled (and deep-copied) as the list it stands for, not the batch

    def build(self) -> list[Candidate]:
        view, t = self.view, self.view.tables
        lo, hi = view.starts[self.row], view.ends[self.row]
        rows = view.flat[lo:hi]
        names = [t.names[r] for r in rows.tolist()]
        return [
            Candidate(*values)
            for values in zip(
                names,
                t.views[rows].tolist(),
                t.headings[rows].tolist(),
                t.elevations[rows].tolist(),
                view.rel_heading[lo:hi].tolist(),
                view.rel_elevation[lo:hi].tolist(),
                t.distances[rows].tolist(),
                strict=True,
            )
        ]


def orientation_code(rel_heading: np.ndarray, rel_elevation: np.ndarray) -> np.ndarray:
    """:func:`graph_sim.panorama.orientation_features`, value for value: (T, 128) float32."""
    count = len(rel_heading)
    code = np.empty((count, 1, 4), dtype=np.float32)
    code[:, 0, 0] = np.sin(rel_heading)
    code[:, 0, 1] = np.cos(rel_heading)
    code[:, 0, 2] = np.sin(rel_elevation)
    code[:, 0, 3] = np.cos(rel_elevation)
    tiled = np.empty((count, ORIENTATION_REPEAT, 4), dtype=np.float32)
    tiled[...] = code  # np.tile(code, 32), without its Python overhead
    return tiled.reshape(count, ORIENTATION_DIM)


def feature_matrix(panorama: np.ndarray, views: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """One observation's (1 + K, D + 128) matrix: STOP (zeros), then view feature + orientation code."""
    dim = panorama.shape[1]
    matrix = np.zeros((1 + len(views), dim + ORIENTATION_DIM), dtype=np.float32)
    if len(views):
        matrix[1:, :dim] = panorama[views]
        matrix[1:, dim:] = orientation
    return matrix


def batch_features(
    panoramas: Sequence[np.ndarray],
    views: np.ndarray,
    orientation: np.ndarray,
    rows: np.ndarray,
    starts: list[int],
    ends: list[int],
) -> list[np.ndarray]:
    """Each observation's :func:`feature_matrix`, as views of one buffer for the batch.

    Observation b owns the buffer's rows ``starts[b] + b`` (STOP) to ``ends[b] + b``;
    ``rows`` are the candidate rows, ``orientation`` their codes. Panoramas of different
    widths get one matrix each.
    """
    dim = panoramas[0].shape[1]
    if any(panorama.shape[1] != dim for panorama in panoramas):
        return [
            feature_matrix(panorama, views[lo:hi], orientation[lo:hi])
            for panorama, lo, hi in zip(panoramas, starts, ends, strict=True)
        ]
    buffer = np.zeros((ends[-1] + len(panoramas), dim + ORIENTATION_DIM), dtype=np.float32)
    for b, (panorama, lo, hi) in enumerate(zip(panoramas, starts, ends, strict=True)):
        if hi > lo:
            buffer[lo + b + 1 : hi + b + 1, :dim] = panorama[views[lo:hi]]
    buffer[rows, dim:] = orientation
    return [buffer[lo + b : hi + b + 1] for b, (lo, hi) in enumerate(zip(starts, ends, strict=True))]
