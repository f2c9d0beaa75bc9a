"""The navigation world: one graph per building, with all-pairs shortest paths.

Agents, oracles and metrics all ask the same questions many times per episode ("how far
is the goal?", "which neighbour leads towards it?"), so each :class:`Scan` answers them
from dense tables computed once, vectorised, and cached on disk keyed by the graph's
content. The Matterport3D simulator conventions are used throughout (msg_docs/conventions.md):
heading 0 along +y and positive clockwise seen from above, elevation positive up.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import os
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from graph_sim import formats
from graph_sim.formats import FormatError, ViewpointRecord, atomic_output

if TYPE_CHECKING:  # scipy and networkx are imported where they are used: a tenth of a second each at start-up
    import networkx as nx
    import scipy.sparse

__all__ = [
    "CACHE_DIR_ENV",
    "DEFAULT_CACHE",
    "Scan",
    "World",
    "default_cache_dir",
    "elevation_between",
    "heading_between",
    "wrap_angle",
]

_log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi
POSE_SIZE = 16  # 4x4 row-major camera-to-world matrix
POSITION_POSE_ENTRIES = (3, 7, 11)  # translation column of the pose
UNREACHABLE = -1  # next_hop entry where no path exists
CACHE_DIR_ENV = "SELFMON_CACHE_DIR"
# Bump when the cached arrays or the way they are computed change, so stale files are
# never mistaken for current ones.
CACHE_FORMAT_VERSION = 1
CACHE_HASH_HEX_CHARS = 16  # characters of the content hash used in the file name
CACHE_FILE_MODE = 0o644


class _DefaultCache:
    """Sentinel type: 'use :func:`default_cache_dir`', distinct from ``None`` (no cache)."""

    def __repr__(self) -> str:
        return "DEFAULT_CACHE"


DEFAULT_CACHE = _DefaultCache()
CacheDir = Path | str | None | _DefaultCache


def default_cache_dir() -> Path:
    """``$SELFMON_CACHE_DIR`` if set, else ``~/.cache/selfmon_ros/graphs``."""
    configured = os.environ.get(CACHE_DIR_ENV)
    if configured:
        return Path(configured).expanduser()
    return Path.home() / ".cache" / "selfmon_ros" / "graphs"


def _resolve_cache_dir(cache_dir: CacheDir) -> Path | None:
    if isinstance(cache_dir, _DefaultCache):
        return default_cache_dir()
    return None if cache_dir is None else Path(cache_dir)


# --------------------------------------------------------------------------- angles


def _scalar_or_array(values: np.ndarray) -> float | np.ndarray:
    """Plain ``float`` for 0-d results so scalar callers never see numpy scalars."""
    return float(values) if values.ndim == 0 else values


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap radians to (-pi, pi], broadcasting: one canonical value for signed heading differences."""
    wrapped = math.pi - np.mod(math.pi - np.asarray(angle, dtype=np.float64), TWO_PI)
    # np.mod can round up to exactly 2*pi for tiny negative inputs, giving -pi.
    wrapped = np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)
    return _scalar_or_array(wrapped)


def _displacements(p_from: Sequence[float] | np.ndarray, p_to: Sequence[float] | np.ndarray) -> np.ndarray:
    start = np.asarray(p_from, dtype=np.float64)
    end = np.asarray(p_to, dtype=np.float64)
    if start.shape[-1:] != (3,) or end.shape[-1:] != (3,):
        raise ValueError(f"positions must have a last axis of size 3, got {start.shape} and {end.shape}")
    return end - start


def heading_between(p_from: Sequence[float] | np.ndarray, p_to: Sequence[float] | np.ndarray) -> float | np.ndarray:
    """Heading from ``p_from`` towards ``p_to`` in [0, 2*pi): 0 along +y, clockwise; broadcasts over (..., 3).

    ``atan2(dx, dy)``, not ``atan2(dy, dx)``: Matterport3D measures heading from +y towards +x.
    """
    delta = _displacements(p_from, p_to)
    heading = np.mod(np.arctan2(delta[..., 0], delta[..., 1]), TWO_PI)
    heading = np.where(heading >= TWO_PI, 0.0, heading)  # np.mod rounding for tiny negatives
    return _scalar_or_array(heading)


def elevation_between(p_from: Sequence[float] | np.ndarray, p_to: Sequence[float] | np.ndarray) -> float | np.ndarray:
    """Elevation from ``p_from`` towards ``p_to`` in [-pi/2, pi/2], positive up; broadcasts."""
    delta = _displacements(p_from, p_to)
    horizontal = np.hypot(delta[..., 0], delta[..., 1])
    return _scalar_or_array(np.arctan2(delta[..., 2], horizontal))


# --------------------------------------------------------------------------- records -> graph


def _records_to_arrays(
    records: Sequence[ViewpointRecord], source: str
) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate records; return ids, included mask, poses (R,16), heights, unobstructed (R,R)."""
    count = len(records)
    seen: dict[str, int] = {}  # id -> record number, in record order
    for number, record in enumerate(records):
        image_id = record.image_id
        if not isinstance(image_id, str) or not image_id:
            raise FormatError(source, number, "image_id", f"must be a non-empty string, got {image_id!r}")
        if image_id in seen:
            raise FormatError(
                source, image_id, "image_id", f"duplicate viewpoint id (records {seen[image_id]} and {number})"
            )
        seen[image_id] = number
        if len(record.pose) != POSE_SIZE:
            raise FormatError(source, image_id, "pose", f"expected {POSE_SIZE} numbers, got {len(record.pose)}")
        flag_count = len(record.unobstructed)
        if flag_count != count:
            problem = f"expected one flag per record ({count}), got {flag_count}"
            raise FormatError(source, image_id, "unobstructed", problem)
    image_ids = list(seen)
    included = np.fromiter((bool(record.included) for record in records), dtype=bool, count=count)
    try:
        poses = np.array([record.pose for record in records], dtype=np.float64).reshape(count, POSE_SIZE)
        heights = np.array([record.height for record in records], dtype=np.float64).reshape(count)
    except (TypeError, ValueError) as error:
        raise FormatError(source, None, "pose/height", f"non-numeric value: {error}") from error
    # Excluded viewpoints never become nodes, so only included positions must be usable.
    unusable = np.flatnonzero(~np.isfinite(poses[:, list(POSITION_POSE_ENTRIES)]).all(axis=1) & included)
    if unusable.size:
        raise FormatError(source, image_ids[unusable[0]], "pose", "position is not finite")
    # Every row was checked to hold ``count`` flags, so one flat pass fills the matrix.
    flat_flags = itertools.chain.from_iterable(record.unobstructed for record in records)
    unobstructed = np.fromiter(flat_flags, dtype=bool, count=count * count).reshape(count, count)
    return image_ids, included, poses, heights, unobstructed


def _edges_from_unobstructed(unobstructed: np.ndarray) -> np.ndarray:
    """Undirected edges (E,2), i < j, sorted: an edge where *either* direction is unobstructed.

    The published files are symmetric (both rules give R2R's 21,468 edges over 90 scans); in a
    hand-edited file a one-sided flag is more likely an omission than a wall.
    """
    navigable = unobstructed | unobstructed.T
    rows, cols = np.nonzero(np.triu(navigable, k=1))
    return np.stack([rows, cols], axis=1).astype(np.int64)


def _content_digest(viewpoints: Sequence[str], positions: np.ndarray, edges: np.ndarray) -> str:
    """SHA-256 over everything the tables depend on (ids, positions, edges, format version)."""
    digest = hashlib.sha256()
    digest.update(f"selfmon-world-v{CACHE_FORMAT_VERSION}\n".encode())
    digest.update("\n".join(viewpoints).encode())
    digest.update(b"\0positions\0")
    digest.update(np.ascontiguousarray(positions, dtype="<f8").tobytes())
    digest.update(b"\0edges\0")
    digest.update(np.ascontiguousarray(edges, dtype="<i8").tobytes())
    return digest.hexdigest()


def _solve_all_pairs(adjacency: scipy.sparse.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs distances (float64, inf unreachable) and next hops (int32, -1 unreachable).

    The graph is undirected, so the node before ``i`` on a shortest path ``j -> i`` is the node
    after ``i`` on one ``i -> j``: ``next_hop[i, j] = predecessors[j, i]``. Row ``j`` of
    ``predecessors`` is one shortest-path tree rooted at ``j``, so following next hops towards
    ``j`` always ends there with exactly ``distances[i, j]`` travelled (no inconsistent ties).
    """
    import scipy.sparse.csgraph

    count = adjacency.shape[0]
    distances, predecessors = scipy.sparse.csgraph.shortest_path(
        adjacency, method="D", directed=False, return_predecessors=True
    )
    next_hop = np.ascontiguousarray(predecessors.T, dtype=np.int32)
    next_hop[next_hop < 0] = UNREACHABLE  # csgraph marks "no predecessor" with -9999
    next_hop[np.diag_indices(count)] = np.arange(count, dtype=np.int32)
    return np.ascontiguousarray(distances, dtype=np.float64), next_hop


# Everything np.load / a damaged zip can raise for a bad file; anything else is a bug.
_CACHE_READ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)


def _read_cache(path: Path, digest: str, count: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Tables from ``path`` if it is a valid cache for this content, else ``None``."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as cached:
            stored_digest = str(cached["digest"])
            distances = cached["distances"]
            next_hop = cached["next_hop"]
    except _CACHE_READ_ERRORS as error:
        _log.warning("ignoring unreadable graph cache %s (%s); recomputing", path, error)
        return None
    shapes_match = distances.shape == next_hop.shape == (count, count)
    if stored_digest != digest or not shapes_match or distances.dtype != np.float64 or next_hop.dtype != np.int32:
        _log.warning("ignoring graph cache %s that does not match this graph; recomputing", path)
        return None
    return distances, next_hop


def _write_cache(path: Path, digest: str, distances: np.ndarray, next_hop: np.ndarray) -> None:
    """Write atomically (temp file + rename) so readers never see half a file; never raise."""
    try:
        with atomic_output(path, "wb", permissions=CACHE_FILE_MODE) as stream:  # caches may be shared
            np.savez(stream, digest=np.array(digest), distances=distances, next_hop=next_hop)
    except OSError as error:
        _log.warning("could not write graph cache %s (%s); continuing without it", path, error)


# --------------------------------------------------------------------------- Scan


class Scan:
    """Navigation graph of one building with dense shortest-path tables.

    Nodes are the *included* viewpoints in record order; index ``i`` of every array is
    ``viewpoints[i]``. ``distances[i, j]`` is the geodesic length in metres (``inf`` when
    unreachable); ``next_hop[i, j]`` the neighbour of ``i`` on a shortest path to ``j`` (``i`` on
    the diagonal, -1 when unreachable). Neighbours are in CSR layout (``neighbor_indptr``,
    ``neighbor_indices``), increasing, for vectorised use.
    """

    def __init__(
        self,
        name: str,
        viewpoints: Sequence[str],
        positions: np.ndarray,
        heights: np.ndarray,
        edges: np.ndarray,
        distances: np.ndarray,
        next_hop: np.ndarray,
        excluded: frozenset[str] = frozenset(),
    ) -> None:
        """Assemble from precomputed parts; most callers want :meth:`from_records`."""
        self.name = name
        self.viewpoints: tuple[str, ...] = tuple(viewpoints)
        self.index: dict[str, int] = {viewpoint: i for i, viewpoint in enumerate(self.viewpoints)}
        count = len(self.viewpoints)
        self.positions = np.asarray(positions, dtype=np.float64).reshape(count, 3)
        self.heights = np.asarray(heights, dtype=np.float64).reshape(count)
        self.edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if distances.shape != (count, count) or next_hop.shape != (count, count):
            raise ValueError(f"scan {name}: tables must be {count}x{count}")
        self.edge_lengths = _edge_lengths(self.edges, self.positions)
        self.distances = distances
        self.next_hop = next_hop
        self.excluded = frozenset(excluded)
        self.neighbor_indptr, self.neighbor_indices = _neighbours(self.edges, count)

    # ---- construction

    @classmethod
    def from_records(
        cls, name: str, records: Sequence[ViewpointRecord], cache_dir: CacheDir = None, source: str | None = None
    ) -> Scan:
        """Build from connectivity records (all of one file, in file order).

        ``cache_dir=None`` (the default: building in memory never touches the disk) computes the
        tables; a directory, or :data:`DEFAULT_CACHE`, reuses ``<dir>/<scan>-<hash16>.npz`` when its
        content hash matches (bit-identical float64 tables) and writes it otherwise. ``source``
        names the file in error messages.
        """
        source = source or f"{name}_connectivity.json"
        image_ids, included, poses, heights, unobstructed = _records_to_arrays(records, source)
        kept = np.flatnonzero(included)
        viewpoints = [image_ids[i] for i in kept]
        positions = poses[np.ix_(kept, list(POSITION_POSE_ENTRIES))]
        edges = _edges_from_unobstructed(unobstructed[np.ix_(kept, kept)])
        excluded = frozenset(image_ids[i] for i in np.flatnonzero(~included))

        directory = _resolve_cache_dir(cache_dir)
        cache_file, digest, tables = None, "", None
        if directory is not None:
            digest = _content_digest(viewpoints, positions, edges)
            cache_file = directory / f"{name}-{digest[:CACHE_HASH_HEX_CHARS]}.npz"
            tables = _read_cache(cache_file, digest, len(viewpoints))
        if tables is None:
            tables = _solve_all_pairs(_adjacency(edges, positions))
            if cache_file is not None:
                _write_cache(cache_file, digest, *tables)
        distances, next_hop = tables
        return cls(name, viewpoints, positions, heights[kept], edges, distances, next_hop, excluded)

    # ---- lookups

    def __len__(self) -> int:
        return len(self.viewpoints)

    def __repr__(self) -> str:
        return f"Scan({self.name!r}, {len(self)} viewpoints, {len(self.edges)} edges)"

    def has(self, viewpoint: str) -> bool:
        """Whether ``viewpoint`` is a navigable (included) node of this scan."""
        return viewpoint in self.index

    def __contains__(self, viewpoint: object) -> bool:
        return viewpoint in self.index

    def idx(self, viewpoint: str) -> int:
        """Row/column of ``viewpoint`` in every table; KeyError naming scan and viewpoint."""
        try:
            return self.index[viewpoint]
        except KeyError:
            if viewpoint in self.excluded:
                problem = f"viewpoint {viewpoint!r} of scan {self.name!r} is excluded (not navigable)"
            else:
                problem = f"unknown viewpoint {viewpoint!r} in scan {self.name!r}"
            raise KeyError(problem) from None

    def position(self, viewpoint: str) -> np.ndarray:
        """Position (3,) of ``viewpoint`` in metres."""
        return self.positions[self.idx(viewpoint)]

    def neighbor_idx(self, i: int) -> np.ndarray:
        """Indices of the neighbours of node ``i``, increasing."""
        return self.neighbor_indices[self.neighbor_indptr[i] : self.neighbor_indptr[i + 1]]

    @cached_property
    def neighbor_index(self) -> tuple[np.ndarray, ...]:
        """Per-node neighbour index arrays (views into the CSR arrays)."""
        if not len(self):
            return ()
        return tuple(np.split(self.neighbor_indices, self.neighbor_indptr[1:-1]))

    def neighbors(self, viewpoint: str) -> tuple[str, ...]:
        """Navigable neighbours of ``viewpoint`` in record order (deterministic)."""
        return tuple(self.viewpoints[j] for j in self.neighbor_idx(self.idx(viewpoint)))

    def is_neighbor(self, a: str, b: str) -> bool:
        """Whether a single navigation step joins ``a`` and ``b``."""
        i, j = self.idx(a), self.idx(b)
        row = self.neighbor_idx(i)
        position = np.searchsorted(row, j)
        return bool(position < len(row) and row[position] == j)

    def distance(self, a: str, b: str) -> float:
        """Geodesic distance in metres (``inf`` if ``b`` is unreachable from ``a``)."""
        return float(self.distances[self.idx(a), self.idx(b)])

    def _reachable(self, a: str, goal: str) -> tuple[int, int]:
        """Indices of ``a`` and ``goal``; ValueError when ``goal`` is unreachable from ``a``."""
        i, j = self.idx(a), self.idx(goal)
        if self.next_hop[i, j] == UNREACHABLE:
            raise ValueError(f"scan {self.name!r}: {goal!r} is unreachable from {a!r}")
        return i, j

    def next_step(self, a: str, goal: str) -> str:
        """Neighbour of ``a`` on a shortest path to ``goal`` (``a`` itself when at the goal)."""
        i, j = self._reachable(a, goal)
        return self.viewpoints[int(self.next_hop[i, j])]

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoints of a shortest path from ``a`` to ``b``, both ends included."""
        current, goal = self._reachable(a, b)
        path = [current]
        # A simple path visits each node at most once; more steps means broken tables.
        while current != goal:
            if len(path) > len(self):
                raise RuntimeError(f"scan {self.name!r}: next_hop tables loop between {a!r} and {b!r}")
            current = int(self.next_hop[current, goal])
            path.append(current)
        return [self.viewpoints[i] for i in path]

    def path_length(self, path: Sequence[str]) -> float:
        """Sum of Euclidean lengths of consecutive steps (staying put is a zero-length step); ValueError off an edge."""
        indices = np.array([self.idx(viewpoint) for viewpoint in path], dtype=np.int64)
        if len(indices) < 2:
            return 0.0
        starts, ends = indices[:-1], indices[1:]
        # Membership is tested on edge keys, not weights, so a zero-length edge still counts.
        connected = (starts == ends) | np.isin(starts * len(self) + ends, self._edge_keys)
        if not connected.all():
            k = int(np.flatnonzero(~connected)[0])
            step = f"path step {k} from {path[k]!r} to {path[k + 1]!r}"
            raise ValueError(f"scan {self.name!r}: {step} is not a navigable edge")
        return float(np.linalg.norm(self.positions[ends] - self.positions[starts], axis=1).sum())

    @cached_property
    def _edge_keys(self) -> np.ndarray:
        """``i * N + j`` for every directed edge, for vectorised membership tests."""
        rows = np.repeat(np.arange(len(self), dtype=np.int64), np.diff(self.neighbor_indptr))
        return rows * len(self) + self.neighbor_indices

    @cached_property
    def adjacency(self) -> scipy.sparse.csr_matrix:
        """Symmetric CSR adjacency weighted by length (what the all-pairs tables are solved on)."""
        return _adjacency(self.edges, self.positions)

    @cached_property
    def graph(self) -> nx.Graph:
        """The same graph as networkx (node attr ``position``, edge attr ``weight``)."""
        import networkx as nx

        graph = nx.Graph(name=self.name)
        graph.add_nodes_from(
            (viewpoint, {"position": tuple(position)})
            for viewpoint, position in zip(self.viewpoints, self.positions.tolist(), strict=False)
        )
        graph.add_weighted_edges_from(
            (self.viewpoints[i], self.viewpoints[j], float(length))
            for (i, j), length in zip(self.edges.tolist(), self.edge_lengths.tolist(), strict=False)
        )
        return graph


def _edge_lengths(edges: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Euclidean length of each (i, j) edge: the simulator's edge weight."""
    return np.linalg.norm(positions[edges[:, 1]] - positions[edges[:, 0]], axis=1)


def _neighbours(edges: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR row pointers and sorted column indices (int32) of the symmetric adjacency: each
    viewpoint's neighbours in index order, as :func:`_adjacency`'s ``indptr`` and ``indices``
    for edges that are unique and not loops (what :meth:`Scan.from_records` builds; scipy
    would merge a repeated edge, this keeps it twice)."""
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.lexsort((cols, rows))
    indptr = np.zeros(count + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=count), out=indptr[1:])
    return indptr, cols[order].astype(np.int32)


def _adjacency(edges: np.ndarray, positions: np.ndarray) -> scipy.sparse.csr_matrix:
    """Symmetric CSR adjacency weighted by length, sorted rows.

    Built from COO, which keeps explicit zeros, so coincident viewpoints stay connected (csgraph
    reads a stored zero as a zero-length edge, an absent entry as no edge).
    """
    import scipy.sparse

    count = len(positions)
    lengths = _edge_lengths(edges, positions)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = scipy.sparse.csr_matrix((np.concatenate([lengths, lengths]), (rows, cols)), shape=(count, count))
    adjacency.sort_indices()
    return adjacency


# --------------------------------------------------------------------------- World


class World(Mapping[str, Scan]):
    """All scans of a dataset, by scan name."""

    def __init__(self, scans: Mapping[str, Scan]) -> None:
        self._scans: dict[str, Scan] = dict(scans)

    @classmethod
    def from_records(
        cls, records_by_scan: Mapping[str, Sequence[ViewpointRecord]], cache_dir: CacheDir = DEFAULT_CACHE
    ) -> World:
        """Build every scan of ``{scan: records}``."""
        return cls({name: Scan.from_records(name, records, cache_dir) for name, records in records_by_scan.items()})

    @classmethod
    def from_connectivity_dir(
        cls, directory: Path | str, scans: Sequence[str] | None = None, cache_dir: CacheDir = DEFAULT_CACHE
    ) -> World:
        """Load ``<directory>/<scan>_connectivity.json`` files (all, or only ``scans``)."""
        built: dict[str, Scan] = {}
        for name, records in formats.load_connectivity_dir(directory, scans).items():
            built[name] = Scan.from_records(name, records, cache_dir, str(formats.connectivity_path(directory, name)))
        return cls(built)

    def __getitem__(self, scan: str) -> Scan:
        try:
            return self._scans[scan]
        except KeyError:
            raise KeyError(f"unknown scan {scan!r} ({len(self._scans)} scans known)") from None

    def __contains__(self, scan: object) -> bool:
        return scan in self._scans

    def __iter__(self) -> Iterator[str]:
        return iter(self._scans)

    def __len__(self) -> int:
        return len(self._scans)

    def __repr__(self) -> str:
        return f"World({len(self)} scans, {self.viewpoint_count} viewpoints, {self.edge_count} edges)"

    @property
    def viewpoint_count(self) -> int:
        """Included viewpoints over all scans."""
        return sum(len(scan) for scan in self._scans.values())

    @property
    def edge_count(self) -> int:
        """Undirected navigable edges over all scans."""
        return sum(len(scan.edges) for scan in self._scans.values())

    def distance_fn(self, scan: str) -> Callable[[str, str], float]:
        """``distance(a, b)`` bound to one scan, for metrics that take a distance function."""
        return self[scan].distance
