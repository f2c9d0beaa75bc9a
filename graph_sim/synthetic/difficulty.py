"""How hard a synthetic world is: every knob the ``hard`` world turns, in one place.

``default`` reproduces the embedded benchmark exactly (the knobs below at their neutral
values draw nothing extra from the generators, so its files stay byte-identical); ``hard``
writes instructions the way people do — moves left out or run together, landmark-only
sentences without turn words, step counts off by one, an occasional left for right —
and builds houses whose views decide: rooms of one type told apart only by their
furniture, open doors that show what lies beyond, goals defined by a landmark. See the
README's "The embedded synthetic benchmark" for the calibration of both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Difficulty:
    """Knobs of the house, view, path and instruction generators (neutral = the default world)."""

    name: str = "default"
    stream: int = 0  # != 0: houses, paths and appearance come from their own random streams

    # Houses
    repeat_room_type: float = 0.3  # weight factor a room type keeps on its floor once picked (1: no penalty)
    see_through_door_p: float = 0.6  # chance that a door is open enough to see the room beyond
    signature_objects: bool = False  # each room of a repeated type gets furniture no other room of its type has

    # Views
    glimpse_beyond: bool = False  # an open door shows the whole room beyond, where the move through it leads
    near_object_gain: float = 0.0  # extra activation of what is within near_radius (it fills the view)
    near_radius: float = 1.5  # metres

    # Paths
    landmark_goals: bool = False  # goals are the viewpoint of their room nearest a nameable object

    # Instructions (probabilities per opportunity; tallied per split in dataset.json)
    p_landmark_only: float = 0.0  # a walk or room entry is said by its landmark only, with no turn word
    p_distinguish_room: float = 0.0  # a room sharing its type is named by its own furniture ("the bedroom with ...")
    p_skip_move: float = 0.0  # a non-final walk or room entry is left unsaid
    p_merge_moves: float = 0.0  # a walk is run into the walk or room entry before it, its turn unsaid
    p_step_count: float = 0.0  # a walk says how many steps it takes
    p_count_off: float = 0.0  # ... and that count is one off
    p_side_slip: float = 0.0  # a left / right turn is said as the other side
    rich_paraphrase: bool = False  # more verbs, turn, stop and filler phrasings

    def as_dict(self) -> dict:
        return asdict(self)


DEFAULT = Difficulty()

# People follow R2R's instructions with 86% success (Anderson et al., 2018); a side slip in
# 6% of turns said, a wrong count in a third of the counts given and a few moves unsaid
# keep the hard world's instructions about as reliable.
HARD = Difficulty(
    name="hard",
    stream=1,
    repeat_room_type=1.0,
    see_through_door_p=0.9,
    signature_objects=True,
    glimpse_beyond=True,
    near_object_gain=1.0,
    landmark_goals=True,
    p_landmark_only=0.7,
    p_distinguish_room=0.9,
    p_skip_move=0.1,
    p_merge_moves=0.3,
    p_step_count=0.25,
    p_count_off=0.35,
    p_side_slip=0.06,
    rich_paraphrase=True,
)

DIFFICULTIES: dict[str, Difficulty] = {d.name: d for d in (DEFAULT, HARD)}


def difficulty(name: str) -> Difficulty:
    """The preset called ``name``; an unknown name is an error that lists the choices."""
    try:
        return DIFFICULTIES[name]
    except KeyError:
        raise ValueError(f"unknown difficulty {name!r}; choose from {sorted(DIFFICULTIES)}") from None
