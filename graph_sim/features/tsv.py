"""Precomputed panoramic features in the R2R ResNet-152 TSV layout: a lazy reader and a writer.

One line per panorama: ``scanId, viewpointId, image_w, image_h, vfov, features`` with the
36 views x D float32 values base64-encoded (:class:`FeatureStore`, :func:`write_features_tsv`).
Errors name the file, the line (as the record) and the field, as every reader of
:mod:`graph_sim.formats` does.
"""

from __future__ import annotations

import base64
import binascii
import math
import mmap
import numbers
import os
import re
import sys
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np

from graph_sim.formats import FormatError, PathLike, _is_flag, _is_number, atomic_output

VIEWS_PER_PANORAMA = 36
FLOAT32_BYTES = 4
FEATURE_DTYPE = np.dtype("<f4")  # the release stores little-endian float32
TSV_FIELDS = ("scanId", "viewpointId", "image_w", "image_h", "vfov", "features")
FEATURES_COLUMN = len(TSV_FIELDS) - 1
BASE64_BLOCK = 4  # base64 encodes 3 bytes as 4 characters
BASE64_PAD = ord("=")
DEFAULT_FEATURE_CACHE_SIZE = 128  # panoramas; 128 x 36 x 2048 float32 is about 38 MB
_UNSIGNED_INTEGER = re.compile(rb"[0-9]+")
_TAB, _NEWLINE, _CARRIAGE_RETURN = b"\t", b"\n", b"\r"
MAX_VFOV_DEGREES = 180.0


@dataclass(frozen=True)
class _FeatureLine:
    """Where one panorama's features sit in the file (the features column only)."""

    line_number: int
    offset: int
    length: int


class _PanoramaReader:
    """The reading surface every feature source shares, over ``_entries`` keyed by (scan, viewpoint)."""

    _entries: Mapping[tuple[str, str], Any]

    def keys(self) -> Iterable[tuple[str, str]]:
        """All (scan, viewpoint) keys, in source (file) order."""
        return self._entries.keys()

    def __iter__(self) -> Iterator[tuple[str, str]]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: object) -> bool:
        return key in self._entries

    def close(self) -> None:
        """Release what the reader holds (nothing, unless a subclass says otherwise)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class FeatureStore(_PanoramaReader):
    """Lazy reader of a panoramic feature TSV: ``store.get(scan, viewpoint) -> (36, D)``.

    Opening memory-maps the file and indexes it once, decoding no features: it checks the
    header columns, non-empty ids, integer ``image_w``/``image_h``, a positive ``vfov``,
    duplicate keys and, from its length alone, that the features field is whole base64 of a
    multiple of 36 float32 values with the same D on every line. The field's content (base64
    characters, finite values, a tab making an extra column) is checked when the panorama is
    fetched, so a corrupt line fails only when used. Lines may end in ``\\n`` or ``\\r\\n``
    (Python's csv writer, used for the release, writes the latter).

    Returned arrays are read-only, because the most recently used ones are cached and shared.
    """

    def __init__(self, path: PathLike, cache_size: int = DEFAULT_FEATURE_CACHE_SIZE):
        if cache_size < 0:
            raise ValueError(f"cache_size must be >= 0, got {cache_size}")
        self.path = Path(path)
        self._cache_size = cache_size
        self._cache: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._entries: dict[tuple[str, str], _FeatureLine] = {}  # (scan, viewpoint) -> where its line is
        self._dim: int | None = None
        with open(self.path, "rb") as stream:
            if os.fstat(stream.fileno()).st_size == 0:
                raise FormatError(self.path, None, None, "empty file, no feature lines")
            self._map = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            self._build_index()
        except BaseException:
            self._map.close()
            raise

    # -- index ------------------------------------------------------------------------

    def _build_index(self) -> None:
        """One pass over the lines; Python work per line is a few ``find`` calls on its header."""
        data, size = self._map, len(self._map)
        start, line_number = 0, 0
        while start < size:
            line_number += 1
            newline = data.find(_NEWLINE, start)
            end = size if newline < 0 else newline
            next_start = end + 1
            if end > start and data[end - 1 : end] == _CARRIAGE_RETURN:
                end -= 1
            self._index_line(start, end, line_number)
            start = next_start
        if not self._entries:
            raise FormatError(self.path, None, None, "no feature lines")

    def _index_line(self, start: int, end: int, line_number: int) -> None:
        data = self._map
        tabs: list[int] = []
        position = start
        for _ in range(FEATURES_COLUMN):
            tab = data.find(_TAB, position, end)
            if tab < 0:
                columns, expected = len(tabs) + 1, f"{len(TSV_FIELDS)} ({', '.join(TSV_FIELDS)})"
                problem = f"missing: wrong number of columns, {columns} instead of {expected}"
                raise FormatError(self.path, line_number, TSV_FIELDS[columns], problem)
            tabs.append(tab)
            position = tab + 1
        bounds = [start, *(tab + 1 for tab in tabs)]
        header = [data[bounds[i] : tabs[i]] for i in range(FEATURES_COLUMN)]
        scan = self._text_field(header[0], line_number, "scanId")
        viewpoint = self._text_field(header[1], line_number, "viewpointId")
        label = f"{line_number} ({scan}/{viewpoint})"
        for raw, name in ((header[2], "image_w"), (header[3], "image_h")):
            if not _UNSIGNED_INTEGER.fullmatch(raw) or int(raw) == 0:
                raise FormatError(self.path, label, name, f"expected a positive integer, got {raw!r}")
        self._check_vfov(header[4], label)
        key = (scan, viewpoint)
        if key in self._entries:
            raise FormatError(self.path, label, "viewpointId", f"duplicate of line {self._entries[key].line_number}")
        offset = tabs[-1] + 1
        self._check_features_length(offset, end - offset, label)
        self._entries[key] = _FeatureLine(line_number, offset, end - offset)

    def _text_field(self, raw: bytes, line_number: int, name: str) -> str:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as error:
            raise FormatError(self.path, line_number, name, f"not UTF-8: {raw!r}") from error
        if not text.strip():
            raise FormatError(self.path, line_number, name, "empty")
        return text

    def _check_vfov(self, raw: bytes, label: str) -> None:
        try:
            vfov = float(raw)
        except ValueError as error:
            raise FormatError(self.path, label, "vfov", f"expected a number of degrees, got {raw!r}") from error
        if not (math.isfinite(vfov) and 0.0 < vfov < MAX_VFOV_DEGREES):
            raise FormatError(self.path, label, "vfov", f"expected degrees in (0, {MAX_VFOV_DEGREES:g}), got {raw!r}")

    def _raise_if_extra_columns(self, encoded: bytes, label: str) -> None:
        """A tab inside the last field means the line has more columns than the format."""
        if _TAB in encoded:
            problem = f"wrong number of columns, {len(TSV_FIELDS) + encoded.count(_TAB)} instead of {len(TSV_FIELDS)}"
            raise FormatError(self.path, label, "features", problem)

    def _check_features_length(self, offset: int, length: int, label: str) -> None:
        """Validate the decoded size from the field length and its '=' padding alone.

        Only on failure is the field itself read, to tell an extra column from bad base64.
        """
        problem = self._features_length_problem(offset, length)
        if problem is not None:
            self._raise_if_extra_columns(self._map[offset : offset + length], label)
            raise FormatError(self.path, label, "features", problem)

    def _features_length_problem(self, offset: int, length: int) -> str | None:
        if length == 0 or length % BASE64_BLOCK:
            return f"base64 text of {length} characters, expected a non-zero multiple of {BASE64_BLOCK}"
        tail = self._map[offset + length - 2 : offset + length]
        padding = tail.count(BASE64_PAD)
        byte_count = length // BASE64_BLOCK * 3 - padding
        panorama_bytes = VIEWS_PER_PANORAMA * FLOAT32_BYTES
        if byte_count % panorama_bytes:
            views = f"({VIEWS_PER_PANORAMA} float32 views)"
            return f"decodes to {byte_count} bytes, not a multiple of {panorama_bytes} {views}"
        dim = byte_count // panorama_bytes
        if self._dim is None:
            self._dim = dim
        elif dim != self._dim:
            first_line = next(iter(self._entries.values())).line_number
            return f"D = {dim} values per view, but line {first_line} has {self._dim}"
        return None

    # -- access -----------------------------------------------------------------------

    @property
    def dim(self) -> int:
        """Feature values per view (2048 for the ResNet-152 release)."""
        assert self._dim is not None  # the index holds at least one line
        return self._dim

    def _location(self, scan: str, viewpoint: str) -> _FeatureLine:
        location = self._entries.get((scan, viewpoint))
        if location is None:
            raise KeyError(f"no features for scan {scan!r}, viewpoint {viewpoint!r} in {self.path}")
        return location

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """Decode one panorama: (36, D) float32, row = view index 12 * elevation_level + heading_bin."""
        key = (scan, viewpoint)
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            return cached
        features = self._decode(key, self._location(scan, viewpoint))
        if self._cache_size:
            self._cache[key] = features
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return features

    def check_lines(self, keys: Iterable[tuple[str, str]] | None = None, progress: bool = False) -> int:
        """Decode every line (or the lines of ``keys``) as :meth:`get` would; return how many were checked.

        Finds a corrupt features field up front, not mid-episode, with the same :class:`FormatError`;
        a key without a line raises the KeyError of :meth:`get`. Lines are read in file order
        (sequential reads) and each decoded array dropped at once, leaving the cache as it was.
        ``progress`` shows a tqdm bar on stderr.
        """
        if keys is None:
            locations = list(self._entries.items())
        else:
            wanted = {(scan, viewpoint): self._location(scan, viewpoint) for scan, viewpoint in keys}
            locations = sorted(wanted.items(), key=lambda item: item[1].offset)
        from tqdm import tqdm  # only here: reading features needs no progress bar

        total, desc = sum(location.length for _, location in locations), f"checking {self.path.name}"
        with tqdm(total=total, desc=desc, unit="B", unit_scale=True, file=sys.stderr, disable=not progress) as bar:
            for key, location in locations:
                self._decode(key, location)
                bar.update(location.length)
        return len(locations)

    def _decode(self, key: tuple[str, str], location: _FeatureLine) -> np.ndarray:
        if self._map.closed:
            raise ValueError(f"{self.path}: feature store is closed")
        label = f"{location.line_number} ({key[0]}/{key[1]})"
        encoded = self._map[location.offset : location.offset + location.length]
        try:
            raw = base64.b64decode(encoded, validate=True)
        except binascii.Error as error:
            self._raise_if_extra_columns(encoded, label)
            raise FormatError(self.path, label, "features", f"invalid base64: {error}") from error
        stored = np.frombuffer(raw, dtype=FEATURE_DTYPE).reshape(VIEWS_PER_PANORAMA, self.dim)
        features = stored.astype(np.float32, copy=False)  # a no-op on little-endian machines
        finite = np.isfinite(features)
        if not finite.all():
            view, value = np.argwhere(~finite)[0]
            problem = f"non-finite value {features[view, value]} at view {view}, index {value}"
            raise FormatError(self.path, label, "features", problem)
        features.flags.writeable = False
        return features

    def close(self) -> None:
        """Release the memory map; later ``get`` calls of uncached keys fail."""
        self._cache.clear()
        self._map.close()


def _tsv_id(value: Any, file: PathLike, record: int, name: str) -> str:
    if not isinstance(value, str) or not value.strip() or any(c in value for c in "\t\r\n"):
        raise FormatError(file, record, name, f"expected a non-empty string without tabs or newlines, got {value!r}")
    return value


def write_features_tsv(
    path: PathLike,
    items: Iterable[tuple[str, str, np.ndarray]],
    image_w: int = 640,
    image_h: int = 480,
    vfov: float = 60,
) -> int:
    """Stream ``(scan, viewpoint, features (36, D))`` items to a feature TSV; returns the line count.

    One line is encoded and written at a time, so memory stays at one panorama whatever the
    number of items. Records in errors are 0-based item positions.
    """
    for value, name in ((image_w, "image_w"), (image_h, "image_h")):
        if not isinstance(value, numbers.Integral) or _is_flag(value) or value <= 0:
            raise FormatError(path, None, name, f"expected a positive integer, got {value!r}")
    if not _is_number(vfov) or not (math.isfinite(vfov) and 0 < vfov < MAX_VFOV_DEGREES):
        raise FormatError(path, None, "vfov", f"expected degrees in (0, {MAX_VFOV_DEGREES:g}), got {vfov!r}")
    camera = f"{int(image_w)}\t{int(image_h)}\t{float(vfov):g}\t"
    dim: int | None = None
    seen: set[tuple[str, str]] = set()
    count = 0
    with atomic_output(path, "wb") as stream:
        for index, item in enumerate(items):
            if not isinstance(item, Sequence) or len(item) != 3:
                raise FormatError(path, index, None, f"expected (scan, viewpoint, features), got {type(item).__name__}")
            scan, viewpoint, features = item
            key = (_tsv_id(scan, path, index, "scanId"), _tsv_id(viewpoint, path, index, "viewpointId"))
            if key in seen:
                raise FormatError(path, index, "viewpointId", f"duplicate key {key}")
            seen.add(key)
            try:
                with np.errstate(over="ignore"):  # an overflow to inf is reported just below
                    values = np.ascontiguousarray(features, dtype=FEATURE_DTYPE)
            except (TypeError, ValueError) as error:
                raise FormatError(path, index, "features", f"not convertible to float32: {error}") from error
            if values.ndim != 2 or values.shape[0] != VIEWS_PER_PANORAMA or values.shape[1] == 0:
                problem = f"expected shape ({VIEWS_PER_PANORAMA}, D), got {np.shape(features)}"
                raise FormatError(path, index, "features", problem)
            if dim is None:
                dim = values.shape[1]
            elif values.shape[1] != dim:
                raise FormatError(path, index, "features", f"D = {values.shape[1]}, but item 0 has {dim}")
            if not np.isfinite(values).all():
                raise FormatError(path, index, "features", "non-finite values (after conversion to float32)")
            stream.write(f"{key[0]}\t{key[1]}\t{camera}".encode())
            stream.write(base64.b64encode(values.tobytes()))
            stream.write(_NEWLINE)
            count += 1
    return count
