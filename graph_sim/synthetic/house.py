"""Procedural multi-room, multi-floor houses: floor plans, furniture, viewpoints, graph.

Each floor is a strip of rooms on both sides of a hallway (the common layout of real
houses and offices); every room opens onto the hallway through a door, some rooms also
open into their neighbour, and the floors are joined by a staircase in a landing room
that sits at the same place on every floor. Viewpoints lie on a ~2 m grid inside each
room (as Matterport3D captures do), connected to their neighbours within the room, to the
viewpoint on the other side of each door, and up/down the stairs through a mid-flight
viewpoint. Everything is drawn from a ``numpy.random.Generator``, so a house is a pure
function of its seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from graph_sim.synthetic.concepts import CAMERA_HEIGHT, FLOOR_HEIGHT, OBJECT_HEIGHT, OBJECTS_BY_ROOM
from graph_sim.synthetic.difficulty import DEFAULT, Difficulty

VIEWPOINT_SPACING = 2.0  # metres between capture points, about R2R's average edge length
WALL_INSET = 0.7  # capture points keep this far from walls
HALLWAY_DEPTH = 2.0
ROOM_WIDTH = (3.2, 6.0)
ROOM_DEPTH = (3.6, 6.0)
DOOR_WIDTH = 1.0
STAIR_RUN = 2.4  # horizontal length of a flight of stairs, metres
SIDE_DOOR_P = 0.35  # chance of an extra door between two neighbouring rooms
FLOOR_COUNT_P = (0.3, 0.5, 0.2)  # houses with 1, 2 or 3 floors

# Room types by floor: the ground floor holds the living rooms, upper floors the private
# rooms. Weights make duplicates (two bedrooms, two bathrooms) common, as in real houses.
GROUND_ROOMS = {
    "kitchen": 3,
    "living room": 3,
    "dining room": 2,
    "bathroom": 2,
    "office": 1.5,
    "laundry room": 1,
    "closet": 1,
    "bedroom": 1,
}
UPPER_ROOMS = {"bedroom": 4, "bathroom": 2.5, "office": 1.5, "closet": 1.5, "living room": 0.7, "laundry room": 0.5}


@dataclass
class PlacedObject:
    name: str
    x: float
    y: float
    height: float  # metres above the floor
    size: float  # rough extent, metres


@dataclass
class Room:
    room_id: int
    room_type: str
    floor: int
    x0: float
    y0: float
    x1: float
    y1: float
    objects: list[PlacedObject] = field(default_factory=list)
    stairwell: tuple[float, float] | None = None  # landings only


@dataclass
class Door:
    room_a: int
    room_b: int
    x: float
    y: float
    vertical_wall: bool  # True: the wall runs along y (rooms side by side in x)
    see_through: bool


@dataclass
class Viewpoint:
    vid: str
    room_id: int
    floor: int
    x: float
    y: float
    z: float  # camera position in the world frame

    @property
    def position(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)


@dataclass
class House:
    scan: str
    rooms: list[Room]
    doors: list[Door]
    viewpoints: list[Viewpoint]
    edges: list[tuple[int, int]]  # indices into viewpoints
    floors: int


def random_id(rng: np.random.Generator, length: int, alphabet: str) -> str:
    return "".join(alphabet[i] for i in rng.integers(0, len(alphabet), size=length))


def _door_open(rng: np.random.Generator, knobs: Difficulty) -> bool:
    return bool(rng.random() < knobs.see_through_door_p)


def _partition(rng: np.random.Generator, start: float, stop: float, fixed: tuple[float, float] | None):
    """Split [start, stop] into room widths, keeping ``fixed`` (the landing) as one piece.

    Callers place ``fixed`` so that the spans beside it are empty or at least one room wide.
    """
    pieces: list[tuple[float, float]] = []
    spans = [(start, stop)] if fixed is None else [(start, fixed[0]), (fixed[1], stop)]
    for a, b in spans:
        length = b - a
        if length < 1e-6:
            continue
        count = max(1, int(length // (ROOM_WIDTH[0] * 1.3)))
        widths = rng.uniform(0.8, 1.2, size=count)
        edges = a + np.concatenate([[0.0], np.cumsum(widths / widths.sum() * length)])
        pieces.extend((float(x0), float(x1)) for x0, x1 in zip(edges, edges[1:], strict=False))
    if fixed is not None:
        pieces.append(fixed)
    return sorted(pieces)


def _pick_types(rng: np.random.Generator, weights: dict[str, float], count: int, repeat: float) -> list[str]:
    """Sample room types; each pick scales the same type's weight on this floor by ``repeat``."""
    names = list(weights)
    w = np.array([weights[n] for n in names], dtype=float)
    picked = []
    for _ in range(count):
        i = int(rng.choice(len(names), p=w / w.sum()))
        picked.append(names[i])
        w[i] *= repeat
    return picked


def _furnish(rng: np.random.Generator, room: Room) -> None:
    choices = OBJECTS_BY_ROOM[room.room_type]
    area = (room.x1 - room.x0) * (room.y1 - room.y0)
    count = int(np.clip(round(area / 7.0 + rng.integers(-1, 2)), 1, min(5, len(choices))))
    for name in rng.choice(choices, size=count, replace=False):
        _place(rng, room, str(name))


def _place(rng: np.random.Generator, room: Room, name: str) -> None:
    # Furniture stands mostly along the walls; some in the open.
    x = rng.uniform(room.x0 + 0.4, room.x1 - 0.4)
    y = rng.uniform(room.y0 + 0.4, room.y1 - 0.4)
    if rng.random() < 0.7:
        side = rng.integers(4)
        x = (room.x0 + 0.4, room.x1 - 0.4, x, x)[side]
        y = (y, y, room.y0 + 0.4, room.y1 - 0.4)[side]
    size = float(rng.uniform(0.5, 1.5))
    room.objects.append(PlacedObject(name, float(x), float(y), OBJECT_HEIGHT[name], size))


def _grid_points(lo: float, hi: float) -> np.ndarray:
    usable = max(hi - lo - 2 * WALL_INSET, 0.0)
    count = max(1, int(round(usable / VIEWPOINT_SPACING)) + 1)
    if count == 1:
        return np.array([(lo + hi) / 2])
    return np.linspace(lo + WALL_INSET, hi - WALL_INSET, count)


def _add_signature_objects(rng: np.random.Generator, rooms: Sequence[Room]) -> None:
    """Give each room of a repeated type an object no other room of its type has, when one is left.

    Rooms of one type then differ only by their furniture, which is what names them apart.
    """
    by_type: dict[str, list[Room]] = {}
    for room in rooms:
        by_type.setdefault(room.room_type, []).append(room)
    for same in by_type.values():
        if len(same) < 2:
            continue
        for room in same:
            others = {o.name for r in same if r is not room for o in r.objects}
            if any(o.name not in others for o in room.objects):
                continue
            own = {o.name for o in room.objects}
            free = [n for n in OBJECTS_BY_ROOM[room.room_type] if n not in others and n not in own]
            if free:
                _place(rng, room, str(free[int(rng.integers(len(free)))]))


def generate_house(rng: np.random.Generator, knobs: Difficulty = DEFAULT) -> House:
    """Draw one house: rooms, doors, furniture, viewpoints and the navigation graph."""
    scan = random_id(rng, 11, "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz")
    floors = int(rng.choice(len(FLOOR_COUNT_P), p=FLOOR_COUNT_P)) + 1
    width = rng.uniform(13.0, 21.0)
    depth_south, depth_north = rng.uniform(*ROOM_DEPTH), rng.uniform(*ROOM_DEPTH)
    hall_y0, hall_y1 = depth_south, depth_south + HALLWAY_DEPTH
    landing_w = rng.uniform(3.4, 4.4)
    # The landing sits flush with an end of the house or leaves at least a room's width beside it.
    landing_x0 = float(
        rng.choice([0.0, width - landing_w, rng.uniform(ROOM_WIDTH[0], width - landing_w - ROOM_WIDTH[0])])
    )
    landing_span = (landing_x0, landing_x0 + landing_w) if floors > 1 else None

    rooms: list[Room] = []
    doors: list[Door] = []
    for floor in range(floors):
        hall = Room(len(rooms), "hallway", floor, 0.0, hall_y0, width, hall_y1)
        rooms.append(hall)
        rows = [
            (_partition(rng, 0.0, width, None), 0.0, hall_y0, hall_y0),  # south row, door on its north wall
            (_partition(rng, 0.0, width, landing_span), hall_y1, hall_y1 + depth_north, hall_y1),
        ]
        weights = GROUND_ROOMS if floor == 0 else UPPER_ROOMS
        for pieces, y0, y1, door_y in rows:
            types = _pick_types(rng, weights, len(pieces), knobs.repeat_room_type)
            row_rooms: list[Room] = []
            for (x0, x1), room_type in zip(pieces, types, strict=False):
                is_landing = landing_span is not None and (x0, x1) == landing_span and y0 == hall_y1
                room = Room(len(rooms), "landing" if is_landing else room_type, floor, x0, y0, x1, y1)
                if is_landing:
                    room.stairwell = ((x0 + x1) / 2, y1 - 1.0)
                rooms.append(room)
                row_rooms.append(room)
                door_x = rng.uniform(x0 + 0.8, x1 - 0.8) if x1 - x0 > 1.6 else (x0 + x1) / 2
                see_through = _door_open(rng, knobs) or is_landing
                doors.append(Door(hall.room_id, room.room_id, float(door_x), door_y, False, see_through))
            for left, right in zip(row_rooms, row_rooms[1:], strict=False):
                if "landing" not in (left.room_type, right.room_type) and rng.random() < SIDE_DOOR_P:
                    side_y = float(rng.uniform(y0 + 0.8, y1 - 0.8))
                    doors.append(Door(left.room_id, right.room_id, left.x1, side_y, True, _door_open(rng, knobs)))
    for room in rooms:
        _furnish(rng, room)
    if knobs.signature_objects:
        _add_signature_objects(rng, rooms)

    viewpoints: list[Viewpoint] = []
    hex_digits = "0123456789abcdef"
    grid: dict[int, dict[tuple[int, int], int]] = {}  # room -> (column, row) -> viewpoint
    for room in rooms:
        xs = _grid_points(room.x0, room.x1)
        ys = _grid_points(room.y0, room.y1)
        z = room.floor * FLOOR_HEIGHT + CAMERA_HEIGHT
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                jx, jy = rng.uniform(-0.25, 0.25, size=2)
                grid.setdefault(room.room_id, {})[(i, j)] = len(viewpoints)
                px = float(np.clip(x + jx, room.x0 + 0.3, room.x1 - 0.3))
                py = float(np.clip(y + jy, room.y0 + 0.3, room.y1 - 0.3))
                viewpoints.append(Viewpoint(random_id(rng, 32, hex_digits), room.room_id, room.floor, px, py, z))
    xy = np.array([[v.x, v.y] for v in viewpoints])

    def nearest(room_id: int, x: float, y: float) -> int:
        """The grid viewpoint of a room nearest to (x, y)."""
        idx = np.array(list(grid[room_id].values()))
        return int(idx[np.argmin(np.linalg.norm(xy[idx] - [x, y], axis=-1))])

    edges: set[tuple[int, int]] = set()
    # Inside a room, each capture point sees its grid neighbours, diagonals included.
    for cells in grid.values():
        for (i, j), a in cells.items():
            for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
                b = cells.get((i + di, j + dj))
                if b is not None:
                    edges.add((min(a, b), max(a, b)))
    for door in doors:
        ends = [nearest(door.room_a, door.x, door.y), nearest(door.room_b, door.x, door.y)]
        edges.add((min(ends), max(ends)))
    # A straight flight runs along +x through the stairwell: it starts near the west side of
    # the lower landing and arrives near the east side of the upper one, via a mid-flight
    # viewpoint halfway up.
    landings = [r for r in rooms if r.room_type == "landing"]
    for lower, upper in zip(landings, landings[1:], strict=False):
        sx, sy = lower.stairwell
        mid_z = lower.floor * FLOOR_HEIGHT + CAMERA_HEIGHT + FLOOR_HEIGHT / 2
        mid_index = len(viewpoints)
        viewpoints.append(Viewpoint(random_id(rng, 32, hex_digits), lower.room_id, lower.floor, sx, sy, mid_z))
        edges.add((nearest(lower.room_id, sx - STAIR_RUN / 2, sy), mid_index))
        edges.add((nearest(upper.room_id, sx + STAIR_RUN / 2, sy), mid_index))
    return House(scan, rooms, doors, viewpoints, sorted(edges), floors)
