"""The panoramic action space: 36 discretised views and the navigable candidates in them.

Views in world-frame order, candidate features (view feature + orientation code) and STOP
as msg_docs/conventions.md ("The 36 views") defines them. The orientation code is relative
to the agent's heading, so "left" and "right" mean the same wherever it faces (Fried et al.
2018; Ma et al. 2019).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from graph_sim.world import Scan, elevation_between, heading_between, wrap_angle

HEADING_BINS = 12
ELEVATION_LEVELS = 3
N_VIEWS = HEADING_BINS * ELEVATION_LEVELS
VIEW_STEP = np.pi / 6  # 30 degrees between neighbouring views
ORIENTATION_REPEAT = 32  # the paper tiles the 4-d orientation code 32x
ORIENTATION_DIM = 4 * ORIENTATION_REPEAT
STOP = 0  # action index of STOP in every candidate list
STOP_NAME = "STOP"  # names[0] of every action set (/navigable's name[0]), the word that ends an episode

VIEW_HEADINGS = (np.arange(N_VIEWS) % HEADING_BINS) * VIEW_STEP
VIEW_ELEVATIONS = (np.arange(N_VIEWS) // HEADING_BINS - 1) * VIEW_STEP


def view_index(heading: np.ndarray | float, elevation: np.ndarray | float) -> np.ndarray:
    """Index of the view (0..35) whose centre is nearest to a world heading and elevation."""
    heading_bin = np.rint(np.mod(heading, 2 * np.pi) / VIEW_STEP).astype(int) % HEADING_BINS
    level = np.clip(np.rint(np.asarray(elevation) / VIEW_STEP).astype(int) + 1, 0, ELEVATION_LEVELS - 1)
    return level * HEADING_BINS + heading_bin


def orientation_features(rel_heading: np.ndarray, rel_elevation: np.ndarray) -> np.ndarray:
    """The paper's orientation code, tiled 32x: shape (..., 128), float32."""
    rel_heading = np.asarray(rel_heading, dtype=np.float64)
    rel_elevation = np.asarray(rel_elevation, dtype=np.float64)
    code = np.stack([np.sin(rel_heading), np.cos(rel_heading), np.sin(rel_elevation), np.cos(rel_elevation)], axis=-1)
    return np.tile(code, ORIENTATION_REPEAT).astype(np.float32)


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour as seen from the agent's current pose."""

    viewpoint: str
    view_index: int
    heading: float  # world heading towards it (radians, Matterport convention)
    elevation: float  # world elevation towards it (radians, + up)
    rel_heading: float  # heading relative to the agent's, in (-pi, pi], + = to the right
    rel_elevation: float  # elevation relative to the agent's
    distance: float  # metres


@dataclass(frozen=True)
class ActionSet:
    """One step as the agent reads it, and as ``/navigable`` + ``/observation`` carry it.

    ``names[k]`` is the target of action k (``names[0]`` stands for STOP); the columns have
    one entry per action, 0 for STOP; ``features`` is (K + 1, F), row 0 = STOP = zeros, or
    None while only the ``/navigable`` half is known.
    """

    names: tuple[str, ...]
    rel_headings: np.ndarray  # rad, (-pi, pi], + = right
    rel_elevations: np.ndarray  # rad, + = up
    distances: np.ndarray  # m
    features: np.ndarray | None = None

    def __post_init__(self) -> None:
        count = len(self.names)
        if count < 1:
            raise ValueError("an action set needs at least STOP")
        for name in ("rel_headings", "rel_elevations", "distances"):
            if np.shape(getattr(self, name)) != (count,):
                raise ValueError(f"{name} has shape {np.shape(getattr(self, name))}, expected ({count},)")
        if self.features is not None and (self.features.ndim != 2 or self.features.shape[0] != count):
            raise ValueError(f"features have shape {self.features.shape}, expected ({count}, F)")

    @classmethod
    def from_candidates(cls, candidates: Sequence[Candidate], features: np.ndarray | None = None) -> ActionSet:
        """The action set of a pose's navigable candidates (``graph_sim.env.Observation``)."""
        columns = np.zeros((3, len(candidates) + 1), dtype=np.float64)
        for k, c in enumerate(candidates, start=1):
            columns[:, k] = (c.rel_heading, c.rel_elevation, c.distance)
        return cls((STOP_NAME, *(c.viewpoint for c in candidates)), *columns, features)

    @property
    def viewpoints(self) -> tuple[str, ...]:
        """Candidate viewpoint ids, without STOP (candidate k is action k + 1)."""
        return self.names[1:]

    def with_features(self, features: np.ndarray) -> ActionSet:
        return dataclasses.replace(self, features=features)


@dataclass(frozen=True)
class _NeighbourGeometry:
    """Pose-independent geometry of one viewpoint's neighbours, computed once."""

    viewpoints: tuple[str, ...]
    headings: np.ndarray
    elevations: np.ndarray
    distances: np.ndarray
    views: np.ndarray


@lru_cache(maxsize=65536)
def _geometry(scan: Scan, viewpoint: str) -> _NeighbourGeometry:
    here = scan.positions[scan.index[viewpoint]]
    neighbours = scan.neighbors(viewpoint)
    there = scan.positions[[scan.index[n] for n in neighbours]] if neighbours else np.zeros((0, 3))
    headings = np.asarray(heading_between(here, there), dtype=np.float64).reshape(-1)
    elevations = np.asarray(elevation_between(here, there), dtype=np.float64).reshape(-1)
    distances = np.linalg.norm(there - here, axis=-1)
    views = view_index(headings, elevations).reshape(-1)
    order = np.lexsort((distances, views))
    return _NeighbourGeometry(
        tuple(neighbours[i] for i in order), headings[order], elevations[order], distances[order], views[order]
    )


def navigable(scan: Scan, viewpoint: str, heading: float, elevation: float = 0.0) -> list[Candidate]:
    """Navigable neighbours of ``viewpoint`` for an agent facing ``heading``/``elevation``.

    Ordered by view index, then distance, so the order is deterministic and does not
    depend on the agent's heading (only the relative angles do).
    """
    geo = _geometry(scan, viewpoint)
    rel_h = wrap_angle(geo.headings - heading)
    rel_e = geo.elevations - elevation
    return [
        Candidate(vp, int(v), float(h), float(e), float(rh), float(re), float(d))
        for vp, v, h, e, rh, re, d in zip(
            geo.viewpoints, geo.views, geo.headings, geo.elevations, rel_h, rel_e, geo.distances, strict=False
        )
    ]


def candidate_features(view_features: np.ndarray, candidates: list[Candidate]) -> np.ndarray:
    """Features of the action set: row 0 is STOP (zeros), then one row per candidate.

    ``view_features`` is the viewpoint's (36, D) panorama; the result is (1 + K, D + 128).
    """
    if view_features.ndim != 2 or view_features.shape[0] != N_VIEWS:
        raise ValueError(f"view features must have shape (36, D), got {view_features.shape}")
    dim = view_features.shape[1]
    out = np.zeros((1 + len(candidates), dim + ORIENTATION_DIM), dtype=np.float32)
    if candidates:
        views = np.fromiter((c.view_index for c in candidates), dtype=int, count=len(candidates))
        rel_h = np.fromiter((c.rel_heading for c in candidates), dtype=float, count=len(candidates))
        rel_e = np.fromiter((c.rel_elevation for c in candidates), dtype=float, count=len(candidates))
        out[1:, :dim] = view_features[views]
        out[1:, dim:] = orientation_features(rel_h, rel_e)
    return out


def panorama_features(view_features: np.ndarray, heading: float, elevation: float = 0.0) -> np.ndarray:
    """All 36 views with their orientation relative to the agent: (36, D + 128)."""
    rel = orientation_features(wrap_angle(VIEW_HEADINGS - heading), VIEW_ELEVATIONS - elevation)
    return np.concatenate([view_features.astype(np.float32), rel], axis=1)
