"""What a synthetic house is made of: room types and the objects that furnish them.

Shared by the house generator (which places them), the renderer (which turns what is
visible into view features) and the instruction generator (which names them). Object
names are the canonical words; synonyms live with the language generator.
"""

from __future__ import annotations

# Objects each room type can hold (the generator samples a few per room). Some objects
# occur in several room types (table, chair, plant, lamp), so an object alone rarely
# identifies a room; a house often has two rooms of one type (two bedrooms), another
# source of ambiguity.
OBJECTS_BY_ROOM: dict[str, tuple[str, ...]] = {
    "bedroom": ("bed", "dresser", "wardrobe", "lamp", "mirror", "chair", "rug", "plant"),
    "kitchen": ("fridge", "stove", "sink", "counter", "table", "chair", "microwave", "plant"),
    "bathroom": ("toilet", "bathtub", "sink", "mirror", "towel rack", "shower"),
    "hallway": ("plant", "painting", "bench", "coat rack", "lamp", "rug"),
    "living room": ("sofa", "television", "armchair", "fireplace", "coffee table", "lamp", "plant", "painting", "rug"),
    "dining room": ("table", "chair", "cabinet", "painting", "chandelier", "plant"),
    "office": ("desk", "chair", "bookshelf", "computer", "lamp", "plant"),
    "laundry room": ("washing machine", "dryer", "sink", "shelf"),
    "closet": ("shelf", "coat rack", "mirror"),
    "landing": ("railing", "plant", "painting", "window"),  # the stair room of each floor
}
ROOM_TYPES: tuple[str, ...] = tuple(OBJECTS_BY_ROOM)  # this order fixes the renderer's concept indices

# Approximate object height above the floor (metres) of its visible centre, used to decide
# which of the three elevation rows of the panorama an object appears in.
OBJECT_HEIGHT: dict[str, float] = {
    "bed": 0.5,
    "dresser": 0.9,
    "wardrobe": 1.1,
    "lamp": 1.4,
    "mirror": 1.6,
    "chair": 0.5,
    "rug": 0.0,
    "plant": 0.6,
    "fridge": 1.0,
    "stove": 0.9,
    "sink": 0.9,
    "counter": 0.9,
    "table": 0.75,
    "microwave": 1.4,
    "toilet": 0.4,
    "bathtub": 0.5,
    "towel rack": 1.2,
    "shower": 1.5,
    "painting": 1.7,
    "bench": 0.45,
    "coat rack": 1.3,
    "sofa": 0.45,
    "television": 1.1,
    "armchair": 0.5,
    "fireplace": 0.7,
    "coffee table": 0.4,
    "cabinet": 1.0,
    "chandelier": 2.4,
    "desk": 0.75,
    "bookshelf": 1.2,
    "computer": 0.95,
    "washing machine": 0.45,
    "dryer": 0.45,
    "shelf": 1.4,
    "railing": 0.9,
    "window": 1.5,
}

# Things in a house that are not furniture but are seen and named in instructions.
STRUCTURE: tuple[str, ...] = ("door", "stairs up", "stairs down", "wall", "open floor")

ALL_OBJECTS: tuple[str, ...] = tuple(sorted({o for objs in OBJECTS_BY_ROOM.values() for o in objs}))

CAMERA_HEIGHT = 1.5  # metres above the floor, as in Matterport3D captures
FLOOR_HEIGHT = 3.0  # metres between floors
