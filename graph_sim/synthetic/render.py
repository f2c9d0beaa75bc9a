"""Render a viewpoint's 36 view features from what is visible in each direction.

There are no pixels: each view gets a vector of *concept activations* (the room's type,
walls and open floor, doors, furniture weighted by distance and apparent size, stairs, and
through an open door only, the room beyond: a closed door hides it until arrival), which a
fixed random projection maps to D dimensions like an image encoder would. Per-house
appearance variation, a per-house style offset and per-view noise keep the features from
being a lookup table, so an agent has to ground the instruction's words in them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_sim.panorama import N_VIEWS, VIEW_ELEVATIONS, VIEW_HEADINGS
from graph_sim.synthetic.concepts import ALL_OBJECTS, CAMERA_HEIGHT, FLOOR_HEIGHT, ROOM_TYPES, STRUCTURE
from graph_sim.synthetic.difficulty import DEFAULT, Difficulty
from graph_sim.synthetic.house import DOOR_WIDTH, Door, House, Room

CONCEPTS: tuple[str, ...] = ROOM_TYPES + ALL_OBJECTS + STRUCTURE
CONCEPT_INDEX = {c: i for i, c in enumerate(CONCEPTS)}
HALF_VIEW = np.pi / 12  # each view covers +-15 degrees around its centre
DOOR_HEIGHT = 2.0
ROOM_ROW_WEIGHT = np.array([1.0, 1.0, 0.5])  # room type is clearest looking level or down
THROUGH_DOOR_WEIGHT = 0.6  # what is seen through a doorway is smaller and partly hidden


@dataclass(frozen=True)
class Appearance:
    """The fixed 'visual encoder' of a dataset and how much houses and views vary."""

    projection: np.ndarray  # (concepts, D)
    house_variation: float = 0.35
    style_scale: float = 0.2
    view_noise: float = 0.25

    @classmethod
    def create(cls, rng: np.random.Generator, dim: int) -> Appearance:
        return cls(rng.standard_normal((len(CONCEPTS), dim)).astype(np.float64))

    @property
    def dim(self) -> int:
        return self.projection.shape[1]


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def _in_views(bearing, dist, z_low, z_high, half_width, cam_z) -> np.ndarray:
    """(36, n) mask: does an item at ``bearing``/``dist`` spanning [z_low, z_high] fall in each view?"""
    dist = np.maximum(dist, 0.3)
    horizontal = _angle_diff(VIEW_HEADINGS[:, None], bearing[None, :]) <= HALF_VIEW + half_width[None, :]
    lo = np.arctan2(z_low - cam_z, dist)
    hi = np.arctan2(z_high - cam_z, dist)
    elevation = VIEW_ELEVATIONS[:, None]
    return horizontal & (elevation + HALF_VIEW >= lo[None, :]) & (elevation - HALF_VIEW <= hi[None, :])


def _wall_distance(room: Room, x: float, y: float) -> np.ndarray:
    """Distance from (x, y) to the room's wall along each of the 12 view headings."""
    headings = VIEW_HEADINGS[:12]
    dx, dy = np.sin(headings), np.cos(headings)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 1e-9, (room.x1 - x) / dx, np.where(dx < -1e-9, (room.x0 - x) / dx, np.inf))
        ty = np.where(dy > 1e-9, (room.y1 - y) / dy, np.where(dy < -1e-9, (room.y0 - y) / dy, np.inf))
    return np.maximum(np.minimum(tx, ty), 0.05)


class _Item:
    """Things that can be seen, as parallel arrays (concept, x, y, z range, size, weight)."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, float, float, float, float, float, float]] = []

    def add(self, concept: str, x: float, y: float, z_low: float, z_high: float, size: float, weight: float) -> None:
        self.rows.append((CONCEPT_INDEX[concept], x, y, z_low, z_high, size, weight))

    def arrays(self):
        a = np.array(self.rows, dtype=np.float64).reshape(-1, 7)
        return a[:, 0].astype(int), a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], a[:, 6]


def _room_items(house: House, room: Room, weight: float) -> _Item:
    items = _Item()
    base = room.floor * FLOOR_HEIGHT
    for obj in room.objects:
        centre = base + obj.height
        items.add(obj.name, obj.x, obj.y, centre - obj.size / 2, centre + obj.size / 2, obj.size, weight)
    if room.stairwell is not None:
        sx, sy = room.stairwell
        if room.floor < house.floors - 1:
            items.add("stairs up", sx, sy, base, base + FLOOR_HEIGHT, 2.0, weight)
        if room.floor > 0:
            items.add("stairs down", sx, sy, base - FLOOR_HEIGHT, base, 2.0, weight)
    return items


def _add_glimpse(items: _Item, house: House, other: Room, door: Door, base: float) -> None:
    """The room beyond an open door, all of it, seen where the doorway leads: its viewpoint nearest the door.

    That is the direction of the move through the door, so the candidate view of that move
    shows which room (and which of several rooms of one type) lies beyond.
    """
    floor_z = other.floor * FLOOR_HEIGHT + CAMERA_HEIGHT
    inside = [v for v in house.viewpoints if v.room_id == other.room_id and abs(v.z - floor_z) < 1e-6]
    at = min(inside, key=lambda v: np.hypot(v.x - door.x, v.y - door.y))
    items.add(other.room_type, at.x, at.y, base, base + DOOR_HEIGHT, DOOR_WIDTH, THROUGH_DOOR_WEIGHT)
    for row in _room_items(house, other, THROUGH_DOOR_WEIGHT).rows:
        items.rows.append((row[0], at.x, at.y, row[3], row[4], DOOR_WIDTH, row[6]))


def concept_activations(house: House, vp_index: int, knobs: Difficulty = DEFAULT) -> np.ndarray:
    """(36, concepts) activations of one viewpoint's views; the noiseless 'scene'.

    ``knobs.glimpse_beyond`` shows the whole room beyond an open door in the direction of the
    move through it (so rooms of one type are told apart from outside); ``knobs.near_object_gain``
    makes what stands within ``near_radius`` stronger (so "stop by the X" is seen).
    """
    vp = house.viewpoints[vp_index]
    room = house.rooms[vp.room_id]
    # Stair landings: the landing one floor up shares the stairwell, so a viewpoint on the
    # stairs sees both floors' landings; keep it simple and render it as the lower landing.
    act = np.zeros((N_VIEWS, len(CONCEPTS)))
    act[:, CONCEPT_INDEX[room.room_type]] += np.repeat(ROOM_ROW_WEIGHT, 12)
    wall = np.tile(_wall_distance(room, vp.x, vp.y), 3)
    near = np.exp(-wall / 2.5)
    act[:, CONCEPT_INDEX["wall"]] += near * np.repeat([1.0, 1.0, 0.3], 12)
    act[:, CONCEPT_INDEX["open floor"]] += (1 - near) * np.repeat([1.0, 0.5, 0.0], 12)

    items = _room_items(house, room, 1.0)
    base = room.floor * FLOOR_HEIGHT
    for door in house.doors:
        if room.room_id not in (door.room_a, door.room_b):
            continue
        items.add("door", door.x, door.y, base, base + DOOR_HEIGHT, DOOR_WIDTH, 1.0)
        if not door.see_through:
            continue
        other = house.rooms[door.room_b if door.room_a == room.room_id else door.room_a]
        if knobs.glimpse_beyond:
            _add_glimpse(items, house, other, door, base)
            continue
        aperture = np.arctan2(DOOR_WIDTH / 2, max(np.hypot(door.x - vp.x, door.y - vp.y), 0.3))
        door_bearing = np.arctan2(door.x - vp.x, door.y - vp.y)
        # The room beyond shows as its type in the doorway, plus what furniture lines up with it.
        items.add(other.room_type, door.x, door.y, base, base + DOOR_HEIGHT, DOOR_WIDTH, THROUGH_DOOR_WEIGHT)
        beyond = _room_items(house, other, THROUGH_DOOR_WEIGHT)
        for row in beyond.rows:
            bearing = np.arctan2(row[1] - vp.x, row[2] - vp.y)
            if _angle_diff(bearing, door_bearing) <= aperture:
                items.rows.append(row)
    if items.rows:
        concept, x, y, z_low, z_high, size, weight = items.arrays()
        dist = np.hypot(x - vp.x, y - vp.y)
        bearing = np.arctan2(x - vp.x, y - vp.y)
        half_width = np.arctan2(size / 2, np.maximum(dist, 0.3))
        seen = _in_views(bearing, dist, z_low, z_high, half_width, vp.z)
        strength = weight * np.exp(-dist / 4.0)
        if knobs.near_object_gain:
            strength = strength * (1.0 + knobs.near_object_gain * np.clip(1.0 - dist / knobs.near_radius, 0.0, 1.0))
        np.add.at(act.T, concept, (seen * strength[None, :]).T)
    return act


def render_house(
    house: House, appearance: Appearance, rng: np.random.Generator, knobs: Difficulty = DEFAULT
) -> dict[str, np.ndarray]:
    """Features (36, D) float32 for every viewpoint of a house."""
    dim = appearance.dim
    projection = appearance.projection + appearance.house_variation * rng.standard_normal(appearance.projection.shape)
    style = appearance.style_scale * rng.standard_normal(dim)
    out = {}
    for i, vp in enumerate(house.viewpoints):
        scene = concept_activations(house, i, knobs)
        noise = appearance.view_noise * rng.standard_normal((N_VIEWS, dim))
        out[vp.vid] = (scene @ projection + style + noise).astype(np.float32)
    return out
