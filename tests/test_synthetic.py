"""The synthetic benchmark: determinism, the R2R file formats, calibration, rendering."""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from graph_sim import formats, metrics
from graph_sim.baselines import oracle_submission, random_submission
from graph_sim.cli import main as cli_main
from graph_sim.features import FeatureStore
from graph_sim.synthetic.concepts import ROOM_TYPES
from graph_sim.synthetic.difficulty import HARD
from graph_sim.synthetic.generate import (
    SPLITS,
    SyntheticConfig,
    distinctive_objects,
    generate,
    house_rng,
    is_generated,
    landmark_goals,
)
from graph_sim.synthetic.house import generate_house
from graph_sim.synthetic.render import CONCEPT_INDEX, concept_activations
from graph_sim.synthetic.wording import OBJECT_SYNONYMS
from graph_sim.world import World, heading_between

# Small enough to generate in about a second, large enough for calibration figures.
SMALL = SyntheticConfig(
    seed=7, scale=0.06, dim=16, train_paths_per_house=12, val_seen_paths_per_house=4, eval_paths_per_house=30
)


def _digest(directory: Path) -> dict[str, str]:
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic")
    generate(out, SMALL, progress=False)
    return out


def test_same_seed_same_bytes(small, tmp_path):
    generate(tmp_path, SMALL, progress=False)
    assert _digest(tmp_path) == _digest(small)


def test_other_seed_other_world(small, tmp_path):
    generate(tmp_path, SyntheticConfig(**{**SMALL.__dict__, "seed": 8}), progress=False)
    assert (tmp_path / "connectivity" / "scans.txt").read_text() != (small / "connectivity" / "scans.txt").read_text()


def test_larger_scale_keeps_the_smaller_houses():
    cfg = SyntheticConfig(seed=3)
    assert generate_house(house_rng(cfg.seed, "train", 0)).scan == generate_house(house_rng(3, "train", 0)).scan
    assert SyntheticConfig(scale=2.0).houses("train") == 2 * SyntheticConfig().houses("train")


def test_files_load_with_the_standard_loaders(small):
    assert is_generated(small, SMALL)
    assert not is_generated(small, SyntheticConfig(seed=99))
    world = World.from_connectivity_dir(small / "connectivity", cache_dir=None)
    with FeatureStore(small / "features.tsv") as store:
        assert store.dim == SMALL.dim
        assert len(store) == world.viewpoint_count
        for name in world:
            scan = world[name]
            assert np.isfinite(scan.distances).all(), f"{name} is not connected"
            assert store.get(name, scan.viewpoints[0]).shape == (36, SMALL.dim)
    for split in SPLITS:
        episodes = formats.load_episodes(small / f"R2R_{split}.json")
        assert episodes, split
        for ep in episodes:
            assert len(ep.instructions) == 3 and len(set(ep.instructions)) == 3
            assert math.isclose(world[ep.scan].path_length(ep.path), ep.distance, abs_tol=1e-9)


def test_splits_are_disjoint_like_r2r(small):
    by_split = {s: formats.load_episodes(small / f"R2R_{s}.json") for s in SPLITS}
    scans = {s: {e.scan for e in eps} for s, eps in by_split.items()}
    assert scans["val_seen"] <= scans["train"]
    assert not scans["val_unseen"] & scans["train"] and not scans["test"] & scans["train"]
    assert not scans["val_unseen"] & scans["test"]
    pairs = {s: {(e.path[0], e.path[-1]) for e in eps} for s, eps in by_split.items()}
    assert not pairs["train"] & pairs["val_seen"], "val_seen must be new paths in training houses"


def test_calibration_path_shape_oracle_and_random(small):
    episodes = formats.load_episodes(small / "R2R_train.json") + formats.load_episodes(small / "R2R_val_unseen.json")
    hops = np.array([len(e.path) - 1 for e in episodes])
    assert hops.min() >= 4 and hops.max() <= 7
    assert 8.0 <= np.mean([e.distance for e in episodes]) <= 13.0  # R2R averages ~10 m
    val_unseen = formats.load_episodes(small / "R2R_val_unseen.json")
    world = World.from_connectivity_dir(small / "connectivity", sorted({e.scan for e in val_unseen}), cache_dir=None)
    items = formats.expand_instructions(val_unseen)
    refs = {e.instr_id: e.path for e in items}
    scan_of = {e.instr_id: e.scan for e in items}

    def score(trajectories):
        result = metrics.evaluate_trajectories(
            {k: [s[0] for s in t] for k, t in trajectories.items()}, refs, world.distance_fn, scan_of
        )
        return metrics.aggregate(list(result.values()))

    assert score(oracle_submission(world, items))["success"] == 1.0
    random_sr = np.mean([score(random_submission(world, items, seed=s))["success"] for s in range(3)])
    assert random_sr <= 0.20


def _house_with(predicate, limit=200):
    for seed in range(limit):
        house = generate_house(np.random.default_rng(seed))
        found = predicate(house)
        if found is not None:
            return house, found
    pytest.fail("no generated house has the wanted feature")


def test_an_object_is_seen_in_the_view_that_faces_it():
    def find(house):
        for i, vp in enumerate(house.viewpoints):
            room = house.rooms[vp.room_id]
            for obj in room.objects:
                d = math.hypot(obj.x - vp.x, obj.y - vp.y)
                if 1.5 < d < 3.0 and abs(obj.height - 0.9) < 0.5:
                    return i, obj
        return None

    house, (i, obj) = _house_with(find)
    vp = house.viewpoints[i]
    act = concept_activations(house, i)[:, CONCEPT_INDEX[obj.name]]
    facing = int(round(heading_between(vp.position, (obj.x, obj.y, vp.z)) / (math.pi / 6))) % 12
    level = 12 + facing  # the level row
    opposite = 12 + (facing + 6) % 12
    assert act[level] > 0.1
    assert act[opposite] < act[level]


def test_closed_doors_hide_the_room_beyond_and_open_ones_show_it():
    def find(house, open_door):
        for door in house.doors:
            if door.see_through != open_door or door.vertical_wall:
                continue
            hall, other = house.rooms[door.room_a], house.rooms[door.room_b]
            if other.room_type in (hall.room_type, "landing"):
                continue
            if any(
                r.room_type == other.room_type
                for r in house.rooms
                if r.floor == hall.floor and r.room_id in (d.room_a for d in house.doors if d.room_b == hall.room_id)
            ):
                continue  # another door of the hallway leads to the same room type
            for i, vp in enumerate(house.viewpoints):
                if vp.room_id == hall.room_id and math.hypot(door.x - vp.x, door.y - vp.y) < 2.5:
                    return i, other.room_type
        return None

    house, (i, room_type) = _house_with(lambda h: find(h, open_door=True))
    assert concept_activations(house, i)[:, CONCEPT_INDEX[room_type]].max() > 0
    house, (i, room_type) = _house_with(lambda h: find(h, open_door=False))
    here = house.rooms[house.viewpoints[i].room_id].room_type
    visible_types = {t for t in ROOM_TYPES if concept_activations(house, i)[:, CONCEPT_INDEX[t]].max() > 0}
    assert here in visible_types
    others_open = {
        house.rooms[d.room_a if d.room_b == house.viewpoints[i].room_id else d.room_b].room_type
        for d in house.doors
        if d.see_through and house.viewpoints[i].room_id in (d.room_a, d.room_b)
    }
    if room_type not in others_open:
        assert room_type not in visible_types


def test_stairs_join_floors_with_a_climb():
    house, _ = _house_with(lambda h: True if h.floors > 1 else None)
    floors_by_z = {round(v.z, 3) for v in house.viewpoints}
    assert len(floors_by_z) >= 3  # two floors plus the mid-flight viewpoint
    landing = next(r for r in house.rooms if r.room_type == "landing" and r.floor == 0)
    i = next(k for k, v in enumerate(house.viewpoints) if v.room_id == landing.room_id)
    assert concept_activations(house, i)[:, CONCEPT_INDEX["stairs up"]].max() > 0


def test_one_split_alone_equals_that_split_of_the_whole(small, tmp_path):
    manifest = generate(tmp_path, SMALL, progress=False, splits=("val_unseen",))
    assert manifest["splits"] == ["val_unseen"] and not (tmp_path / "R2R_train.json").exists()
    assert not is_generated(tmp_path, SMALL)  # a partial benchmark is not the default world
    assert (tmp_path / "R2R_val_unseen.json").read_bytes() == (small / "R2R_val_unseen.json").read_bytes()
    with FeatureStore(tmp_path / "features.tsv") as part, FeatureStore(small / "features.tsv") as whole:
        for key in part.keys():
            np.testing.assert_array_equal(part.get(*key), whole.get(*key))
    with pytest.raises(ValueError, match="unknown split"):
        generate(tmp_path / "x", SMALL, progress=False, splits=("nope",))


# --- The default world is pinned; the hard world ---------------------------------------------

# sha256 over "<file>:<sha256>" lines of SMALL's files, from the generator before difficulties
# existed: the default world (and so the shipped checkpoint's data) must not change.
SMALL_DIGEST = "f8459cdda03d8d3de19f26f7ea4763c62821ece848b17c6ab3a78f63f66eaa72"
SMALL_HARD = SyntheticConfig(**{**SMALL.__dict__, "difficulty": "hard"})


def _world_digest(directory: Path) -> str:
    lines = "".join(f"{name}:{digest}\n" for name, digest in _digest(directory).items())
    return hashlib.sha256(lines.encode()).hexdigest()


@pytest.fixture(scope="module")
def small_hard(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic_hard")
    generate(out, SMALL_HARD, progress=False)
    return out


def test_default_world_is_byte_identical_to_the_pinned_one(small):
    assert _world_digest(small) == SMALL_DIGEST
    manifest = json.loads((small / "dataset.json").read_text())
    assert "difficulty" not in manifest["config"] and "difficulty" not in manifest


def test_hard_world_is_reproducible_and_its_own(small, small_hard, tmp_path):
    generate(tmp_path, SMALL_HARD, progress=False)
    assert _digest(tmp_path) == _digest(small_hard)
    scans = (small_hard / "connectivity" / "scans.txt").read_text().split()
    assert not set(scans) & set((small / "connectivity" / "scans.txt").read_text().split())
    manifest = json.loads((small_hard / "dataset.json").read_text())
    assert manifest["config"]["difficulty"] == "hard" and manifest["difficulty"] == HARD.as_dict()
    assert is_generated(small_hard, SMALL_HARD) and not is_generated(small_hard, SMALL)
    assert not is_generated(small, SMALL_HARD)
    stale = {**manifest, "difficulty": {**manifest["difficulty"], "p_side_slip": 0.5}}  # knobs changed since
    (tmp_path / "dataset.json").write_text(json.dumps(stale))
    assert not is_generated(tmp_path, SMALL_HARD)
    with pytest.raises(ValueError, match="unknown difficulty 'brutal'.*'default', 'hard'"):
        SyntheticConfig(difficulty="brutal")


def _binomial_ok(count: int, chances: int, p: float) -> bool:
    return chances > 0 and abs(count / chances - p) <= 4 * math.sqrt(p * (1 - p) / chances) + 0.01


def test_hard_instructions_show_each_phenomenon_at_its_rate(small, small_hard):
    manifest = json.loads((small_hard / "dataset.json").read_text())
    rates = {
        "landmark_only": HARD.p_landmark_only,
        "distinguished_room": HARD.p_distinguish_room,
        "skipped_move": HARD.p_skip_move,
        "merged_moves": HARD.p_merge_moves,
        "step_count": HARD.p_step_count,
        "count_off": HARD.p_count_off,
        "side_slip": HARD.p_side_slip,
    }
    seen = manifest["phenomena"]["train"]
    assert set(seen) == set(rates)
    for event, p in rates.items():
        assert _binomial_ok(seen[event]["count"], seen[event]["opportunities"], p), (event, seen[event])
        assert seen[event]["count"] > 0, event

    def texts(world: Path) -> list[str]:
        return [t.lower() for e in formats.load_episodes(world / "R2R_train.json") for t in e.instructions]

    def share(pattern: str, world: Path) -> float:
        return float(np.mean([bool(re.search(pattern, t)) for t in texts(world)]))

    turn_words = r"\b(left|right|around|u-turn)\b"
    assert share(turn_words, small_hard) < share(turn_words, small) - 0.15  # landmark-only clauses
    counts = r"\b(one step|(two|three|four|five|six|seven|eight) steps)\b"
    assert share(counts, small_hard) > 0.1 and share(counts, small) == 0.0
    assert share(r"\b(head for|make your way to|walk over to|approach) the\b", small_hard) > 0.2


def test_hard_goals_are_landmark_stops_and_rooms_differ_by_their_objects(small_hard):
    episodes = formats.load_episodes(small_hard / "R2R_val_unseen.json")
    house = generate_house(house_rng(SMALL_HARD.seed, "val_unseen", 0, HARD.stream), HARD)
    goals = landmark_goals(house)
    mine = [e for e in episodes if e.scan == house.scan]
    assert mine and all(e.path[-1] in goals for e in mine)
    by_vid = {v.vid: v for v in house.viewpoints}
    for episode in mine:
        goal = by_vid[episode.path[-1]]
        room = house.rooms[goal.room_id]
        nearest = min(room.objects, key=lambda o: math.hypot(o.x - goal.x, o.y - goal.y)).name
        words = OBJECT_SYNONYMS[nearest]
        for text in episode.instructions:  # "stop by the X" (or "stop there" right after "walk to the X")
            last = re.split(r"\. ", text.lower())[-1]
            assert any(w in last for w in words) or re.search(r"\b(it|there)\b", last), (nearest, text)
    rooms_by_type: dict[str, list] = {}
    for room in house.rooms:
        rooms_by_type.setdefault(room.room_type, []).append(room)
    repeated = [rs for rs in rooms_by_type.values() if len(rs) > 1]
    assert repeated
    for same in repeated:
        for room, distinct in zip(same, [distinctive_objects(house)[r.room_id] for r in same], strict=True):
            others = {o.name for r in same if r is not room for o in r.objects}
            assert set(distinct) == {o.name for o in room.objects} - others


def test_hard_doorways_show_the_furniture_of_the_room_beyond():
    def find(house):
        for door in house.doors:
            if not door.see_through or door.vertical_wall:
                continue
            hall, other = house.rooms[door.room_a], house.rooms[door.room_b]
            for obj in other.objects:
                for i, vp in enumerate(house.viewpoints):
                    if vp.room_id != hall.room_id or not 1.0 < math.hypot(door.x - vp.x, door.y - vp.y) < 3.0:
                        continue
                    to_door = np.arctan2(door.x - vp.x, door.y - vp.y)
                    to_obj = np.arctan2(obj.x - vp.x, obj.y - vp.y)
                    if abs((to_obj - to_door + np.pi) % (2 * np.pi) - np.pi) > 0.6:  # not in line with the door
                        names_here = {o.name for o in hall.objects}
                        if obj.name not in names_here:
                            return i, obj.name
        return None

    house, (i, name) = _house_with(find)
    assert concept_activations(house, i)[:, CONCEPT_INDEX[name]].max() == 0.0
    assert concept_activations(house, i, HARD)[:, CONCEPT_INDEX[name]].max() > 0.0


def _run(capsys: pytest.CaptureFixture[str], *argv) -> tuple[int, str]:
    code = cli_main([str(a) for a in argv])
    return code, capsys.readouterr().out


def test_cli_generate_hard_world_is_recorded_and_not_taken_for_the_default(capsys, tmp_path: Path) -> None:
    out_dir = tmp_path / "hard"
    base = ("generate", "--scale", "0.05", "--dim", "4", "--out", out_dir, "--quiet", "--if-absent")
    code, out = _run(capsys, *base, "--difficulty", "hard")
    assert code == 0 and "(hard world)" in out
    manifest = json.loads((out_dir / "dataset.json").read_text())
    assert manifest["config"]["difficulty"] == "hard" and manifest["difficulty"]["name"] == "hard"
    assert set(manifest["phenomena"]) == set(manifest["splits"])
    assert "already present" in _run(capsys, *base, "--difficulty", "hard")[1]
    code, out = _run(capsys, *base)  # the default world is another dataset
    assert code == 0 and "already present" not in out and "(hard world)" not in out
    assert "difficulty" not in json.loads((out_dir / "dataset.json").read_text())["config"]
