"""Where an agent's view features come from: four selectable sources.

Every source gives, for each viewpoint, a (36, D) float32 panorama in the world-frame view
order of :mod:`graph_sim.panorama` (the orientation code is added later, per candidate):
``tsv`` (a precomputed features file in the R2R layout, ResNet-152: D = 2048, the paper's
setting), ``synthetic`` (D = 128, the embedded world's ``features.tsv``), ``geometry`` (D = 18,
image-free, from the connectivity file: :data:`GEOMETRY_FIELDS`) and ``orientation`` (D = 0,
the vision-blind floor). The table and the geometry features, field by field, are in
README.md, "Real R2R, without images".
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graph_sim import formats
from graph_sim.features.tsv import FeatureStore, _PanoramaReader, write_features_tsv  # noqa: F401  (the tsv source)
from graph_sim.formats import FormatError, ViewpointRecord
from graph_sim.panorama import N_VIEWS, view_index
from graph_sim.world import elevation_between, heading_between

FEATURE_SOURCES = ("tsv", "synthetic", "geometry", "orientation")
COMPUTED_SOURCES = ("geometry", "orientation")  # derived from the connectivity graphs; no file

# (name, meaning) for each dimension of a geometry view feature, in order.
GEOMETRY_FIELDS: tuple[tuple[str, str], ...] = (
    ("has_visible", "1 if any viewpoint is visible in this view, else 0"),
    ("visible_count", "log(1 + number of viewpoints visible in this view)"),
    ("nearest_visible", "distance to the nearest visible viewpoint in this view / 10 m"),
    ("farthest_visible", "distance to the farthest visible viewpoint in this view / 10 m (openness)"),
    ("mean_visible", "mean distance of the visible viewpoints in this view / 10 m"),
    ("near_count", "log(1 + visible viewpoints in this view closer than 2 m)"),
    ("middle_count", "log(1 + visible viewpoints in this view 2-5 m away)"),
    ("far_count", "log(1 + visible viewpoints in this view farther than 5 m)"),
    ("mean_rise", "mean height change towards the visible viewpoints in this view / 3 m, clipped to [-1, 1]"),
    ("above_fraction", "fraction of this view's visible viewpoints more than 0.8 m higher (stairs up, upper floor)"),
    ("below_fraction", "fraction of this view's visible viewpoints more than 0.8 m lower (stairs down)"),
    ("navigable_count", "log(1 + navigable neighbours in this view)"),
    ("nearest_navigable", "distance to the nearest navigable neighbour in this view / 10 m"),
    (
        "navigable_rise",
        "height change towards that nearest navigable neighbour / 3 m, clipped to [-1, 1] (a stair step)",
    ),
    ("panorama_visible", "log(1 + viewpoints visible in the whole panorama) (room size, same in every view)"),
    ("panorama_navigable", "log(1 + navigable neighbours of the viewpoint) (same in every view)"),
    ("visible_fraction", "fraction of the building's viewpoints visible from here (same in every view)"),
    ("floor_level", "camera height above the building's lowest viewpoint / 3 m (which floor; same in every view)"),
)
GEOMETRY_DIM = len(GEOMETRY_FIELDS)
SOURCE_DIMS = {"synthetic": 128, "geometry": GEOMETRY_DIM, "orientation": 0}

DISTANCE_SCALE = 10.0  # metres
HEIGHT_SCALE = 3.0  # metres, about one storey
LEVEL_CHANGE = 0.8  # metres of camera height that count as "above" / "below"
NEAR, FAR = 2.0, 5.0  # distance band edges, metres

Panoramas = dict[tuple[str, str], np.ndarray]  # (scan, viewpoint) -> (36, D) float32


def geometry_panoramas(scan: str, records: list[ViewpointRecord], source: str | None = None) -> Panoramas:
    """Geometry features of every included viewpoint of one scan, vectorised over all pairs.

    Only included viewpoints are counted as visible or navigable (excluded ones are not
    part of the navigation graph); ``source`` names the file in errors.
    """
    source = source or f"{scan}{formats.CONNECTIVITY_SUFFIX}"
    count = len(records)
    for record in records:
        if len(record.visible) != count:
            problem = f"expected one flag per record ({count}), got {len(record.visible)}"
            raise FormatError(source, record.image_id, "visible", problem)
    included = np.array([r.included for r in records], dtype=bool)
    kept = np.flatnonzero(included)
    if kept.size == 0:
        return {}
    positions = np.array([r.position for r in records], dtype=np.float64)[kept]
    visible = np.array([r.visible for r in records], dtype=bool)[np.ix_(kept, kept)]
    unobstructed = np.array([r.unobstructed for r in records], dtype=bool)[np.ix_(kept, kept)]
    navigable = unobstructed | unobstructed.T  # the graph's edge rule (graph_sim.world)
    n = kept.size
    np.fill_diagonal(visible, False)
    np.fill_diagonal(navigable, False)
    seen = visible | navigable  # a navigable neighbour is in line of sight by definition

    i, j = np.nonzero(seen)
    delta = positions[j] - positions[i]
    distance = np.linalg.norm(delta, axis=1)
    rise = delta[:, 2]
    views = view_index(heading_between(positions[i], positions[j]), elevation_between(positions[i], positions[j]))
    cell = i * N_VIEWS + np.asarray(views).reshape(-1)
    cells = n * N_VIEWS

    def per_cell(weights: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
        keep = slice(None) if where is None else where
        w = None if weights is None else weights[keep]
        return np.bincount(cell[keep], weights=w, minlength=cells).astype(np.float64)

    n_visible = per_cell()
    safe = np.maximum(n_visible, 1.0)
    nearest = np.full(cells, np.inf)
    np.minimum.at(nearest, cell, distance)
    farthest = np.zeros(cells)
    np.maximum.at(farthest, cell, distance)

    is_nav = navigable[i, j]
    n_nav = per_cell(where=is_nav)
    # The nearest navigable neighbour of each view (zeros where none): sort candidates by
    # (cell, distance) and take the first of each cell.
    nav_cells, nav_distance, nav_dz = cell[is_nav], distance[is_nav], rise[is_nav]
    order = np.lexsort((nav_distance, nav_cells))
    first = order[np.unique(nav_cells[order], return_index=True)[1]]
    nav_nearest, nav_rise = np.zeros(cells), np.zeros(cells)
    nav_nearest[nav_cells[first]] = nav_distance[first]
    nav_rise[nav_cells[first]] = nav_dz[first]

    features = np.zeros((cells, GEOMETRY_DIM), dtype=np.float64)
    has = n_visible > 0
    features[:, 0] = has
    features[:, 1] = np.log1p(n_visible)
    features[:, 2] = np.where(has, nearest, 0.0) / DISTANCE_SCALE
    features[:, 3] = farthest / DISTANCE_SCALE
    features[:, 4] = per_cell(distance) / safe / DISTANCE_SCALE
    features[:, 5] = np.log1p(per_cell(where=distance < NEAR))
    features[:, 6] = np.log1p(per_cell(where=(distance >= NEAR) & (distance <= FAR)))
    features[:, 7] = np.log1p(per_cell(where=distance > FAR))
    features[:, 8] = np.clip(per_cell(rise) / safe / HEIGHT_SCALE, -1.0, 1.0)
    features[:, 9] = per_cell(where=rise > LEVEL_CHANGE) / safe
    features[:, 10] = per_cell(where=rise < -LEVEL_CHANGE) / safe
    features[:, 11] = np.log1p(n_nav)
    features[:, 12] = nav_nearest / DISTANCE_SCALE
    features[:, 13] = np.clip(nav_rise / HEIGHT_SCALE, -1.0, 1.0)
    features = features.reshape(n, N_VIEWS, GEOMETRY_DIM)
    panorama_visible = seen.sum(axis=1)
    features[:, :, 14] = np.log1p(panorama_visible)[:, None]
    features[:, :, 15] = np.log1p(navigable.sum(axis=1))[:, None]
    features[:, :, 16] = (panorama_visible / max(n - 1, 1))[:, None]
    features[:, :, 17] = ((positions[:, 2] - positions[:, 2].min()) / HEIGHT_SCALE)[:, None]
    ids = [records[k].image_id for k in kept]
    return {(scan, vp): features[row].astype(np.float32) for row, vp in enumerate(ids)}


def geometry_features(connectivity: Path, scans: Iterable[str]) -> Panoramas:
    """Geometry panoramas of every included viewpoint of ``scans`` in a connectivity directory."""
    out: Panoramas = {}
    for scan, records in formats.load_connectivity_dir(connectivity, sorted(set(scans))).items():
        out.update(geometry_panoramas(scan, records, str(formats.connectivity_path(connectivity, scan))))
    return out


def orientation_features(connectivity: Path, scans: Iterable[str]) -> Panoramas:
    """Empty (36, 0) panoramas: candidate features are the orientation code alone."""
    empty = np.zeros((N_VIEWS, 0), dtype=np.float32)
    empty.setflags(write=False)
    out: Panoramas = {}
    for scan, records in formats.load_connectivity_dir(connectivity, sorted(set(scans))).items():
        out.update({(scan, r.image_id): empty for r in records if r.included})
    return out


def tsv_features(path: Path, scans: Iterable[str]) -> Panoramas:
    """Every panorama of ``scans`` decoded from a features TSV once, into memory."""
    wanted = set(scans)
    with FeatureStore(path, cache_size=0) as store:
        return {key: store.get(*key) for key in store.keys() if key[0] in wanted}


class ComputedFeatures(_PanoramaReader):
    """Panoramas held in memory, read like a :class:`FeatureStore` (so every consumer takes either)."""

    def __init__(self, panoramas: Panoramas, label: str, dim: int) -> None:
        self._entries = panoramas
        self.path = label  # what errors name, as FeatureStore.path does
        self.dim = dim

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        try:
            return self._entries[(scan, viewpoint)]
        except KeyError:
            raise KeyError(f"no {self.path} for scan {scan!r}, viewpoint {viewpoint!r}") from None

    def check_lines(self, keys: Iterable[tuple[str, str]] | None = None, progress: bool = False) -> int:
        """:meth:`FeatureStore.check_lines` for computed panoramas, which cannot be corrupt.

        Returns how many panoramas (of ``keys``, else all) there are; a key without one raises
        the KeyError of :meth:`get`. ``progress`` is accepted for the shared signature only.
        """
        if keys is None:
            return len(self._entries)
        checked = dict.fromkeys((scan, viewpoint) for scan, viewpoint in keys)  # given order, once each
        for scan, viewpoint in checked:
            self.get(scan, viewpoint)
        return len(checked)


@dataclass(frozen=True)
class FeatureSpec:
    """A chosen source and, for ``tsv`` / ``synthetic``, the file it reads."""

    source: str
    path: Path | None = None

    def __post_init__(self) -> None:
        if self.source not in FEATURE_SOURCES:
            raise ValueError(f"unknown feature source {self.source!r}; choose one of {', '.join(FEATURE_SOURCES)}")
        if self.source not in COMPUTED_SOURCES and self.path is None:
            raise FileNotFoundError(f"feature source {self.source!r} needs a features TSV (--features FILE)")

    @property
    def label(self) -> str:
        """How errors and logs name the features: the file, or the source and its origin."""
        return str(self.path) if self.path is not None else f"{self.source} features"

    def check(self) -> None:
        if self.path is not None and not self.path.is_file():
            raise FileNotFoundError(f"features file not found: {self.path}")

    def load(self, connectivity: Path, scans: Iterable[str]) -> Panoramas:
        """Every panorama of ``scans``, in memory (an environment step is then a look-up)."""
        self.check()
        if self.source == "geometry":
            return geometry_features(connectivity, scans)
        if self.source == "orientation":
            return orientation_features(connectivity, scans)
        return tsv_features(self.path, scans)  # tsv, synthetic

    def open(self, connectivity: Path, scans: Iterable[str]) -> FeatureStore | ComputedFeatures:
        """A reader for ``scans``: a lazily decoding store for a file, computed panoramas otherwise.

        A file is not decoded up front because ResNet features of all 90 R2R scans take
        3 GB; computed sources are small (geometry: 26 MB for all of R2R).
        """
        self.check()
        if self.path is not None:
            return FeatureStore(self.path)
        return ComputedFeatures(self.load(connectivity, scans), self.label, SOURCE_DIMS[self.source])


def feature_spec(source: str | None, path: Path | None, default_tsv: Path | None = None) -> FeatureSpec:
    """Resolve a ``--feature-source`` / ``--features`` pair.

    No source: ``tsv`` if a file is named or found (``default_tsv``), else an error that
    says which sources need no file. A source that reads no file ignores ``default_tsv``
    but refuses an explicit ``--features``, which would otherwise be silently unused.
    """
    if source is None:
        tsv = path if path is not None else default_tsv
        if tsv is None:
            raise FileNotFoundError(
                "no features file given or found; name a TSV with --features, "
                "or choose --feature-source geometry or orientation (no images needed)"
            )
        return FeatureSpec("tsv", Path(tsv))
    if source in COMPUTED_SOURCES:
        if path is not None:
            raise ValueError(f"--features {path} is not read by --feature-source {source} (it needs no file)")
        return FeatureSpec(source)
    if source == "synthetic" and path is None:
        from graph_sim.dataset import FEATURES_FILE, default_dataset_dir

        path = default_dataset_dir() / FEATURES_FILE  # the embedded world, wherever it was generated
    tsv = path if path is not None else default_tsv
    return FeatureSpec(source, Path(tsv) if tsv is not None else None)
