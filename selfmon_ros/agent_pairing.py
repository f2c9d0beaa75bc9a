"""The halves of each step the agent pairs by key: a step's /navigable and /observation come on their own topics.

Each awaited key keeps its halves until two agree (:func:`selfmon_ros.messages.pair`); a step 0
that comes before its /episode_instruction is parked meanwhile. No ROS: the node is
:mod:`selfmon_ros.agent_node`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from selfmon_ros import messages
from selfmon_ros.messages import NavigableFields

# Halves of one key kept while their other half is awaited: a sim sends one of each, so
# more only come from a foreign publisher, and a few are enough to find the pair that agrees.
MAX_HALVES_PER_KEY = 3
# Step 0 keys held for an announcement that has not arrived yet, and for how long. The sim
# waits at most 1 s for the announcement's acknowledgement before publishing step 0, but a
# reader that stalled gets what it missed only when DDS repairs it (up to Fast DDS's 3 s
# heartbeat period), so the hold outlasts both.
MAX_PARKED_KEYS = 2 * messages.MAX_CONCURRENT_EPISODES
PARKED_KEY_LIFETIME_S = 10.0


def episode_of(key: str) -> str:
    """The instr_id of a step key already read (every key kept here is)."""
    return messages.parse_key(key, messages.TOPIC_NAVIGABLE, "key")[0]


@dataclass
class Halves:
    """The halves received for one key (more than one of a kind only from a foreign publisher)."""

    navigables: list[NavigableFields] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)

    def add_navigable(self, navigable: NavigableFields) -> None:
        self.navigables = [*self.navigables, navigable][-MAX_HALVES_PER_KEY:]

    def add_features(self, features: np.ndarray) -> None:
        self.features = [*self.features, features][-MAX_HALVES_PER_KEY:]

    def without(self, navigable: NavigableFields, features: np.ndarray) -> Halves:
        """The other halves, once the pair of ``navigable`` and ``features`` has been taken."""
        return Halves(
            [n for n in self.navigables if n is not navigable], [f for f in self.features if f is not features]
        )

    def __bool__(self) -> bool:
        return bool(self.navigables or self.features)

    def newest_first(self) -> Iterator[tuple[NavigableFields, np.ndarray]]:
        """Every pair of a /navigable and an /observation received, the newest first."""
        for navigable in reversed(self.navigables):
            for features in reversed(self.features):
                yield navigable, features


class HalvesByKey:
    """The halves of the keys awaited, and the step 0 keys parked until their episode is announced."""

    def __init__(self) -> None:
        self._open: dict[str, Halves] = {}  # halves of awaited keys (and of parked step 0 keys)
        self._parked: dict[str, float] = {}  # step 0 key -> when its first half came
        self._taken: dict[str, Halves] = {}  # keys paired and not yet decided -> their other halves, and later ones

    def __contains__(self, key: str) -> bool:
        return key in self._open

    def __getitem__(self, key: str) -> Halves:
        return self._open[key]

    def get(self, key: str) -> Halves | None:
        return self._open.get(key)

    def open(self, key: str) -> Halves:
        """Fresh halves for an awaited key."""
        self._open[key] = Halves()
        return self._open[key]

    def park(self, key: str, now: float) -> tuple[Halves, bool]:
        """The halves of a step 0 key whose announcement may still be on its way, and whether it is newly parked.

        Past :data:`MAX_PARKED_KEYS`, the key parked first is dropped with its halves.
        """
        parked = key not in self._parked
        if parked:
            while len(self._parked) >= MAX_PARKED_KEYS:
                oldest = min(self._parked, key=self._parked.__getitem__)
                del self._parked[oldest]
                self._open.pop(oldest, None)
            self._parked[key] = now
        return self._open.setdefault(key, Halves()), parked

    def unpark(self, key: str) -> float | None:
        """When ``key`` was parked (no longer, its announcement came), or None if it was not."""
        return self._parked.pop(key, None)

    def take(self, key: str, others: Halves) -> None:
        """The pair of an awaited key was taken: until it is decided, ``others`` and any later halves are kept.

        With several episodes at once a step is decided on a later spin, and the sim's own
        half may come meanwhile (a foreign pair taken first); if the decision fails, that
        half is what pairs next.
        """
        del self._open[key]
        self._taken[key] = others

    def taken(self, key: str) -> Halves | None:
        """Where later halves of a key taken and not yet decided are kept, or None."""
        return self._taken.get(key)

    def settle(self, key: str, answered: bool) -> Halves:
        """A taken key was decided: its other halves, which go if it was answered and are awaited again if not."""
        halves = self._taken.pop(key, None) or Halves()
        if not answered and halves:
            self._open[key] = halves
        return halves

    def drop(self, key: str) -> None:
        """The halves of a key given up."""
        del self._open[key]

    def drop_earlier_run(self, instr_id: str, first_key: str) -> None:
        """The halves of an earlier run of a newly announced episode; its ``first_key`` (parked step 0) is kept."""
        for key in [k for k in self._open if k != first_key and episode_of(k) == instr_id]:
            del self._open[key]
        self._forget_taken(instr_id)

    def forget(self, instr_id: str) -> None:
        """Every key of an episode no longer answered."""
        for key in [k for k in self._open if episode_of(k) == instr_id]:
            del self._open[key]
            self._parked.pop(key, None)
        self._forget_taken(instr_id)

    def _forget_taken(self, instr_id: str) -> None:
        for key in [k for k in self._taken if episode_of(k) == instr_id]:
            del self._taken[key]

    def clear(self) -> None:
        self._open.clear()
        self._parked.clear()
        self._taken.clear()
