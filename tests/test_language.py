"""Tests for the R2R-style instruction generator of the synthetic benchmark."""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np
import pytest

from graph_sim.formats import FormatError
from graph_sim.synthetic.concepts import OBJECTS_BY_ROOM, ROOM_TYPES
from graph_sim.synthetic.difficulty import DEFAULT, HARD
from graph_sim.synthetic.language import MAX_WORDS, MIN_WORDS, generate_instructions
from graph_sim.synthetic.segments import FULL_TURN, SLIGHT_TURN, PathFacts, StepFacts, segment_path
from graph_sim.synthetic.wording import LANDMARK_ONLY_WALK, OBJECT_SYNONYMS, ROOM_SYNONYMS
from graph_sim.tokens import tokenize, word_count

SEEDS = range(25)
DEG = math.pi / 180.0
UP_PATTERN = re.compile(
    r"\bup the (stairs|staircase|steps)\b|\bupstairs\b|\bclimb\b|\b(stairs|staircase|steps) up\b"
    r"|\btop of the\b|\bupper floor\b"
)
DOWN_PATTERN = re.compile(
    r"\bdown the (stairs|staircase|steps)\b|\bdownstairs\b|\bdescend\b|\b(stairs|staircase|steps) down\b"
    r"|\bbottom of the\b|\blower floor\b|\bground floor\b"
)
STAIRS_PATTERN = re.compile(r"\b(stairs|staircase|steps|upstairs|downstairs)\b")


def step(
    index: int,
    room_id: int,
    room_type: str,
    *,
    floor: int = 0,
    turn_deg: float = 0.0,
    climb: float = 0.0,
    door: bool = False,
    nearby: tuple[str, ...] = (),
    room_objects: tuple[str, ...] | None = None,
) -> StepFacts:
    objects = room_objects if room_objects is not None else OBJECTS_BY_ROOM[room_type][:3]
    return StepFacts(f"vp{index}", room_id, room_type, floor, turn_deg * DEG, climb, door, nearby, objects)


def stairs_path() -> PathFacts:
    """Bedroom -> hallway -> landing, up the stairs, into the kitchen; turns left, right, left."""
    steps = (
        step(0, 1, "bedroom", nearby=("bed",)),
        step(1, 1, "bedroom", nearby=("dresser",)),
        step(2, 2, "hallway", turn_deg=90, door=True, nearby=("painting",)),
        step(3, 3, "landing", turn_deg=10),
        step(4, 4, "landing", floor=1, turn_deg=5, climb=3.0),
        step(
            5,
            5,
            "kitchen",
            floor=1,
            turn_deg=-100,
            door=True,
            nearby=("fridge", "table"),
            room_objects=("fridge", "table", "stove"),
        ),
    )
    return PathFacts(steps, first_turn=-90 * DEG)


def straight_path() -> PathFacts:
    """Five viewpoints straight through one living room, ending at the television."""
    steps = (
        step(0, 7, "living room", nearby=("rug",)),
        step(1, 7, "living room", turn_deg=4),
        step(2, 7, "living room", turn_deg=-6, nearby=("sofa", "lamp")),
        step(3, 7, "living room", turn_deg=8),
        step(4, 7, "living room", turn_deg=-3, nearby=("television",)),
    )
    return PathFacts(steps, first_turn=5 * DEG)


def no_object_path() -> PathFacts:
    """Office -> hallway -> bathroom, with nothing near the final viewpoint."""
    steps = (
        step(0, 1, "office"),
        step(1, 2, "hallway", door=True),
        step(2, 2, "hallway", turn_deg=75, nearby=("bench",)),
        step(3, 2, "hallway", turn_deg=-12),
        step(4, 3, "bathroom", turn_deg=160, door=True),
    )
    return PathFacts(steps, first_turn=20 * DEG)


def downstairs_path() -> PathFacts:
    """Hallway on floor 1 -> landing, down the stairs, stop on the ground-floor landing."""
    steps = (
        step(0, 1, "hallway", floor=1, nearby=("lamp",)),
        step(1, 1, "hallway", floor=1, turn_deg=3),
        step(2, 2, "landing", floor=1, turn_deg=-15, nearby=("railing",)),
        step(3, 3, "landing", floor=0, turn_deg=5, climb=-1.6),
        step(4, 3, "landing", floor=0, turn_deg=2, climb=-1.4),
    )
    return PathFacts(steps, first_turn=-170 * DEG)


def featureless_path() -> PathFacts:
    """Straight through one kitchen with nothing nearby: the hardest path to say at length."""
    steps = tuple(step(i, 4, "kitchen", turn_deg=2.0 * (-1) ** i, room_objects=()) for i in range(5))
    return PathFacts(steps, first_turn=0.0)


FIXTURES = {
    "stairs": stairs_path,
    "straight": straight_path,
    "no_object": no_object_path,
    "downstairs": downstairs_path,
    "featureless": featureless_path,
}


def random_path(rng: np.random.Generator) -> PathFacts:
    """A plausible random path: 5-8 viewpoints, a few rooms, turns of all sizes, maybe stairs."""
    n_steps = int(rng.integers(5, 9))
    room_id, room_type, floor = 0, str(rng.choice(ROOM_TYPES)), 0
    room_objects: dict[int, tuple[str, ...]] = {}
    steps = []
    for index in range(n_steps):
        climb, door = 0.0, False
        if index > 0:
            draw = rng.random()
            if draw < 0.1:
                direction = 1 if floor == 0 or rng.random() < 0.5 else -1
                floor, climb, room_id, room_type = floor + direction, 3.0 * direction, room_id + 1, "landing"
            elif draw < 0.4:
                room_id, room_type, door = room_id + 1, str(rng.choice(ROOM_TYPES)), bool(rng.random() < 0.6)
        choices = OBJECTS_BY_ROOM[room_type]
        objects = room_objects.setdefault(room_id, tuple(rng.choice(choices, size=3, replace=False).tolist()))
        nearby = tuple(rng.choice(objects, size=int(rng.integers(0, 3)), replace=False).tolist())
        big = rng.random() < 0.4
        turn = 0.0 if index == 0 else float(rng.uniform(-math.pi, math.pi) if big else rng.normal(0, 0.3))
        steps.append(
            StepFacts(
                f"vp{index}", room_id, room_type, floor, float(np.clip(turn, -3.14, 3.14)), climb, door, nearby, objects
            )
        )
    return PathFacts(tuple(steps), first_turn=float(rng.uniform(-3.14, 3.14)))


# --- checks shared by the fixture and random-path tests -----------------------------------


def move_turns_deg(facts: PathFacts) -> list[float]:
    return [facts.first_turn / DEG] + [s.turn / DEG for s in facts.steps[2:]]


def side_words(text: str) -> list[str]:
    return [t for t in tokenize(text) if t in ("left", "right")]


def check_sides(text: str, facts: PathFacts) -> None:
    """Said sides match the path's turns in order: every turn of FULL_TURN or more (short of
    turning around) is said, a slight turn may be left out, and no other side is said."""
    candidates = [
        ("right" if t > 0 else "left", abs(t) * DEG >= FULL_TURN)
        for t in move_turns_deg(facts)
        if SLIGHT_TURN <= abs(t) * DEG < math.radians(135)
    ]
    said = side_words(text)

    def fits(word_index: int, turn_index: int) -> bool:
        if word_index == len(said):
            return not any(required for _, required in candidates[turn_index:])
        for k in range(turn_index, len(candidates)):
            side, required = candidates[k]
            if side == said[word_index] and fits(word_index + 1, k + 1):
                return True
            if required:
                return False
        return False

    assert fits(0, 0), f"side words {said} do not fit the turns {candidates}: {text!r}"


def climb_direction(facts: PathFacts) -> set[int]:
    return {int(np.sign(s.climb)) for s in facts.steps[1:] if abs(s.climb) >= 0.5}


def check_stairs(text: str, facts: PathFacts) -> None:
    directions = climb_direction(facts)
    lowered = text.lower()
    if not directions:
        assert not STAIRS_PATTERN.search(lowered), text
        return
    if directions == {1}:
        assert UP_PATTERN.search(lowered) and not DOWN_PATTERN.search(lowered), text
    if directions == {-1}:
        assert DOWN_PATTERN.search(lowered) and not UP_PATTERN.search(lowered), text


def find_names(text: str, synonyms: dict[str, tuple[str, ...]]) -> tuple[list[tuple[int, str]], str]:
    """(position, canonical) of every synonym found, longest first, and the text with them blanked."""
    lowered = text.lower()
    found: list[tuple[int, str]] = []
    pairs = sorted(((w, c) for c, words in synonyms.items() for w in words), key=lambda p: -len(p[0]))
    for word, canonical in pairs:
        for match in re.finditer(rf"\b{re.escape(word)}\b", lowered):
            found.append((match.start(), canonical))
        lowered = re.sub(rf"\b{re.escape(word)}\b", lambda m: "#" * len(m.group(0)), lowered)
    return sorted(found), lowered


def check_mentions(text: str, facts: PathFacts) -> None:
    """Rooms and objects named exist on the path, and rooms are named in path order."""
    rooms, rest = find_names(text, ROOM_SYNONYMS)
    said = [c for i, (_, c) in enumerate(rooms) if i == 0 or rooms[i - 1][1] != c]
    visits = [s.room_type for i, s in enumerate(facts.steps) if i == 0 or facts.steps[i - 1].room_id != s.room_id]
    remaining = iter(visits)
    assert all(room in remaining for room in said), f"rooms said as {said}, visited {visits}: {text!r}"
    objects, _ = find_names(
        rest, {k: v for k, v in OBJECT_SYNONYMS.items() if k not in ("door", "stairs up", "stairs down")}
    )
    known = {o for s in facts.steps for o in (*s.nearby_objects, *s.room_objects)}
    for _, canonical in objects:
        assert canonical in known, f"{canonical} is not on the path: {text!r}"


def check_final_landmark(text: str, facts: PathFacts) -> None:
    final = facts.steps[-1]
    lowered = text.lower()
    if final.nearby_objects:
        words = OBJECT_SYNONYMS[final.nearby_objects[0]]
        assert any(re.search(rf"\b{re.escape(w)}\b", lowered) for w in words), text
    else:
        tail = re.split(r"\b(?:stop|wait|stand)\b", lowered)[-1]
        rooms, _ = find_names(tail, ROOM_SYNONYMS)
        assert [c for _, c in rooms] == [final.room_type], f"the stop does not name the final room: {text!r}"


def check_all(text: str, facts: PathFacts) -> None:
    assert MIN_WORDS <= word_count(text) <= MAX_WORDS, text
    check_sides(text, facts)
    check_stairs(text, facts)
    check_mentions(text, facts)
    check_final_landmark(text, facts)


# --- tests -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_fixture_instructions_are_distinct_faithful_and_sized(name: str) -> None:
    facts = FIXTURES[name]()
    for seed in SEEDS:
        instructions = generate_instructions(facts, np.random.default_rng(seed))
        assert len(instructions) == 3
        assert len(set(instructions)) == 3
        for text in instructions:
            check_all(text, facts)


def test_stairs_path_says_sides_in_order_and_goes_up() -> None:
    facts = stairs_path()
    for seed in SEEDS:
        for text in generate_instructions(facts, np.random.default_rng(seed)):
            assert side_words(text) == ["left", "right", "left"], text
            assert UP_PATTERN.search(text.lower()), text


def test_straight_path_has_no_turns_rooms_or_stairs_besides_its_own() -> None:
    facts = straight_path()
    for seed in SEEDS:
        for text in generate_instructions(facts, np.random.default_rng(seed)):
            assert side_words(text) == [], text
            rooms, _ = find_names(text, ROOM_SYNONYMS)
            assert {c for _, c in rooms} <= {"living room"}, text


def test_turn_around_is_said_without_a_side() -> None:
    facts = no_object_path()  # 75 deg right, then 160 deg into the bathroom
    for seed in SEEDS:
        for text in generate_instructions(facts, np.random.default_rng(seed)):
            assert side_words(text) == ["right"], text
            assert "around" in tokenize(text) or "u-turn" in text.lower(), text


def test_segments_group_moves_and_split_at_big_turns() -> None:
    kinds = [(s.kind, s.moves) for s in segment_path(stairs_path())]
    assert kinds == [("walk", (1,)), ("enter", (2,)), ("enter", (3,)), ("stairs", (4,)), ("enter", (5,))]
    assert [(s.kind, s.moves) for s in segment_path(straight_path())] == [("walk", (1, 2, 3, 4))]
    downstairs = segment_path(downstairs_path())
    assert [(s.kind, s.moves, s.climb_sign) for s in downstairs][-1] == ("stairs", (3, 4), -1)


def test_deterministic_for_a_seed_and_varied_across_seeds() -> None:
    facts = stairs_path()
    first = generate_instructions(facts, np.random.default_rng(123))
    assert first == generate_instructions(facts, np.random.default_rng(123))
    others = {tuple(generate_instructions(facts, np.random.default_rng(seed))) for seed in range(10)}
    assert len(others) == 10


def test_count_and_paraphrase_variety() -> None:
    facts = no_object_path()
    many = generate_instructions(facts, np.random.default_rng(4), count=8)
    assert len(many) == 8 and len(set(many)) == 8
    with pytest.raises(ValueError, match="count"):
        generate_instructions(facts, np.random.default_rng(4), count=0)
    texts = [t for seed in SEEDS for t in generate_instructions(stairs_path(), np.random.default_rng(seed))]
    vocabulary = {tok for t in texts for tok in tokenize(t)}
    assert {"walk", "go", "head"} <= vocabulary  # verb synonyms are used
    assert {"fridge", "refrigerator"} <= vocabulary  # object synonyms are used
    assert {"hallway", "hall", "corridor"} & vocabulary and len({"hallway", "hall", "corridor"} & vocabulary) >= 2


def test_random_paths_stay_faithful_and_near_r2r_length() -> None:
    rng = np.random.default_rng(2024)
    counts = []
    for _ in range(150):
        facts = random_path(rng)
        for text in generate_instructions(facts, rng):
            check_all(text, facts)
            counts.append(word_count(text))
    assert 24 <= float(np.mean(counts)) <= 38  # R2R's mean is about 29 words
    assert max(counts) - min(counts) >= 25  # terse and detailed instructions both occur


def test_tokenize_matches_r2r_rules() -> None:
    assert tokenize("Walk past the sofa, then STOP.") == ["walk", "past", "the", "sofa", ",", "then", "stop", "."]
    assert tokenize("Once you're there, wait!?") == ["once", "you", "'", "re", "there", ",", "wait", "!", "?"]
    assert tokenize("Go to the walk-in closet..") == ["go", "to", "the", "walk", "-", "in", "closet", ".."]
    assert tokenize("  turn   left  ") == ["turn", "left"]
    assert tokenize("") == []


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda s: s.__class__(**{**s.__dict__, "room_type": "garage"}), "room_type"),
        (lambda s: s.__class__(**{**s.__dict__, "turn": 4.0}), "turn"),
        (lambda s: s.__class__(**{**s.__dict__, "climb": float("nan")}), "climb"),
        (lambda s: s.__class__(**{**s.__dict__, "nearby_objects": ("unicorn",)}), "nearby_objects"),
        (lambda s: s.__class__(**{**s.__dict__, "room_type": "kitchen"}), "room_id"),
    ],
)
def test_bad_facts_raise_format_error_naming_the_field(change, field: str) -> None:
    facts = straight_path()
    broken = PathFacts(facts.steps[:2] + (change(facts.steps[2]),) + facts.steps[3:], facts.first_turn)
    with pytest.raises(FormatError, match=rf"steps\[2\].*'{field}'"):
        generate_instructions(broken, np.random.default_rng(0))


def test_bad_path_shape_raises_format_error() -> None:
    facts = straight_path()
    with pytest.raises(FormatError, match="'steps'"):
        generate_instructions(PathFacts(facts.steps[:1], 0.0), np.random.default_rng(0))
    with pytest.raises(FormatError, match="'first_turn'"):
        generate_instructions(PathFacts(facts.steps, 7.0), np.random.default_rng(0))


# --- The hard world's noise (graph_sim.synthetic.difficulty) ------------------------------

HARD_SEEDS = range(300)


def hard_texts(facts: PathFacts) -> tuple[list[str], Counter[str]]:
    tally: Counter[str] = Counter()
    texts = [
        t for seed in HARD_SEEDS for t in generate_instructions(facts, np.random.default_rng(seed), 3, HARD, tally)
    ]
    return texts, tally


def within_binomial(count: int, chances: int, p: float) -> bool:
    return chances > 0 and abs(count / chances - p) <= 4 * math.sqrt(p * (1 - p) / chances) + 0.01


def test_default_knobs_add_nothing_and_draw_nothing() -> None:
    tally: Counter[str] = Counter()
    for seed in SEEDS:
        plain = generate_instructions(stairs_path(), np.random.default_rng(seed))
        assert generate_instructions(stairs_path(), np.random.default_rng(seed), 3, DEFAULT, tally) == plain
    assert not tally


def test_hard_side_slips_are_said_and_tallied_at_their_rate() -> None:
    texts, tally = hard_texts(no_object_path())  # its only side turn is 75 degrees right
    said = [w for t in texts for w in side_words(t)]
    assert said.count("left") == tally["side_slip"] and len(said) == tally["side_slip_opportunities"]
    assert within_binomial(said.count("left"), len(said), HARD.p_side_slip) and said.count("left") > 0
    assert within_binomial(tally["merged_moves"], tally["merged_moves_opportunities"], HARD.p_merge_moves)
    assert within_binomial(tally["skipped_move"], tally["skipped_move_opportunities"], HARD.p_skip_move)


def test_hard_step_counts_are_one_off_at_their_rate() -> None:
    texts, tally = hard_texts(straight_path())  # one straight walk of four moves
    counts = [m.group(1) for t in texts for m in re.finditer(r"\b(\w+) steps?\b", t.lower())]
    assert set(counts) <= {"three", "four", "five"} and len(counts) == tally["step_count"]
    off = sum(c != "four" for c in counts)
    assert off == tally["count_off"] and within_binomial(off, len(counts), HARD.p_count_off) and off > 0
    assert within_binomial(tally["step_count"], tally["step_count_opportunities"], HARD.p_step_count)
    said_by_landmark = "|".join(re.escape(w.split(" {obj}")[0]) for w in LANDMARK_ONLY_WALK)
    landmark_only = [t for t in texts if re.search(rf"\b({said_by_landmark}) the (tv|television)\b", t.lower())]
    assert landmark_only and all(not side_words(t) for t in landmark_only)
    assert len(landmark_only) == tally["landmark_only"]  # (its rate is checked on a generated world)


def test_hard_rooms_of_a_shared_type_are_named_by_their_furniture() -> None:
    steps = (
        step(0, 1, "hallway", nearby=("bench",)),
        step(1, 1, "hallway", turn_deg=5),
        step(2, 2, "bedroom", turn_deg=80, door=True),
        step(3, 2, "bedroom", turn_deg=10, nearby=("bed",)),
    )
    distinct = StepFacts(**{**steps[2].__dict__, "distinctive_objects": ("mirror",)})
    facts = PathFacts(
        (*steps[:2], distinct, StepFacts(**{**steps[3].__dict__, "distinctive_objects": ("mirror",)})), 0.0
    )
    texts, tally = hard_texts(facts)
    assert within_binomial(tally["distinguished_room"], tally["distinguished_room_opportunities"], 0.9)
    assert np.mean(["mirror" in t.lower() for t in texts]) > 0.5
    plain = [t for seed in SEEDS for t in generate_instructions(facts, np.random.default_rng(seed))]
    assert not any("mirror" in t.lower() for t in plain)  # the default world never says it
