"""How the synthetic annotators word a path: synonyms, phrase templates, and how often they say each detail.

:mod:`graph_sim.synthetic.language` words instructions from these tables; the rich and
landmark-only ones are the hard world's (:mod:`graph_sim.synthetic.difficulty`).
"""

from __future__ import annotations

from typing import NamedTuple

from graph_sim.synthetic.concepts import ALL_OBJECTS

# Structure elements that make no sensible landmark ("stop next to the wall").
UNNAMEABLE_LANDMARKS: frozenset[str] = frozenset({"wall", "open floor"})

# --- Vocabulary --------------------------------------------------------------------------

ROOM_SYNONYMS: dict[str, tuple[str, ...]] = {
    "bedroom": ("bedroom", "bed room"),
    "kitchen": ("kitchen",),
    "bathroom": ("bathroom", "restroom", "washroom"),
    "hallway": ("hallway", "hall", "corridor"),
    "living room": ("living room", "lounge", "family room"),
    "dining room": ("dining room", "dining area"),
    "office": ("office", "study"),
    "laundry room": ("laundry room", "laundry", "utility room"),
    "closet": ("closet", "walk-in closet"),
    "landing": ("landing", "stair landing"),
}

# Every furniture object is called by its own name, and some by synonyms too.
OBJECT_SYNONYMS: dict[str, tuple[str, ...]] = {
    **{name: (name,) for name in ALL_OBJECTS},
    "armchair": ("armchair", "arm chair"),
    "bathtub": ("bathtub", "tub", "bath"),
    "bookshelf": ("bookshelf", "bookcase"),
    "cabinet": ("cabinet", "cupboard"),
    "coat rack": ("coat rack", "coat stand"),
    "counter": ("counter", "countertop"),
    "dresser": ("dresser", "chest of drawers"),
    "fridge": ("fridge", "refrigerator"),
    "painting": ("painting", "picture"),
    "plant": ("plant", "potted plant"),
    "railing": ("railing", "banister"),
    "rug": ("rug", "carpet"),
    "shelf": ("shelf", "shelves"),
    "sofa": ("sofa", "couch"),
    "stove": ("stove", "cooker"),
    "television": ("television", "tv"),
    "washing machine": ("washing machine", "washer"),
    "door": ("door", "doorway"),
    "stairs up": ("stairs", "staircase"),
    "stairs down": ("stairs", "staircase"),
}

WALK_VERBS: tuple[str, ...] = ("walk", "go", "head", "move", "proceed")
TURN_SIDE_TEMPLATES: tuple[str, ...] = (
    "turn {side}",
    "make a {side}",
    "go {side}",
    "hang a {side}",
    "take a {side}",
    "turn to your {side}",
)
SLIGHT_TURN_TEMPLATES: tuple[str, ...] = (
    "turn slightly {side}",
    "make a slight {side}",
    "bear {side}",
    "veer {side}",
    "go slightly {side}",
)
TURN_AROUND_TEMPLATES: tuple[str, ...] = ("turn around", "turn all the way around", "make a u-turn")
STRAIGHT_WORDS: tuple[str, ...] = ("straight", "straight ahead", "forward")
STAIRS_NOUNS: tuple[str, ...] = ("stairs", "staircase", "steps")
REPEAT_STRAIGHT: tuple[str, ...] = ("then {v} straight again", "then keep going straight", "and continue straight")
STOP_VERBS: tuple[str, ...] = ("stop", "wait")
STOP_AT_OBJECT: tuple[str, ...] = (
    "{stop} next to {obj}",
    "{stop} by {obj}",
    "{stop} in front of {obj}",
    "{stop} near {obj}",
    "{stop} beside {obj}",
    "stop when you reach {obj}",
    "stop once you get to {obj}",
    "stand next to {obj}",
)
STOP_AT_IT: tuple[str, ...] = ("{stop} next to it", "{stop} there", "{stop} in front of it")
STOP_IN_ROOM: tuple[str, ...] = ("{stop} in {room}", "{stop} once you are in {room}", "{stop} inside {room}")
STOP_AFTER_DOOR: tuple[str, ...] = (
    "{stop} just inside the door of {room}",
    "{stop} in the doorway of {room}",
    "{stop} just inside {room}",
)
STAIRS_END = {1: "top", -1: "bottom"}
SENTENCE_FILLERS: tuple[str, ...] = ("then", "next,", "after that,")
AFTER_ENTRY_FILLERS: tuple[str, ...] = ("once inside,", "once you're there,", "once there,")
CLAUSE_JOINERS: tuple[str, ...] = (" and ", ", then ", " and then ", ", and ", ", ")
FLOOR_COUNT_WORDS: dict[int, str] = {2: "two floors", 3: "three floors"}  # one floor is "the next floor"

# Probability of each optional detail, indexed by detail level: terse, normal, detailed,
# and exhaustive (every fact said, each straight move narrated), which is only used when
# the detailed wording of a featureless path is still too short.
EXHAUSTIVE = 3
P_LANDMARK = (0.25, 0.5, 0.8, 1.0)
MAX_PASSED_LANDMARKS = 2
P_SLIGHT_TURN = (0.1, 0.4, 0.8, 1.0)
P_ROOM_NAME = (0.3, 0.6, 0.85, 1.0)
P_ROOM_OBJECT = (0.0, 0.1, 0.25, 0.5)
P_FLOOR_DETAIL = (0.1, 0.4, 0.7, 1.0)
P_REPEAT_MOVES = (0.0, 0.1, 0.25, 1.0)
P_SENTENCE_FILLER = (0.05, 0.2, 0.35, 0.5)
P_START_ROOM = (0.0, 0.1, 0.3, 1.0)
P_SKIP_PLAIN_WALK = (0.6, 0.3, 0.05, 0.0)
P_BARE_TURN = (0.7, 0.4, 0.15, 0.0)
P_PASS_THROUGH = (0.6, 0.3, 0.1, 0.0)
P_MERGE_WALK_ENTER = (0.6, 0.35, 0.15, 0.0)
P_SOURCE_AS_ROOM = (0.5, 0.3, 0.1, 0.0)  # "exit the room" for the unnamed start room
MAX_CLAUSES_PER_SENTENCE = (3, 3, 2, 2)
P_SWITCH_SYNONYM = 0.1  # chance of calling an already named thing by another word
P_MISSING_FINAL_PERIOD = 0.08  # annotators often end without punctuation

# --- The hard world's wording (graph_sim.synthetic.difficulty) ---------------------------

# Added to the phrasings above when Difficulty.rich_paraphrase is set.
RICH_WALK_VERBS: tuple[str, ...] = ("make your way", "continue", "keep walking")
RICH_TURN_SIDE_TEMPLATES: tuple[str, ...] = ("swing {side}", "turn to the {side}", "head {side}", "make a {side} turn")
RICH_SLIGHT_TURN_TEMPLATES: tuple[str, ...] = ("angle {side}", "drift slightly {side}")
RICH_STRAIGHT_WORDS: tuple[str, ...] = ("straight on", "ahead")
RICH_STOP_AT_OBJECT: tuple[str, ...] = (
    "{stop} just by {obj}",
    "come to a stop at {obj}",
    "stop when {obj} is beside you",
    "your goal is {obj}",
    "finish next to {obj}",
    "{stop} close to {obj}",
)
RICH_SENTENCE_FILLERS: tuple[str, ...] = ("now", "from there,", "after this,")
# A walk said by its landmark alone (Difficulty.p_landmark_only): no turn, no direction.
LANDMARK_ONLY_WALK: tuple[str, ...] = (
    "head for {obj}",
    "make your way to {obj}",
    "walk over to {obj}",
    "go towards {obj}",
    "continue to {obj}",
    "walk up to {obj}",
    "go to {obj}",
    "approach {obj}",
)
# A room that shares its type, named by furniture no other room of its type has.
DISTINGUISHED_ROOM: tuple[str, ...] = (
    "{room} with {thing}",
    "{room} that has {thing}",
    "{room} with {thing} in it",
    "the room with {thing}",
)
NUMBER_WORDS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
STEP_COUNT_TEMPLATES: tuple[str, ...] = ("{n} {steps}", "for {n} {steps}", "about {n} {steps}")


class Phrasings(NamedTuple):
    """The word lists that the hard world's rich paraphrase (``Difficulty.rich_paraphrase``) adds to."""

    walk_verbs: tuple[str, ...]
    turn_side: tuple[str, ...]
    slight_turn: tuple[str, ...]
    straight_words: tuple[str, ...]
    stop_at_object: tuple[str, ...]
    sentence_fillers: tuple[str, ...]


PLAIN_PHRASINGS = Phrasings(
    WALK_VERBS, TURN_SIDE_TEMPLATES, SLIGHT_TURN_TEMPLATES, STRAIGHT_WORDS, STOP_AT_OBJECT, SENTENCE_FILLERS
)
RICH_PHRASINGS = Phrasings(
    WALK_VERBS + RICH_WALK_VERBS,
    TURN_SIDE_TEMPLATES + RICH_TURN_SIDE_TEMPLATES,
    SLIGHT_TURN_TEMPLATES + RICH_SLIGHT_TURN_TEMPLATES,
    STRAIGHT_WORDS + RICH_STRAIGHT_WORDS,
    STOP_AT_OBJECT + RICH_STOP_AT_OBJECT,
    SENTENCE_FILLERS + RICH_SENTENCE_FILLERS,
)
