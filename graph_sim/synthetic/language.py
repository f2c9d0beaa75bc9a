"""R2R-like navigation instructions generated from the facts of a reference path.

The path's :class:`PathFacts` (room, floor, nearby objects, turn and climb of each viewpoint)
are compressed into sub-actions (:mod:`graph_sim.synthetic.segments`: walk through a room,
cross into another, take the stairs, stop at a landmark) and worded the way human annotators
do (:mod:`graph_sim.synthetic.wording`): with paraphrases, synonyms, optional details and
filler, but never a fact the path does not have. Several different instructions per path
mimic R2R's three annotators, so an agent has to ground language rather than memorise one
phrasing. All randomness comes from the caller's generator.

The hard world (:mod:`graph_sim.synthetic.difficulty`) adds what people get wrong or
leave out: moves unsaid or run together, landmark-only clauses, step counts one off, a left
said for a right, and rooms named by their furniture.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from graph_sim.synthetic import wording
from graph_sim.synthetic.difficulty import DEFAULT, Difficulty
from graph_sim.synthetic.segments import (
    FULL_TURN,
    SLIGHT_TURN,
    TURN_AROUND,
    PathFacts,
    Segment,
    StepFacts,
    segment_path,
    validate_facts,
)
from graph_sim.tokens import word_count

_T = TypeVar("_T")

# --- An acceptable instruction -----------------------------------------------------------

MIN_WORDS = 15
MAX_WORDS = 60
DETAIL_LEVELS = (0, 1, 2)  # terse, normal, detailed
MAX_ATTEMPTS_PER_INSTRUCTION = 40


# --- Wording -----------------------------------------------------------------------------


def _landmark(step: StepFacts) -> str | None:
    """The nearest nameable object of a viewpoint, if any."""
    return next((name for name in step.nearby_objects if name not in wording.UNNAMEABLE_LANDMARKS), None)


def _side(turn: float) -> str:
    return "right" if turn > 0 else "left"


class _Realizer:
    """Words one instruction for a segmented path at one level of detail."""

    def __init__(
        self,
        facts: PathFacts,
        segments: Sequence[Segment],
        detail: int,
        rng: np.random.Generator,
        knobs: Difficulty = DEFAULT,
    ):
        self.facts, self.detail, self.rng, self.knobs = facts, detail, rng, knobs
        self.tally: Counter[str] = Counter()  # hard-world phenomena: "<event>" and "<event>_opportunities"
        self.say = wording.RICH_PHRASINGS if knobs.rich_paraphrase else wording.PLAIN_PHRASINGS
        self.segments = self.merged(segments)
        self.mentioned_room_ids: set[int] = set()
        self.mentioned_types: dict[str, set[int]] = {}
        self.last_turn_phrase: tuple[str, str] | None = None  # (class, side) of the last turn said
        self.named_in_last_clause: int | None = None  # room id named by the previous clause
        self.last_toward: str | None = None  # landmark the previous clause headed to
        self.last_object: str | None = None  # landmark named most recently
        self.bare_turn = False  # the last walk clause was only a turn ("turn left")
        self.words: dict[object, str] = {}  # the synonym chosen for each room / object

    # -- small helpers
    def pick(self, options: Sequence[_T]) -> _T:
        return options[int(self.rng.integers(len(options)))]

    def chance(self, probabilities: Sequence[float] | float) -> bool:
        p = probabilities if isinstance(probabilities, float) else probabilities[self.detail]
        return bool(self.rng.random() < p)

    def maybe(self, probability: float, event: str) -> bool:
        """A hard-world phenomenon at ``probability``, tallied; draws nothing when it is 0 (the default world)."""
        if probability <= 0.0:
            return False
        hit = bool(self.rng.random() < probability)
        self.tally[f"{event}_opportunities"] += 1
        self.tally[event] += hit
        return hit

    def merged(self, segments: Sequence[Segment]) -> list[Segment]:
        """Run a walk into the walk or room entry before it (``p_merge_moves``): one clause, the turn unsaid.

        "Go into the kitchen" then also covers the walk to the fridge inside it.
        """
        out = list(segments[:1])
        for segment in segments[1:]:
            before = out[-1]
            mergeable = segment.kind == "walk" and before.kind in ("walk", "enter")
            if mergeable and self.maybe(self.knobs.p_merge_moves, "merged_moves"):
                inner = (*before.inner_turns, segment.turn, *segment.inner_turns)
                out[-1] = Segment(before.kind, before.moves + segment.moves, before.turn, inner)
            else:
                out.append(segment)
        return out

    def side(self, turn: float) -> str:
        """The side of a turn, said as the other one at ``p_side_slip``."""
        side = _side(turn)
        if self.maybe(self.knobs.p_side_slip, "side_slip"):
            return "left" if side == "right" else "right"
        return side

    def turn_or_landmark(self, turn: float) -> str | None:
        """The turn phrase, or None where the clause is said by its landmark only (``p_landmark_only``)."""
        if abs(turn) >= SLIGHT_TURN and self.maybe(self.knobs.p_landmark_only, "landmark_only"):
            return None
        return self.turn_phrase(turn)

    def step_count(self, moves: int) -> str:
        """'three steps' for a walk of ``moves`` moves, one off at ``p_count_off``."""
        if self.maybe(self.knobs.p_count_off, "count_off"):
            moves = moves + 1 if moves == 1 or self.chance(0.5) else moves - 1
        steps = "step" if moves == 1 else "steps"
        return self.pick(wording.STEP_COUNT_TEMPLATES).format(
            n=wording.NUMBER_WORDS[min(moves, len(wording.NUMBER_WORDS) - 1)], steps=steps
        )

    def entered_room_name(self, step: StepFacts, mention: bool = True) -> tuple[str, bool]:
        """The name of a room walked into, and whether it is told apart by its furniture (``p_distinguish_room``)."""
        name = self.room_name(step, mention=mention)
        if step.distinctive_objects and self.maybe(self.knobs.p_distinguish_room, "distinguished_room"):
            thing = self.object_name(self.pick(step.distinctive_objects))
            return self.pick(wording.DISTINGUISHED_ROOM).format(room=name, thing=thing), True
        return name, False

    def consistent_word(self, key: object, options: Sequence[str]) -> str:
        """One instruction mostly keeps calling a thing by the word it first used."""
        if key not in self.words or self.chance(wording.P_SWITCH_SYNONYM):
            self.words[key] = self.pick(options)
        return self.words[key]

    def object_name(self, name: str) -> str:
        return "the " + self.consistent_word(("object", name), wording.OBJECT_SYNONYMS[name])

    def room_name(self, step: StepFacts, mention: bool = True, occupied: bool = False) -> str:
        """'the kitchen', or 'another bedroom' for a second room of a type already named.

        ``mention=False`` only proposes the name; call :meth:`mention` once it is used.
        ``occupied`` is the room the agent stands in, which is always 'the' room.
        """
        word = self.consistent_word(("room", step.room_id), wording.ROOM_SYNONYMS[step.room_type])
        others = self.mentioned_types.get(step.room_type, set()) - {step.room_id}
        fresh = others and step.room_id not in self.mentioned_room_ids and not occupied
        article = "another" if fresh else "the"
        if mention:
            self.mention(step)
        return f"{article} {word}"

    def mention(self, step: StepFacts) -> None:
        self.mentioned_room_ids.add(step.room_id)
        self.mentioned_types.setdefault(step.room_type, set()).add(step.room_id)

    def turn_phrase(self, turn: float) -> str | None:
        """Words for a turn, or None when it is small enough to leave out."""
        size = abs(turn)
        if size < SLIGHT_TURN:
            return None
        if size >= TURN_AROUND:
            key, phrase = ("around", ""), self.pick(wording.TURN_AROUND_TEMPLATES)
        elif size >= FULL_TURN:
            side = self.side(turn)
            key, phrase = ("full", side), self.pick(self.say.turn_side).format(side=side)
        else:
            if not self.chance(wording.P_SLIGHT_TURN):
                return None
            side = self.side(turn)
            key, phrase = ("slight", side), self.pick(self.say.slight_turn).format(side=side)
        if key == self.last_turn_phrase and key[0] != "around" and self.chance(0.6):
            phrase += " again"
        self.last_turn_phrase = key
        return phrase

    def with_turn(self, turn: float, action: str) -> str:
        phrase = self.turn_phrase(turn)
        return action if phrase is None else f"{phrase} and {action}"

    # -- sub-actions
    def walk(self, segment: Segment, is_last: bool) -> tuple[str, bool]:
        """The clause for a walk inside one room, and whether it says nothing but 'go on'."""
        steps = self.facts.steps
        room = steps[segment.moves[0]]
        straight = all(abs(t) < SLIGHT_TURN for t in (segment.turn, *segment.inner_turns))
        toward = _landmark(steps[segment.moves[-1]])
        if toward is not None and toward == self.last_object:
            toward = None  # "walk to the sink, turn around and walk to the sink" reads as an error
        passed: list[str] = []
        for index in segment.moves[:-1]:
            name = _landmark(steps[index])
            if name is not None and name not in passed and name not in (toward, self.last_object):
                passed.append(name)
        if toward is not None and self.maybe(self.knobs.p_landmark_only, "landmark_only"):
            self.bare_turn = False
            self.named_in_last_clause = None
            self.last_toward = self.last_object = toward
            return self.pick(wording.LANDMARK_ONLY_WALK).format(obj=self.object_name(toward)), False
        verb = self.pick(self.say.walk_verbs)
        room_known = self.named_in_last_clause == room.room_id
        plain = True
        self.bare_turn = False

        if straight and len(segment.moves) > 1 and self.chance(wording.P_REPEAT_MOVES):
            # Annotators often narrate the moves of a long straight run one by one.
            repeats = (
                min(len(segment.moves) - 1, len(wording.REPEAT_STRAIGHT)) if self.detail == wording.EXHAUSTIVE else 1
            )
            order = self.rng.permutation(len(wording.REPEAT_STRAIGHT))[:repeats]
            again = [wording.REPEAT_STRAIGHT[int(i)].format(v=self.pick(self.say.walk_verbs)) for i in order]
            core = f"{verb} {self.pick(self.say.straight_words)}, " + ", ".join(again)
        else:
            parts = [verb]
            if straight:
                parts.append(self.pick(self.say.straight_words))
            if self.maybe(self.knobs.p_step_count, "step_count"):
                parts.append(self.step_count(len(segment.moves)))
            if not room_known and self.chance(wording.P_ROOM_NAME):
                room_known = True
                plain = False
                where = self.room_name(room)
                prepositions = ("down", "along", "through") if room.room_type == "hallway" else ("across", "through")
                parts.append(f"{self.pick(prepositions)} {where}")
            if passed and self.chance(wording.P_LANDMARK):
                plain = False
                self.last_object = passed[min(len(passed), wording.MAX_PASSED_LANDMARKS) - 1]
                names = [self.object_name(n) for n in passed[: wording.MAX_PASSED_LANDMARKS]]
                parts.append("past " + " and ".join(names))
            core = " ".join(parts)
        self.last_toward = None
        final_object = _landmark(steps[-1]) if is_last else None
        if toward is not None and (toward == final_object and self.chance(0.5) or self.chance(wording.P_LANDMARK)):
            core += f" {self.pick(('towards', 'toward', 'to'))} {self.object_name(toward)}"
            self.last_toward = self.last_object = toward
            plain = False
        if core == verb:
            core = self.pick((f"{verb} forward", "keep going", "continue on", "keep walking"))
        self.named_in_last_clause = room.room_id if room_known else None
        turn = self.turn_phrase(segment.turn)
        if turn is None:
            return core, plain
        if plain and self.chance(wording.P_BARE_TURN):
            self.bare_turn = True
            return turn, False
        return f"{turn} and {core}", False

    def enter(self, segment: Segment) -> str:
        steps = self.facts.steps
        target = steps[segment.moves[0]]
        source = steps[segment.moves[0] - 1]
        leaves_start = segment.moves[0] == 1
        returning = target.room_id in self.mentioned_room_ids
        turn = self.turn_or_landmark(segment.turn)
        source_known = self.named_in_last_clause == source.room_id
        if source_known or (leaves_start and self.chance(wording.P_SOURCE_AS_ROOM)):
            source_name = "the room"
        else:
            source_name = self.room_name(source, mention=False, occupied=True)
        target_name, distinguished = self.entered_room_name(target, mention=False)
        plain_target = not distinguished and target.room_objects and not returning
        if plain_target and source_name != "the room" and self.chance(wording.P_ROOM_OBJECT):
            thing = self.object_name(self.pick(target.room_objects))
            target_name = self.pick((f"{target_name} with {thing}", f"the room with {thing}"))
        target_named = not target_name.startswith("the room")
        options: list[tuple[str, bool]] = []  # (wording, whether it names the room entered)
        if returning:
            options += [(f"go back into {target_name}", True), (f"return to {target_name}", True)]
        else:
            verbs = ("enter", "walk into", "go into", "step into", "continue into")
            options += [(f"{verb} {target_name}", True) for verb in verbs]
            out = self.pick(("exit", "leave", "walk out of", "go out of")) if leaves_start else "exit"
            options += [(f"{out} {source_name} into {target_name}", True)]
            if leaves_start:
                options += [(f"{out} {source_name}", False)]
        if target.through_door:
            ways = ("go through the door into", "walk through the doorway into", "pass through the door to")
            options += [(f"{way} {target_name}", True) for way in ways]
            if leaves_start:
                options += [(f"exit {source_name} through the door", False)]
        action, names_target = self.pick(options)
        if turn is not None and not returning and self.chance(0.3):
            action, names_target = f"{turn} into {target_name}", True
        elif turn is not None:
            action = f"{turn} and {action}"
        if source_name != "the room" and source_name in action:
            self.mention(source)
        if names_target:
            self.mention(target)
        self.named_in_last_clause = target.room_id if names_target and target_named else None
        self.last_toward = None
        return action

    def into_room(self, segment: Segment) -> str:
        """The tail that continues a walk into the next room: ' and through the door into C'."""
        target = self.facts.steps[segment.moves[0]]
        target_name, _ = self.entered_room_name(target)
        if target.through_door and self.chance(0.5):
            tail = self.pick((" and through the door into ", " through the doorway into ", " and out the door into "))
        elif self.bare_turn:
            tail = self.pick((" into ", " and go into ", " and walk into "))
        elif self.last_toward is not None:
            tail = self.pick((" and then into ", " and on into "))
        else:
            tail = self.pick((" into ", " and on into "))
        self.named_in_last_clause = target.room_id
        self.last_toward = None
        return tail + target_name

    def pass_through(self, first: Segment, second: Segment) -> str:
        """One clause for crossing a room on the way into the next: 'go through B into C'."""
        steps = self.facts.steps
        middle, target = steps[first.moves[0]], steps[second.moves[0]]
        middle_name = self.room_name(middle)
        target_name, _ = self.entered_room_name(target)
        verb = self.pick(wording.WALK_VERBS[:4])
        door = " and through the door" if target.through_door and self.chance(0.5) else ""
        across = self.pick(("through", "across")) if middle.room_type != "hallway" else self.pick(("down", "along"))
        self.named_in_last_clause = target.room_id
        self.last_toward = None
        action = f"{verb} {across} {middle_name}{door} into {target_name}"
        turn = self.turn_or_landmark(first.turn)
        return action if turn is None else f"{turn} and {action}"

    def stairs(self, segment: Segment) -> str:
        direction = "up" if segment.climb_sign > 0 else "down"
        noun = self.pick(wording.STAIRS_NOUNS)
        walk = f"{self.pick(self.say.walk_verbs)} {direction} the {noun}"
        climb = "climb the stairs" if direction == "up" else "descend the stairs"
        action = self.pick((walk, f"take the {noun} {direction}", f"head {direction}stairs", climb))
        before, after = self.facts.steps[segment.moves[0] - 1], self.facts.steps[segment.moves[-1]]
        floors = after.floor - before.floor
        if floors != 0 and self.chance(wording.P_FLOOR_DETAIL):
            if after.floor == 0 and floors < 0:
                action += " to the ground floor"
            elif abs(floors) == 1:
                action += " to the " + self.pick(("next floor", "upper floor" if floors > 0 else "lower floor"))
            elif abs(floors) in wording.FLOOR_COUNT_WORDS:
                action += f" {wording.FLOOR_COUNT_WORDS[abs(floors)]}"
        elif after.room_id != before.room_id and self.chance(wording.P_ROOM_NAME[self.detail] / 2):
            action += f" to {self.room_name(after)}"
        self.named_in_last_clause = self.last_toward = None
        return self.with_turn(segment.turn, action)

    def stop(self) -> str:
        final = self.facts.steps[-1]
        verb = self.pick(wording.STOP_VERBS)
        landmark = _landmark(final)
        if landmark is not None:
            if self.last_toward == landmark and self.chance(0.6):
                return self.pick(wording.STOP_AT_IT).format(stop=verb)
            return self.pick(self.say.stop_at_object).format(stop=verb, obj=self.object_name(landmark))
        last = self.segments[-1]
        if last.kind == "stairs":
            end = wording.STAIRS_END[last.climb_sign]
            room = self.room_name(final)
            where = f"on {room}" if final.room_type == "landing" else f"in {room}"
            return f"{verb} at the {end} of the {self.pick(wording.STAIRS_NOUNS)}, {where}"
        if final.through_door and self.chance(0.6):
            return self.pick(wording.STOP_AFTER_DOOR).format(stop=verb, room=self.room_name(final))
        return self.pick(wording.STOP_IN_ROOM).format(stop=verb, room=self.room_name(final))

    # -- whole instruction
    def merges_into(self, following: Segment | None, probabilities: Sequence[float]) -> bool:
        """Whether to say ``following``, a gentle entry into the next room, in the current clause."""
        gentle_entry = following is not None and following.kind == "enter" and abs(following.turn) < FULL_TURN
        return gentle_entry and self.chance(probabilities)

    def clauses(self) -> list[tuple[str, str]]:
        """(kind, text) for each sub-action, then the stop."""
        out: list[tuple[str, str]] = []
        first = self.facts.steps[0]
        if self.segments[0].kind != "enter" and self.chance(wording.P_START_ROOM):
            out.append(("start", f"starting in {self.room_name(first)},"))
            self.named_in_last_clause = first.room_id
        position = 0
        count = len(self.segments)
        while position < count:
            segment = self.segments[position]
            following = self.segments[position + 1] if position + 1 < count else None
            is_last = following is None
            if not is_last and segment.kind in ("walk", "enter") and self.maybe(self.knobs.p_skip_move, "skipped_move"):
                self.named_in_last_clause = self.last_toward = None  # what comes next no longer follows on
                position += 1
                continue
            if segment.kind == "enter" and self.merges_into(following, wording.P_PASS_THROUGH):
                out.append(("enter", self.pass_through(segment, following)))
                position += 2
                continue
            if segment.kind == "walk":
                text, plain = self.walk(segment, is_last)
                if self.merges_into(following, wording.P_MERGE_WALK_ENTER):
                    out.append(("enter", text + self.into_room(following)))
                    position += 2
                    continue
                if plain and not is_last and self.chance(wording.P_SKIP_PLAIN_WALK):
                    position += 1  # annotators often leave a featureless straight walk unsaid
                    continue
            elif segment.kind == "enter":
                text = self.enter(segment)
            else:
                text = self.stairs(segment)
            out.append((segment.kind, text))
            position += 1
        out.append(("stop", self.stop()))
        return out

    def instruction(self) -> str:
        sentences: list[list[str]] = []
        current: list[str] = []
        previous_kind = ""
        used_fillers: set[str] = set()
        max_per_sentence = wording.MAX_CLAUSES_PER_SENTENCE[self.detail]
        for kind, text in self.clauses():
            if kind == "start":
                current.append(text)
                previous_kind = kind
                continue
            if current and previous_kind != "start":
                if len(current) >= max_per_sentence or self.chance(0.45):
                    sentences.append(current)
                    current = []
                else:
                    current.append(self.pick(wording.CLAUSE_JOINERS))
            if not current:
                after_entry = previous_kind == "enter" and "once" not in text
                filler = self.pick(wording.AFTER_ENTRY_FILLERS if after_entry else self.say.sentence_fillers)
                if sentences and filler not in used_fillers and self.chance(wording.P_SENTENCE_FILLER):
                    used_fillers.add(filler)
                    current.append(filler)
            current.append(text)
            previous_kind = kind
        sentences.append(current)
        text = ". ".join(_render_sentence(parts) for parts in sentences) + "."
        return text[:-1] if self.chance(wording.P_MISSING_FINAL_PERIOD) else text


def _render_sentence(parts: list[str]) -> str:
    """Join clause pieces (joiners already carry their spacing) and capitalise."""
    text = ""
    for part in parts:
        if not text:
            text = part
        elif part.startswith((" ", ",")) or part.endswith(" "):
            text += part
        else:
            text += ("" if text.endswith(" ") else " ") + part
    text = re.sub(r"\s+", " ", text.replace(" ,", ",")).strip()
    return text[0].upper() + text[1:]


# --- Public entry point ------------------------------------------------------------------


def generate_instructions(
    facts: PathFacts,
    rng: np.random.Generator,
    count: int = 3,
    knobs: Difficulty = DEFAULT,
    tally: Counter[str] | None = None,
) -> list[str]:
    """``count`` different R2R-style instructions for one reference path.

    Detail levels are spread over the instructions (one terse, one normal, one detailed
    for the usual three), each one worded independently; an instruction outside
    [MIN_WORDS, MAX_WORDS] words is re-worded at a level that moves it towards the range.
    With the default ``knobs`` every instruction is faithful; the hard world's knobs add the
    noise of human annotators (:mod:`graph_sim.synthetic.difficulty`), which the instructions
    kept add to ``tally``.
    """
    validate_facts(facts)
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    segments = segment_path(facts)
    levels = [int(x) for x in rng.permutation(DETAIL_LEVELS)]
    while len(levels) < count:
        levels.append(int(rng.integers(len(DETAIL_LEVELS))))
    instructions: list[str] = []
    for target in levels[:count]:
        text, phenomena = _one_instruction(facts, segments, target, rng, set(instructions), knobs)
        instructions.append(text)
        if tally is not None:
            tally.update(phenomena)
    return instructions


def _one_instruction(
    facts: PathFacts,
    segments: Sequence[Segment],
    detail: int,
    rng: np.random.Generator,
    taken: set[str],
    knobs: Difficulty = DEFAULT,
) -> tuple[str, Counter[str]]:
    for _ in range(MAX_ATTEMPTS_PER_INSTRUCTION):
        realizer = _Realizer(facts, segments, detail, rng, knobs)
        text = realizer.instruction()
        words = word_count(text)
        if words < MIN_WORDS:
            detail = min(detail + 1, wording.EXHAUSTIVE)
        elif words > MAX_WORDS:
            detail = max(detail - 1, DETAIL_LEVELS[0])
        elif text not in taken:
            return text, realizer.tally
    raise ValueError(
        f"could not word a new instruction of {MIN_WORDS}-{MAX_WORDS} words for the path "
        f"{[s.viewpoint for s in facts.steps]} after {MAX_ATTEMPTS_PER_INSTRUCTION} attempts"
    )
