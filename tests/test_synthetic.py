"""The synthetic benchmark: determinism, the R2R file formats, calibration, rendering."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from graph_sim import formats, metrics
from graph_sim.baselines import oracle_submission, random_submission
from graph_sim.features import FeatureStore
from graph_sim.synthetic.concepts import ROOM_TYPES
from graph_sim.synthetic.generate import SPLITS, SyntheticConfig, generate, house_rng, is_generated
from graph_sim.synthetic.house import generate_house
from graph_sim.synthetic.render import CONCEPT_INDEX, concept_activations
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
