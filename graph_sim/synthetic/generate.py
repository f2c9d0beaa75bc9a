"""Generate the embedded synthetic benchmark in the standard R2R file formats.

Output layout (the same layout as a real R2R download, so the same loaders read it)::

    <out>/connectivity/<scan>_connectivity.json, scans.txt
    <out>/R2R_train.json, R2R_val_seen.json, R2R_val_unseen.json, R2R_test.json
    <out>/features.tsv            36 x D float32 per viewpoint, base64 (R2R TSV layout)
    <out>/dataset.json            manifest: generator version, config, counts (and for a
                                  non-default difficulty its knobs and measured phenomena)

Splits follow R2R: ``train`` and ``val_seen`` share houses (val_seen paths are new
start/goal pairs), ``val_unseen`` and ``test`` each use held-out houses. Everything is a
pure function of ``seed``; house ``i`` of a split depends only on (seed, split, i), so a
larger ``scale`` keeps the smaller dataset's houses and adds more. ``difficulty`` picks a
preset of :mod:`graph_sim.synthetic.difficulty`: ``default`` is the embedded benchmark,
``hard`` a world of its own (other random streams) where instructions are noisier and views
decide more.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from graph_sim import formats
from graph_sim.features import write_features_tsv
from graph_sim.formats import Episode, ViewpointRecord
from graph_sim.synthetic.concepts import CAMERA_HEIGHT, FLOOR_HEIGHT
from graph_sim.synthetic.difficulty import DEFAULT, Difficulty, difficulty
from graph_sim.synthetic.house import House, generate_house
from graph_sim.synthetic.language import generate_instructions
from graph_sim.synthetic.render import Appearance, render_house
from graph_sim.synthetic.segments import PathFacts, StepFacts
from graph_sim.world import Scan, heading_between, wrap_angle

GENERATOR_VERSION = 2
SPLITS = ("train", "val_seen", "val_unseen", "test")
NEARBY_RADIUS = 2.0  # metres: objects this close to a viewpoint are "next to" it
_STREAM = {"appearance": 0, "train": 1, "val_unseen": 2, "test": 3}


@dataclass(frozen=True)
class SyntheticConfig:
    """Size and shape of a generated benchmark. ``scale`` multiplies the house counts."""

    seed: int = 0
    scale: float = 1.0
    dim: int = 128
    train_houses: int = 36
    val_unseen_houses: int = 6
    test_houses: int = 6
    train_paths_per_house: int = 60
    val_seen_paths_per_house: int = 5
    eval_paths_per_house: int = 30
    instructions_per_path: int = 3
    hop_weights: tuple[float, ...] = (0.3, 0.3, 0.25, 0.15)  # paths of 4, 5, 6, 7 moves (mean ~5, like R2R)
    min_hops: int = 4
    min_distance: float = 5.0
    max_distance: float = 16.0
    difficulty: str = "default"  # a preset of graph_sim.synthetic.difficulty

    def __post_init__(self) -> None:
        difficulty(self.difficulty)  # an unknown name fails here, listing the choices

    @property
    def knobs(self) -> Difficulty:
        return difficulty(self.difficulty)

    def as_manifest(self) -> dict:
        """The config as dataset.json records it; the default world's record has no difficulty key.

        (So the default world's files, and the manifests of datasets generated before
        difficulties existed, stay what they were.)
        """
        record = json.loads(json.dumps(asdict(self)))  # tuples as lists, as they come back from JSON
        if self.difficulty == DEFAULT.name:
            del record["difficulty"]
        return record

    def houses(self, split: str) -> int:
        base = {"train": self.train_houses, "val_unseen": self.val_unseen_houses, "test": self.test_houses}[split]
        return max(1, int(math.ceil(base * self.scale)))


def house_rng(seed: int, split: str, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of one house (or of the appearance); ``stream`` != 0 gives a difficulty its own."""
    entropy = [seed, _STREAM[split], index] + ([stream] if stream else [])
    return np.random.default_rng(np.random.SeedSequence(entropy))


def connectivity_records(house: House) -> list[ViewpointRecord]:
    """The house's graph as Matterport3D connectivity records (identity rotation)."""
    count = len(house.viewpoints)
    unobstructed = np.zeros((count, count), dtype=bool)
    for a, b in house.edges:
        unobstructed[a, b] = unobstructed[b, a] = True
    room = np.array([v.room_id for v in house.viewpoints])
    see_through = {(d.room_a, d.room_b) for d in house.doors if d.see_through}
    see_through |= {(b, a) for a, b in see_through}
    linked = np.array([[(ra, rb) in see_through for rb in range(len(house.rooms))] for ra in range(len(house.rooms))])
    visible = (room[:, None] == room[None, :]) | linked[room[:, None], room[None, :]] | unobstructed
    np.fill_diagonal(visible, False)
    records = []
    for i, vp in enumerate(house.viewpoints):
        pose = (1.0, 0.0, 0.0, vp.x, 0.0, 1.0, 0.0, vp.y, 0.0, 0.0, 1.0, vp.z, 0.0, 0.0, 0.0, 1.0)
        floor_z = house.rooms[vp.room_id].floor * FLOOR_HEIGHT
        height = CAMERA_HEIGHT if abs(vp.z - floor_z - CAMERA_HEIGHT) < 1e-6 else vp.z - floor_z
        records.append(
            ViewpointRecord(vp.vid, pose, True, tuple(unobstructed[i].tolist()), tuple(visible[i].tolist()), height)
        )
    return records


def distinctive_objects(house: House) -> list[tuple[str, ...]]:
    """Per room: its objects that no other room of its type has (empty when its type is unique)."""
    out = []
    for room in house.rooms:
        same = [r for r in house.rooms if r.room_type == room.room_type and r is not room]
        others = {o.name for r in same for o in r.objects}
        out.append(tuple(dict.fromkeys(o.name for o in room.objects if o.name not in others)) if same else ())
    return out


def landmark_goals(house: House) -> set[str]:
    """Viewpoints that are their room's nearest to an object that is also their own nearest one.

    "Stop by the X" then picks out exactly one viewpoint: the hard world's goals.
    """
    goals = set()
    for room in house.rooms:
        floor_z = room.floor * FLOOR_HEIGHT + CAMERA_HEIGHT
        vps = [v for v in house.viewpoints if v.room_id == room.room_id and abs(v.z - floor_z) < 1e-6]
        if not vps or not room.objects:
            continue
        dist = np.array([[math.hypot(o.x - v.x, o.y - v.y) for o in room.objects] for v in vps])
        for k, v in enumerate(vps):
            nearest = int(np.argmin(dist[k]))
            if dist[k, nearest] <= NEARBY_RADIUS and int(np.argmin(dist[:, nearest])) == k:
                goals.add(v.vid)
    return goals


def path_facts(house: House, path: list[str], start_heading: float) -> PathFacts:
    """What an annotator walking ``path`` could say about it."""
    index = {v.vid: i for i, v in enumerate(house.viewpoints)}
    distinctive = distinctive_objects(house)
    steps = []
    heading = start_heading
    first_turn = 0.0
    for k, vid in enumerate(path):
        vp = house.viewpoints[index[vid]]
        room = house.rooms[vp.room_id]
        turn = climb = 0.0
        through_door = False
        if k > 0:
            prev = house.viewpoints[index[path[k - 1]]]
            new_heading = float(heading_between(prev.position, vp.position))
            turn = float(wrap_angle(new_heading - heading))
            if k == 1:
                first_turn = turn
            heading = new_heading
            climb = vp.z - prev.z
            through_door = prev.room_id != vp.room_id and abs(climb) < 1e-6
        near = sorted((math.hypot(o.x - vp.x, o.y - vp.y), o.name) for o in room.objects)
        nearby = tuple(dict.fromkeys(name for d, name in near if d <= NEARBY_RADIUS))
        objects = tuple(dict.fromkeys(o.name for o in room.objects))
        unique = distinctive[room.room_id]
        steps.append(
            StepFacts(vid, room.room_id, room.room_type, room.floor, turn, climb, through_door, nearby, objects, unique)
        )
    return PathFacts(tuple(steps), first_turn)


def sample_paths(
    scan: Scan,
    rng: np.random.Generator,
    count: int,
    cfg: SyntheticConfig,
    taken: set[tuple[str, str]],
    goal_mask: np.ndarray | None = None,
) -> Iterator[list[str]]:
    """Up to ``count`` shortest paths between new start/goal pairs, hop counts drawn from ``hop_weights``.

    ``goal_mask`` (per viewpoint of ``scan``) restricts where paths may end.
    """
    dist = scan.distances
    weights = np.asarray(cfg.hop_weights, dtype=float)
    made = 0
    for _ in range(count * 100):
        if made == count:
            return
        want = cfg.min_hops + int(rng.choice(len(weights), p=weights / weights.sum()))
        start = int(rng.integers(len(scan.viewpoints)))
        allowed = (dist[start] >= cfg.min_distance) & (dist[start] <= cfg.max_distance)
        goals = np.nonzero(allowed if goal_mask is None else allowed & goal_mask)[0]
        if len(goals) == 0:
            continue
        goal = int(rng.choice(goals))
        pair = (scan.viewpoints[start], scan.viewpoints[goal])
        if pair in taken:
            continue
        path = scan.shortest_path(*pair)
        if len(path) - 1 == want:
            taken.add(pair)
            made += 1
            yield path


PATHS_PER_HOUSE_LIMIT = 1000  # path ids are (stream * 10_000 + house) * 1000 + k


def house_episodes(
    house: House,
    scan: Scan,
    rng: np.random.Generator,
    split: str,
    index: int,
    cfg: SyntheticConfig,
    tally: dict[str, Counter[str]] | None = None,
) -> Iterator[tuple[str, Episode]]:
    """(split, episode) for each path sampled in house ``index`` of ``split``; train houses also give val_seen.

    ``tally`` collects, per target split, the instruction phenomena of a non-default difficulty.
    """
    knobs = cfg.knobs
    goal_mask = None
    if knobs.landmark_goals:
        goals = landmark_goals(house)
        goal_mask = np.array([vid in goals for vid in scan.viewpoints])
    taken: set[tuple[str, str]] = set()
    path_id = (_STREAM[split] * 10_000 + index) * PATHS_PER_HOUSE_LIMIT
    plan = (
        [("train", cfg.train_paths_per_house), ("val_seen", cfg.val_seen_paths_per_house)]
        if split == "train"
        else [(split, cfg.eval_paths_per_house)]
    )
    for target, count in plan:
        counter = tally.setdefault(target, Counter()) if tally is not None else None
        for path in sample_paths(scan, rng, count, cfg, taken, goal_mask):
            heading = float(rng.uniform(0, 2 * math.pi))
            facts = path_facts(house, path, heading)
            texts = tuple(generate_instructions(facts, rng, cfg.instructions_per_path, knobs, counter))
            yield target, Episode(path_id, house.scan, tuple(path), round(heading, 4), scan.path_length(path), texts)
            path_id += 1


def generate(
    out: Path, cfg: SyntheticConfig = SyntheticConfig(), progress: bool = True, splits: Sequence[str] = SPLITS
) -> dict:
    """Write the benchmark (all splits, or only ``splits``) under ``out``; returns its manifest.

    A split's houses, paths, instructions and path ids do not depend on which other splits
    are generated, so ``splits=("val_unseen",)`` writes exactly the full benchmark's val_unseen.
    """
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise ValueError(f"unknown split(s) {unknown}; choose from {SPLITS}")
    if max(cfg.train_paths_per_house + cfg.val_seen_paths_per_house, cfg.eval_paths_per_house) >= PATHS_PER_HOUSE_LIMIT:
        raise ValueError(f"at most {PATHS_PER_HOUSE_LIMIT - 1} paths per house")
    out = Path(out)
    (out / "connectivity").mkdir(parents=True, exist_ok=True)
    knobs = cfg.knobs
    appearance = Appearance.create(house_rng(cfg.seed, "appearance", 0, knobs.stream), cfg.dim)
    tally: dict[str, Counter[str]] = {}
    episodes: dict[str, list[Episode]] = {s: [] for s in SPLITS}
    scans: list[str] = []
    house_splits = [
        h for h in ("train", "val_unseen", "test") if h in splits or (h == "train" and "val_seen" in splits)
    ]  # val_seen lives in train houses
    jobs = [(split, i) for split in house_splits for i in range(cfg.houses(split))]

    def feature_items() -> Iterator[tuple[str, str, np.ndarray]]:
        for split, i in tqdm(jobs, desc="generating houses", unit="house", disable=not progress):
            rng = house_rng(cfg.seed, split, i, knobs.stream)
            house = generate_house(rng, knobs)
            records = connectivity_records(house)
            formats.write_connectivity(out / "connectivity" / f"{house.scan}_connectivity.json", records)
            scans.append(house.scan)
            scan = Scan.from_records(house.scan, records)
            if not np.isfinite(scan.distances).all():
                raise RuntimeError(f"generated house {house.scan} ({split} #{i}) is not connected")
            for target, episode in house_episodes(house, scan, rng, split, i, cfg, tally):
                if target in splits:  # the rng is drawn either way, so other splits stay the same
                    episodes[target].append(episode)
            for vid, feats in render_house(house, appearance, rng, knobs).items():
                yield house.scan, vid, feats

    write_features_tsv(out / "features.tsv", feature_items())  # atomic: there only once every house is written
    (out / "connectivity" / "scans.txt").write_text("".join(f"{s}\n" for s in scans))
    for split in splits:
        formats.write_episodes(out / f"R2R_{split}.json", episodes[split])
    manifest = {
        "generator_version": GENERATOR_VERSION,
        "config": cfg.as_manifest(),
        "splits": list(splits),
        "scans": len(scans),
        "episodes": {s: len(episodes[s]) for s in splits},
        "instructions": {s: sum(len(x.instructions) for x in episodes[s]) for s in splits},
    }
    if knobs != DEFAULT:  # what the world is: its knobs, and how often each phenomenon occurred
        manifest["difficulty"] = knobs.as_dict()
        manifest["phenomena"] = {s: phenomenon_rates(tally.get(s, Counter())) for s in splits}
    (out / "dataset.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def phenomenon_rates(tally: Counter[str]) -> dict[str, dict[str, float]]:
    """Per phenomenon: how often it occurred, out of how many chances, and the rate."""
    out = {}
    for key in sorted(tally):
        if key.endswith("_opportunities"):
            event, chances = key[: -len("_opportunities")], tally[key]
            out[event] = {"count": tally[event], "opportunities": chances, "rate": round(tally[event] / chances, 4)}
    return out


def is_generated(out: Path, cfg: SyntheticConfig) -> bool:
    """True when ``out`` holds a complete benchmark made with the same generator, config and difficulty knobs."""
    try:
        manifest = json.loads((Path(out) / "dataset.json").read_text())
    except (OSError, ValueError):
        return False
    knobs = None if cfg.knobs == DEFAULT else cfg.knobs.as_dict()
    same = manifest.get("generator_version") == GENERATOR_VERSION and manifest.get("config") == cfg.as_manifest()
    complete = all((Path(out) / name).is_file() for name in ("features.tsv", *(f"R2R_{s}.json" for s in SPLITS)))
    return complete and same and manifest.get("difficulty") == knobs
