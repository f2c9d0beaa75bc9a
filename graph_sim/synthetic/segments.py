"""The facts of a reference path an instruction may state, their validation, and the path's sub-actions.

:func:`segment_path` groups the moves the way an annotator describes them (walk through a
room, cross into another, take the stairs); :mod:`graph_sim.synthetic.language` words them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graph_sim.formats import FormatError
from graph_sim.synthetic.concepts import ALL_OBJECTS, ROOM_TYPES, STRUCTURE

# --- What counts as a turn, a climb ------------------------------------------------------

SLIGHT_TURN = math.radians(30.0)  # below this a move counts as "straight"
FULL_TURN = math.radians(60.0)  # from here a turn is always described, and splits a walk
TURN_AROUND = math.radians(135.0)  # from here the turn is "turn around"
STAIRS_MIN_CLIMB = 0.5  # metres of z change on one move that only stairs explain
TURN_TOLERANCE = 1e-6  # slack on the (-pi, pi] range check of turn angles

FACTS_NAME = "PathFacts"  # what FormatError names as the "file" of in-memory facts
_KNOWN_LANDMARKS = frozenset(ALL_OBJECTS) | frozenset(STRUCTURE)


# --- Input -------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepFacts:
    """What an annotator could know about one viewpoint of the reference path."""

    viewpoint: str
    room_id: int  # unique within a house; a change along the path is a room transition
    room_type: str  # one of ROOM_TYPES
    floor: int  # 0 = ground floor
    turn: float  # heading change at the previous viewpoint to face this one (rad, + = right)
    climb: float  # z change in metres on the move into this viewpoint (+ up)
    through_door: bool  # the move into this viewpoint passes through a door
    nearby_objects: tuple[str, ...]  # objects within ~2 m, nearest first
    room_objects: tuple[str, ...]  # distinct objects of this room
    distinctive_objects: tuple[str, ...] = ()  # objects no other room of this type in the house has (if one exists)


@dataclass(frozen=True)
class PathFacts:
    """The facts of a whole reference path, in path order."""

    steps: tuple[StepFacts, ...]
    first_turn: float  # heading change from the start heading to face steps[1] (rad, + right)


# --- Validation --------------------------------------------------------------------------


def validate_facts(facts: PathFacts) -> None:
    """Reject facts the generator could not describe truthfully, naming the bad field."""
    if not isinstance(facts, PathFacts):
        raise FormatError(FACTS_NAME, None, None, f"expected PathFacts, got {type(facts).__name__}")
    if len(facts.steps) < 2:
        raise FormatError(FACTS_NAME, None, "steps", f"a path needs at least 2 viewpoints, got {len(facts.steps)}")
    _check_turn(facts.first_turn, None, "first_turn")
    room_of_id: dict[int, tuple[str, int]] = {}
    for index, step in enumerate(facts.steps):
        if not isinstance(step, StepFacts):
            raise FormatError(FACTS_NAME, f"steps[{index}]", None, f"expected StepFacts, got {type(step).__name__}")
        record = f"steps[{index}] ({step.viewpoint})"
        if step.room_type not in ROOM_TYPES:
            raise FormatError(FACTS_NAME, record, "room_type", f"unknown room type {step.room_type!r}")
        _check_turn(step.turn, record, "turn")
        if not math.isfinite(step.climb):
            raise FormatError(FACTS_NAME, record, "climb", f"climb must be finite, got {step.climb!r}")
        for field_name in ("nearby_objects", "room_objects", "distinctive_objects"):
            unknown = [o for o in getattr(step, field_name) if o not in _KNOWN_LANDMARKS]
            if unknown:
                raise FormatError(FACTS_NAME, record, field_name, f"unknown object names {unknown}")
        seen = room_of_id.setdefault(step.room_id, (step.room_type, step.floor))
        if seen != (step.room_type, step.floor):
            was = f"room {step.room_id} is a {seen[0]} on floor {seen[1]} earlier in the path"
            raise FormatError(FACTS_NAME, record, "room_id", f"{was}, here a {step.room_type} on floor {step.floor}")


def _check_turn(value: float, record: str | None, field_name: str) -> None:
    if not (math.isfinite(value) and -math.pi - TURN_TOLERANCE < value <= math.pi + TURN_TOLERANCE):
        raise FormatError(FACTS_NAME, record, field_name, f"turn must be a finite angle in (-pi, pi], got {value!r}")


# --- Path compression into segments ------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """One sub-action: consecutive moves an annotator would describe together."""

    kind: str  # "walk" (inside one room), "enter" (into another room), "stairs"
    moves: tuple[int, ...]  # indices into PathFacts.steps of the viewpoints the moves arrive at
    turn: float  # the turn made before the first move of the segment
    inner_turns: tuple[float, ...] = ()  # turns before the other moves
    climb_sign: int = 0  # stairs only: +1 up, -1 down


def segment_path(facts: PathFacts) -> list[Segment]:
    """Group the moves into walk / enter / stairs sub-actions, splitting walks at big turns."""
    steps = facts.steps
    turns = np.array([facts.first_turn] + [step.turn for step in steps[2:]], dtype=float)  # [i] = before move i
    climbs = np.array([step.climb for step in steps[1:]], dtype=float)
    room_ids = np.array([step.room_id for step in steps], dtype=np.int64)
    on_stairs = np.abs(climbs) >= STAIRS_MIN_CLIMB
    climb_signs = np.sign(climbs).astype(int) * on_stairs
    changes_room = room_ids[1:] != room_ids[:-1]
    big_turn = np.abs(turns) >= FULL_TURN

    segments: list[Segment] = []
    move = 0
    n_moves = len(turns)
    while move < n_moves:
        end = move + 1
        if on_stairs[move]:
            while end < n_moves and climb_signs[end] == climb_signs[move] and not big_turn[end]:
                end += 1
            kind = "stairs"
        elif changes_room[move]:
            kind = "enter"
        else:
            while end < n_moves and not (on_stairs[end] or changes_room[end] or big_turn[end]):
                end += 1
            kind = "walk"
        moves = tuple(range(move + 1, end + 1))
        inner_turns = tuple(float(t) for t in turns[move + 1 : end])
        segments.append(Segment(kind, moves, float(turns[move]), inner_turns, int(climb_signs[move])))
        move = end
    return segments
