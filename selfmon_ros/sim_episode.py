"""The episodes the sim runs: their state while they run, which start next, why a choice is refused, what they scored.

:mod:`selfmon_ros.sim_node` keeps one :class:`Running` per episode in progress; the texts here go to
``/sim_status`` (msg_docs/sim_status.md).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

from graph_sim import metrics
from graph_sim.env import BatchEnv
from graph_sim.formats import InstructionEpisode
from graph_sim.world import Scan
from selfmon_ros import messages
from selfmon_ros.messages import quote

FREE_EPISODE_PREFIX = "free_"
MAX_NAMES_IN_STATUS = 12  # navigable ids listed in a rejection before "and N more"


@dataclass
class Running:
    """An episode in progress (it has an environment of its own) and the step that awaits a choice."""

    episode: InstructionEpisode
    free: bool
    env: BatchEnv
    key: str = ""
    names: tuple[str, ...] = ()
    offered_at: dict[str, int] = field(default_factory=dict)  # viewpoint -> last step it was navigable
    deadline: float = math.inf  # no step clock until its first step is out
    published_at: float = 0.0  # when the awaited step went out
    batch: str = ""  # with step batches: the key of the batch the awaited step went out in

    @property
    def instr_id(self) -> str:
        return self.episode.instr_id

    def walk(self) -> list[tuple[str, float, float]]:
        """(viewpoint, heading, elevation) of each step so far; the start alone if the reset itself failed."""
        start = [(self.episode.path[0], float(self.episode.heading), 0.0)]
        return self.env.trajectories().get(self.instr_id, start)


@dataclass(frozen=True)
class Pose:
    """Where the agent stands between episodes: a person's episode starts there."""

    scan: str
    viewpoint: str
    heading: float


def free_ids(taken: Collection[str]) -> Iterator[str]:
    """``free_1``, ``free_2``, ...: the ids of a person's episodes, skipping any a dataset episode has."""
    return (instr_id for n in itertools.count(1) if (instr_id := f"{FREE_EPISODE_PREFIX}{n}") not in taken)


def free_episode(instr_id: str, pose: Pose, text: str) -> InstructionEpisode:
    """A reference-free episode at ``pose``; its 'path' is the start alone."""
    return InstructionEpisode(
        instr_id=instr_id,
        path_id=-1,
        scan=pose.scan,
        path=(pose.viewpoint,),
        heading=pose.heading,
        distance=0.0,
        instruction=text,
    )


def due_episodes(queue: Iterable[InstructionEpisode], busy: Collection[str], slots: int) -> list[InstructionEpisode]:
    """The first ``slots`` episodes of ``queue``; one queued twice waits for its first run (in ``busy``) to end."""
    due: list[InstructionEpisode] = []
    started = set(busy)
    for episode in itertools.islice(queue, max(slots, 0)):
        if episode.instr_id in started:
            break
        started.add(episode.instr_id)
        due.append(episode)
    return due


def listed(items: Sequence[str]) -> str:
    """``items`` joined, the first :data:`MAX_NAMES_IN_STATUS` of them, then how many more."""
    more = len(items) - MAX_NAMES_IN_STATUS
    return ", ".join(items[:MAX_NAMES_IN_STATUS]) + (f" and {more} more" if more > 0 else "")


def stale_reason(key: str, awaited: Sequence[str]) -> str:
    """Why a choice for ``key``, a step that does not await one, is refused."""
    if not awaited:
        return f"{messages.TOPIC_CHOSEN_VIEWPOINT} for key {quote(key)} is stale: no step awaits a choice"
    if len(awaited) == 1:
        waiting = f"the step awaiting a choice is {awaited[0]!r}"
    else:
        waiting = f"the steps awaiting a choice are {listed([repr(other) for other in awaited])}"
    return f"{messages.TOPIC_CHOSEN_VIEWPOINT} for key {quote(key)} is stale or foreign: {waiting}"


def refusal(running: Running, scan: Scan, choice: str) -> str:
    """Why ``choice`` (well formed, neither STOP nor navigable now) is refused at the step ``running`` awaits."""
    here = running.env.trajectories()[running.instr_id][-1][0]
    navigable = f"navigable: {listed(running.names)}"
    subject = f"{messages.TOPIC_CHOSEN_VIEWPOINT} {quote(choice)}"
    step = messages.parse_key(running.key, messages.TOPIC_CHOSEN_VIEWPOINT, "key")[1]
    if choice == here:
        return f"{subject} is where the agent stands at step {step}: not a move ({navigable})"
    if choice in running.offered_at:
        return (
            f"{subject} is stale: it was navigable at step {running.offered_at[choice]}, "
            f"not from {here!r} at step {step} ({navigable})"
        )
    if scan.has(choice):
        return f"{subject} is not navigable from {here!r} ({navigable})"
    if choice in scan.excluded:
        return f"{subject} is an excluded (not navigable) viewpoint of scan {scan.name!r} ({navigable})"
    return f"{subject} is unknown: not a viewpoint of scan {scan.name!r} ({navigable})"


def finished_reason(status: str, moves: int, scores: metrics.EpisodeMetrics | None) -> str:
    """The ``finished`` line of one episode: how it ended and, if scored, its figures."""
    figures = "" if scores is None else f", SR {scores.success:d}, NE {scores.nav_error:.2f} m, SPL {scores.spl:.3f}"
    return f"{status} after {moves} moves{figures}"


def summary(results: Sequence[tuple[str, metrics.EpisodeMetrics | None]], label: str) -> tuple[str, str | None]:
    """The ``summary`` line of the dataset episodes' (status, metrics) and, when any was scored, a table for the log.

    ``label`` names the table's row.
    """
    scored = [scores for _, scores in results if scores is not None]
    statuses = dict(Counter(status for status, _ in results))
    if not scored:
        return f"{len(results)} episodes ({statuses}): none scored", None
    aggregate = metrics.aggregate(scored)
    table = metrics.format_table({label: aggregate}, columns=metrics.AGGREGATE_TABLE_COLUMNS)
    figures = ", ".join(f"{name} {aggregate[name]:.3f}" for name in ("success", "spl", "nav_error", "ndtw"))
    return (
        f"{len(results)} episodes ({statuses}): {figures}",
        f"all {len(results)} episodes done ({statuses}):\n{table}",
    )
