"""Readers and writers for the standard VLN data formats.

Four formats, all as published with the Matterport3D simulator and the Room-to-Room (R2R)
benchmark, so that files produced here are read by the official tools and vice versa:

* ``<scan>_connectivity.json`` navigation graphs (:func:`load_connectivity`);
* R2R episode files such as ``R2R_train.json`` (:func:`load_episodes`);
* R2R leaderboard submissions (:func:`load_submission`);
* precomputed panoramic image features in the tab-separated layout of the R2R ResNet-152
  release, with the other feature sources (:mod:`graph_sim.features.tsv`).

Every reader validates what it loads and raises :class:`FormatError` naming the file, the
record and the field, because a malformed record found later (inside a training loop or an
evaluation) is far harder to trace back to its source. Every writer runs its data through the
reader's rules and writes the validated copy (plain types), so whatever is written loads again,
and writes atomically (a temporary file renamed into place), never leaving a truncated file.

Record numbering: JSON records are named by their 0-based position in the top-level list
(plus their id where one is known); TSV records by their 1-based line number.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

PathLike = str | os.PathLike[str]


class FormatError(ValueError):
    """A data file is malformed. The message names the file, the record and the field."""

    def __init__(self, file: str, record: str | int | None, field: str | None, problem: str):
        self.file, self.record, self.field, self.problem = str(file), record, field, problem
        where = self.file
        if record is not None:
            where += f", record {record}"
        if field is not None:
            where += f", field '{field}'"
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class ViewpointRecord:
    """One entry of a Matterport3D ``<scan>_connectivity.json`` file."""

    image_id: str
    pose: tuple[float, ...]  # 4x4 camera-to-world matrix, row-major, 16 numbers
    included: bool
    unobstructed: tuple[bool, ...]  # one flag per record of the same file
    visible: tuple[bool, ...]  # one flag per record of the same file
    height: float  # camera height above the floor, metres

    @property
    def position(self) -> tuple[float, float, float]:
        """Camera position in the world frame (pose entries 3, 7, 11)."""
        return (self.pose[3], self.pose[7], self.pose[11])


# ---------------------------------------------------------------------------------- Shared helpers

CONNECTIVITY_SUFFIX = "_connectivity.json"
SCANS_LIST_NAME = "scans.txt"
POSE_SIZE = 16
# A camera-to-world matrix is a rigid transform, so its last row is exactly (0, 0, 0, 1).
# Checking it catches poses written column-major, whose position would then be misread.
POSE_LAST_ROW = (0.0, 0.0, 0.0, 1.0)
POSE_LAST_ROW_TOLERANCE = 1e-6


@contextmanager
def atomic_output(
    path: PathLike, mode: str = "w", permissions: int | None = None, fsync: bool = False
) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` and rename it over ``path`` only on success (``fsync``: synced first).

    mkstemp creates 0600; the file gets ``permissions``, by default those of any new file (0666 less the umask).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        encoding = None if "b" in mode else "utf-8"
        newline = None if "b" in mode else ""
        with os.fdopen(descriptor, mode, encoding=encoding, newline=newline) as stream:
            yield stream
            if fsync:
                stream.flush()
                os.fsync(stream.fileno())
        if permissions is None:
            umask = os.umask(0)
            os.umask(umask)
            permissions = 0o666 & ~umask
        os.chmod(temporary, permissions)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_json(path: PathLike) -> Any:
    """Parse a JSON file; a syntax or encoding error is a :class:`FormatError` naming the position.

    ``NaN``/``Infinity`` literals (which Python writes) are left to the record validators to reject by field.
    """
    try:
        with open(path, encoding="utf-8") as stream:
            return json.load(stream)
    except json.JSONDecodeError as error:
        problem = f"invalid JSON at line {error.lineno}, column {error.colno} (character {error.pos}): {error.msg}"
        raise FormatError(path, None, None, problem) from error
    except UnicodeDecodeError as error:
        raise FormatError(path, None, None, f"not UTF-8 text at byte {error.start}: {error.reason}") from error


def write_json(path: PathLike, data: Any, indent: int | None = None) -> None:
    """Write standard JSON atomically: no NaN/Infinity, compact unless ``indent`` is given."""
    separators = (",", ":") if indent is None else (",", ": ")
    try:
        text = json.dumps(data, indent=indent, separators=separators, allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as error:
        raise FormatError(path, None, None, f"cannot be written as standard JSON: {error}") from error
    with atomic_output(path) as stream:
        stream.write(text)
        stream.write("\n")


def _record_label(index: int, id_name: str, id_value: Any) -> str | int:
    """Name a JSON record by position and, when it has a usable one, by its id."""
    if isinstance(id_value, (str, int)) and not isinstance(id_value, bool):
        return f"{index} ({id_name} {id_value!r})"
    return index


def _check_unique(
    key: Any, index: int, first_index_of: dict[Any, int], file: PathLike, label: str | int, field_name: str
) -> None:
    """Note that record ``index`` holds ``key``; a key seen before is a duplicate."""
    if key in first_index_of:
        raise FormatError(file, label, field_name, f"duplicate of record {first_index_of[key]}")
    first_index_of[key] = index


def _is_number(value: Any) -> bool:
    """A real number, numpy scalars included (writers take values out of arrays); bools are not numbers."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _is_flag(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _first_invalid(values: Sequence[Any], plain_types: set[type], is_valid: Any) -> int | None:
    """Position of the first entry failing ``is_valid``, or None.

    A C-level type scan settles the common case (all plain JSON types) for the long per-record flag lists.
    """
    if set(map(type, values)) <= plain_types:
        return None
    return next((i for i, value in enumerate(values) if not is_valid(value)), None)


def _require_list(data: Any, file: PathLike, what: str) -> list[Any]:
    if not isinstance(data, list):
        raise FormatError(file, None, None, f"expected a JSON list of {what}, got {type(data).__name__}")
    return data


def _require_object(value: Any, file: PathLike, record: str | int) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise FormatError(file, record, None, f"expected a JSON object, got {type(value).__name__}")
    return value


def _require_key(obj: Mapping[str, Any], key: str, file: PathLike, record: str | int) -> Any:
    if key not in obj:
        raise FormatError(file, record, key, "missing")
    return obj[key]


def _require_str(value: Any, file: PathLike, record: str | int, field_name: str) -> str:
    if not isinstance(value, str):
        raise FormatError(file, record, field_name, f"expected a string, got {type(value).__name__}")
    if not value.strip():
        raise FormatError(file, record, field_name, "empty string")
    return value


def _require_int(value: Any, file: PathLike, record: str | int, field_name: str) -> int:
    if not isinstance(value, numbers.Integral) or _is_flag(value):
        raise FormatError(file, record, field_name, f"expected an integer, got {value!r}")
    return int(value)


def _require_bool(value: Any, file: PathLike, record: str | int, field_name: str) -> bool:
    if not _is_flag(value):
        raise FormatError(file, record, field_name, f"expected true or false, got {value!r}")
    return bool(value)


def _require_finite(value: Any, file: PathLike, record: str | int, field_name: str) -> float:
    if not _is_number(value):
        raise FormatError(file, record, field_name, f"expected a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise FormatError(file, record, field_name, f"not finite: {value!r}")
    return number


def _require_nonempty_list(value: Any, file: PathLike, record: str | int, field_name: str) -> list[Any]:
    if not isinstance(value, list):
        raise FormatError(file, record, field_name, f"expected a list, got {type(value).__name__}")
    if not value:
        raise FormatError(file, record, field_name, "empty list, at least one entry required")
    return value


def _require_str_list(value: Any, file: PathLike, record: str | int, field_name: str) -> tuple[str, ...]:
    entries = _require_nonempty_list(value, file, record, field_name)
    for position, entry in enumerate(entries):
        if not isinstance(entry, str) or not entry.strip():
            raise FormatError(file, record, field_name, f"entry {position} is not a non-empty string: {entry!r}")
    return tuple(entries)


# ---------------------------------------------------------------------------------- Matterport3D connectivity graphs


def _flags(value: Any, expected_length: int, file: PathLike, record: str | int, field_name: str) -> tuple[bool, ...]:
    """Validate a per-record flag list; the type test runs in C via ``map`` (lists are long)."""
    if not isinstance(value, list):
        raise FormatError(file, record, field_name, f"expected a list of booleans, got {type(value).__name__}")
    if len(value) != expected_length:
        problem = f"has {len(value)} entries, expected one per record of the file ({expected_length})"
        raise FormatError(file, record, field_name, problem)
    position = _first_invalid(value, {bool}, _is_flag)
    if position is not None:
        raise FormatError(file, record, field_name, f"entry {position} is not true/false: {value[position]!r}")
    return tuple(map(bool, value))


def _pose(value: Any, file: PathLike, record: str | int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != POSE_SIZE:
        size = f"{len(value)} entries" if isinstance(value, list) else type(value).__name__
        raise FormatError(file, record, "pose", f"expected a list of {POSE_SIZE} numbers (4x4 row-major), got {size}")
    position = _first_invalid(value, {int, float}, _is_number)
    if position is not None:
        raise FormatError(file, record, "pose", f"entry {position} is not a number: {value[position]!r}")
    pose = tuple(map(float, value))
    if not all(map(math.isfinite, pose)):
        position = next(i for i, entry in enumerate(pose) if not math.isfinite(entry))
        raise FormatError(file, record, "pose", f"entry {position} is not finite: {value[position]!r}")
    if any(abs(a - b) > POSE_LAST_ROW_TOLERANCE for a, b in zip(pose[12:], POSE_LAST_ROW, strict=False)):
        problem = f"last row is {pose[12:]}, expected {POSE_LAST_ROW} (a row-major rigid transform)"
        raise FormatError(file, record, "pose", problem)
    return pose


def _connectivity_from_json(data: Any, file: PathLike) -> list[ViewpointRecord]:
    entries = _require_list(data, file, "viewpoint records")
    count = len(entries)
    records: list[ViewpointRecord] = []
    first_index_of: dict[str, int] = {}
    for index, raw in enumerate(entries):
        obj = _require_object(raw, file, index)
        image_id = _require_str(_require_key(obj, "image_id", file, index), file, index, "image_id")
        label = _record_label(index, "image_id", image_id)
        _check_unique(image_id, index, first_index_of, file, label, "image_id")
        records.append(
            ViewpointRecord(
                image_id=image_id,
                pose=_pose(_require_key(obj, "pose", file, label), file, label),
                included=_require_bool(_require_key(obj, "included", file, label), file, label, "included"),
                unobstructed=_flags(_require_key(obj, "unobstructed", file, label), count, file, label, "unobstructed"),
                visible=_flags(_require_key(obj, "visible", file, label), count, file, label, "visible"),
                height=_require_finite(_require_key(obj, "height", file, label), file, label, "height"),
            )
        )
    return records


def _connectivity_to_json(records: Sequence[ViewpointRecord]) -> list[dict[str, Any]]:
    """Key order and value types as in the files published with the Matterport3D simulator."""
    return [
        {
            "image_id": record.image_id,
            "pose": list(record.pose),
            "included": record.included,
            "visible": list(record.visible),
            "unobstructed": list(record.unobstructed),
            "height": record.height,
        }
        for record in records
    ]


def load_connectivity(path: PathLike) -> list[ViewpointRecord]:
    """Load and validate one ``<scan>_connectivity.json`` file, records in file order."""
    return _connectivity_from_json(read_json(path), path)


def write_connectivity(path: PathLike, records: Sequence[ViewpointRecord]) -> None:
    """Write records as compact standard JSON, the layout of the published files."""
    validated = _connectivity_from_json(_connectivity_to_json(records), path)
    write_json(path, _connectivity_to_json(validated))


def scan_name_from_path(path: PathLike) -> str:
    """``.../<scan>_connectivity.json`` -> ``<scan>``."""
    name = Path(path).name
    scan = name[: -len(CONNECTIVITY_SUFFIX)] if name.endswith(CONNECTIVITY_SUFFIX) else ""
    if not scan:
        raise FormatError(path, None, None, f"file name must be '<scan>{CONNECTIVITY_SUFFIX}'")
    return scan


def connectivity_path(directory: PathLike, scan: str) -> Path:
    """Where the connectivity file of ``scan`` lives inside ``directory``."""
    return Path(directory) / f"{scan}{CONNECTIVITY_SUFFIX}"


def read_scan_list(path: PathLike) -> list[str]:
    """Read a ``scans.txt`` list: one scan id per line, blank lines ignored."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as error:
        raise FormatError(path, None, None, f"not UTF-8 text at byte {error.start}: {error.reason}") from error
    scans: list[str] = []
    first_line_of: dict[str, int] = {}
    for line_number, line in enumerate(lines, start=1):
        scan = line.strip()
        if not scan:
            continue
        if any(character.isspace() for character in scan):
            raise FormatError(path, line_number, "scan", f"scan ids contain no whitespace: {scan!r}")
        if scan in first_line_of:
            raise FormatError(path, line_number, "scan", f"{scan!r} already listed on line {first_line_of[scan]}")
        first_line_of[scan] = line_number
        scans.append(scan)
    return scans


def load_connectivity_dir(directory: PathLike, scans: Iterable[str] | None = None) -> dict[str, list[ViewpointRecord]]:
    """Load the graphs of several scans from one directory, keyed by scan id.

    The scans are, in order of precedence: ``scans`` if given, the ids in the directory's
    ``scans.txt`` if it has one, else every ``*_connectivity.json`` file (sorted by name).
    """
    folder = Path(directory)
    if not folder.is_dir():
        raise FormatError(folder, None, None, "not a directory")
    if scans is not None:
        scan_ids, listed_in = list(scans), "the requested scans"
    elif (folder / SCANS_LIST_NAME).is_file():
        scan_ids, listed_in = read_scan_list(folder / SCANS_LIST_NAME), str(folder / SCANS_LIST_NAME)
    else:
        scan_ids = [scan_name_from_path(path) for path in sorted(folder.glob(f"*{CONNECTIVITY_SUFFIX}"))]
        listed_in = "the directory"
        if not scan_ids:
            raise FormatError(folder, None, None, f"no {SCANS_LIST_NAME} and no *{CONNECTIVITY_SUFFIX} files")
    graphs: dict[str, list[ViewpointRecord]] = {}
    for scan in scan_ids:
        path = connectivity_path(folder, scan)
        if not path.is_file():
            raise FormatError(path, None, None, f"missing: scan {scan!r} is listed in {listed_in}")
        graphs[scan] = load_connectivity(path)
    return graphs


# ---------------------------------------------------------------------------------- R2R episodes

EPISODE_KEYS = ("distance", "scan", "path_id", "path", "heading", "instructions")


@dataclass(frozen=True)
class Episode:
    """One R2R path with its human instructions (a record of e.g. ``R2R_train.json``)."""

    path_id: int
    scan: str
    path: tuple[str, ...]  # viewpoint ids, start first, goal last
    heading: float  # initial agent heading at path[0], radians
    distance: float  # length of the reference path on the graph, metres
    instructions: tuple[str, ...]
    # Keys beyond the standard ones (e.g. instr_encodings), written back unchanged.
    extras: dict[str, Any] = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class InstructionEpisode:
    """One instruction of an episode, the unit that R2R agents are run and scored on."""

    instr_id: str  # f"{path_id}_{k}", k = position of the instruction in its episode
    path_id: int
    scan: str
    path: tuple[str, ...]
    heading: float
    distance: float
    instruction: str


def _episode_from_json(raw: Any, file: PathLike, index: int) -> Episode:
    obj = _require_object(raw, file, index)
    path_id = _require_int(_require_key(obj, "path_id", file, index), file, index, "path_id")
    label = _record_label(index, "path_id", path_id)
    distance = _require_finite(_require_key(obj, "distance", file, label), file, label, "distance")
    if distance < 0:
        raise FormatError(file, label, "distance", f"negative: {distance!r}")
    return Episode(
        path_id=path_id,
        scan=_require_str(_require_key(obj, "scan", file, label), file, label, "scan"),
        path=_require_str_list(_require_key(obj, "path", file, label), file, label, "path"),
        heading=_require_finite(_require_key(obj, "heading", file, label), file, label, "heading"),
        distance=distance,
        instructions=_require_str_list(_require_key(obj, "instructions", file, label), file, label, "instructions"),
        extras={key: value for key, value in obj.items() if key not in EPISODE_KEYS},
    )


def _episode_to_json(episode: Episode) -> dict[str, Any]:
    """Key order of the published R2R files, extras after the standard keys."""
    return {
        "distance": episode.distance,
        "scan": episode.scan,
        "path_id": episode.path_id,
        "path": list(episode.path),
        "heading": episode.heading,
        "instructions": list(episode.instructions),
        **episode.extras,
    }


def _episodes_from_json(data: Any, file: PathLike) -> list[Episode]:
    episodes: list[Episode] = []
    first_index_of: dict[int, int] = {}
    for index, raw in enumerate(_require_list(data, file, "episodes")):
        episode = _episode_from_json(raw, file, index)
        label = _record_label(index, "path_id", episode.path_id)
        _check_unique(episode.path_id, index, first_index_of, file, label, "path_id")
        episodes.append(episode)
    return episodes


def load_episodes(path: PathLike) -> list[Episode]:
    """Load and validate one R2R episode file (path_ids unique within it)."""
    return _episodes_from_json(read_json(path), path)


def load_episodes_many(paths: Iterable[PathLike]) -> list[Episode]:
    """Load several split files into one list; a path_id in two files is an error."""
    episodes: list[Episode] = []
    origin_of: dict[int, tuple[PathLike, int]] = {}
    for path in paths:
        for index, episode in enumerate(load_episodes(path)):
            if episode.path_id in origin_of:
                first_file, first_index = origin_of[episode.path_id]
                label = _record_label(index, "path_id", episode.path_id)
                raise FormatError(path, label, "path_id", f"duplicate of {first_file}, record {first_index}")
            origin_of[episode.path_id] = (path, index)
            episodes.append(episode)
    return episodes


def write_episodes(path: PathLike, episodes: Sequence[Episode]) -> None:
    """Write episodes in the R2R layout (indented, as the published files are)."""
    validated = _episodes_from_json([_episode_to_json(episode) for episode in episodes], path)
    write_json(path, [_episode_to_json(episode) for episode in validated], indent=2)


def instruction_id(path_id: int, instruction_index: int) -> str:
    """The R2R instruction id convention."""
    return f"{path_id}_{instruction_index}"


def expand_instructions(episodes: Iterable[Episode]) -> list[InstructionEpisode]:
    """One :class:`InstructionEpisode` per instruction, in episode then instruction order."""
    return [
        InstructionEpisode(instruction_id(e.path_id, k), e.path_id, e.scan, e.path, e.heading, e.distance, instruction)
        for e in episodes
        for k, instruction in enumerate(e.instructions)
    ]


# ---------------------------------------------------------------------------------- R2R leaderboard submissions

TrajectoryStep = tuple[str, float, float]  # (viewpoint id, heading, elevation), radians
TRAJECTORY_STEP_SIZE = 3


def _trajectory_from_json(value: Any, file: PathLike, record: str | int) -> list[TrajectoryStep]:
    steps = _require_nonempty_list(value, file, record, "trajectory")
    trajectory: list[TrajectoryStep] = []
    for position, step in enumerate(steps):
        field_name = f"trajectory[{position}]"
        if not isinstance(step, (list, tuple)) or len(step) != TRAJECTORY_STEP_SIZE:
            raise FormatError(file, record, field_name, f"expected [viewpoint, heading, elevation], got {step!r}")
        viewpoint = _require_str(step[0], file, record, f"{field_name}[0] (viewpoint)")
        heading = _require_finite(step[1], file, record, f"{field_name}[1] (heading)")
        elevation = _require_finite(step[2], file, record, f"{field_name}[2] (elevation)")
        trajectory.append((viewpoint, heading, elevation))
    return trajectory


def _submission_from_json(data: Any, file: PathLike) -> dict[str, list[TrajectoryStep]]:
    trajectories: dict[str, list[TrajectoryStep]] = {}
    first_index_of: dict[str, int] = {}
    for index, raw in enumerate(_require_list(data, file, "trajectories")):
        obj = _require_object(raw, file, index)
        instr_id = _require_str(_require_key(obj, "instr_id", file, index), file, index, "instr_id")
        label = _record_label(index, "instr_id", instr_id)
        _check_unique(instr_id, index, first_index_of, file, label, "instr_id")
        trajectories[instr_id] = _trajectory_from_json(_require_key(obj, "trajectory", file, label), file, label)
    return trajectories


def _submission_to_json(trajectories: Mapping[str, Sequence[TrajectoryStep]]) -> list[dict[str, Any]]:
    return [
        {"instr_id": instr_id, "trajectory": [list(step) for step in steps]} for instr_id, steps in trajectories.items()
    ]


def load_submission(path: PathLike) -> dict[str, list[TrajectoryStep]]:
    """Load a leaderboard submission: instr_id -> [(viewpoint, heading, elevation), ...]."""
    return _submission_from_json(read_json(path), path)


def write_submission(path: PathLike, trajectories: Mapping[str, Sequence[Sequence[Any]]]) -> None:
    """Write trajectories in the leaderboard layout, in the mapping's order."""
    data = [
        {"instr_id": instr_id, "trajectory": list(steps) if isinstance(steps, (list, tuple)) else steps}
        for instr_id, steps in trajectories.items()
    ]
    validated = _submission_from_json(data, path)
    write_json(path, _submission_to_json(validated))
