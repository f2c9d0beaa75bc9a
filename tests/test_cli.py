"""Tests for graph_sim.dataset, graph_sim.stats and the ``python -m graph_sim`` CLI.

Every test writes a tiny hand-made dataset into tmp_path (see tests/fixtures.py); the
graph cache and the default dataset directory are pointed into tmp_path too, so nothing
outside it is read or written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from fixtures import CORRIDOR, DEADEND, FEATURE_DIM, STAR, episode, make_world, write_dataset
from graph_sim import formats
from graph_sim.cli import build_parser, main
from graph_sim.dataset import (
    FEATURES_FILE,
    DatasetPaths,
    add_dataset_arguments,
    dataset_from_args,
    default_dataset_dir,
    split_file,
)
from graph_sim.features import FeatureStore
from graph_sim.stats import DISTANCE_TOLERANCE, check_episodes, format_report

# corridor: a0 -2- a1 -2- a2 -3- a3 -4- a4 -2.5- a5, ax excluded; deadend: b0 -2- b1, b2 alone
VAL_EPISODES = [
    episode(1, CORRIDOR, ("a0", "a1", "a2", "a3", "a4"), heading=0.3, instructions=("go north", "walk", "head on")),
    episode(2, CORRIDOR, ("a5", "a4", "a3", "a2", "a1"), heading=2.0),
    episode(3, DEADEND, ("b0", "b1"), heading=1.0, instructions=("turn around", "go back")),
]
VAL_INSTRUCTIONS = 6
TRAIN_EPISODES = [episode(10, CORRIDOR, ("a2", "a3"), heading=0.0)]


pytestmark = pytest.mark.usefixtures("isolated_dirs")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "ds", {"val_unseen": VAL_EPISODES, "train": TRAIN_EPISODES})


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def table_value(table: str, column: str) -> float:
    """The value in ``column`` of the single data row of a markdown metrics table."""
    lines = [line for line in table.splitlines() if line.startswith("|")]
    headers = [cell.strip() for cell in lines[0].strip("|").split("|")]
    values = [cell.strip() for cell in lines[2].strip("|").split("|")]
    assert len(lines) == 3, table
    return float(values[headers.index(column)])


# ---------------------------------------------------------------------------- dataset paths


def parse_dataset_args(*argv: str, default_split: str | None = "val_unseen") -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_dataset_arguments(parser, default_split=default_split)
    return parser.parse_args([str(a) for a in argv])


def test_default_dataset_dir_honours_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SELFMON_DATA_DIR", str(tmp_path / "here"))
    assert default_dataset_dir() == tmp_path / "here"
    monkeypatch.delenv("SELFMON_DATA_DIR")
    assert default_dataset_dir() == Path.home() / ".cache" / "selfmon_ros" / "synthetic"


def test_dataset_from_args_by_directory_and_split(dataset: Path) -> None:
    paths = dataset_from_args(parse_dataset_args("--dataset", dataset))
    assert paths == DatasetPaths(dataset / "connectivity", (dataset / "R2R_val_unseen.json",), dataset / FEATURES_FILE)
    paths = dataset_from_args(parse_dataset_args("--dataset", dataset, "--split", "train", "--split", "val_unseen"))
    assert paths.episodes == (split_file(dataset, "train"), split_file(dataset, "val_unseen"))
    assert split_file(dataset, "train") == dataset / "R2R_train.json"
    paths.check()
    assert [e.path_id for e in paths.load_episodes()] == [10, 1, 2, 3]


def test_dataset_from_args_by_files(dataset: Path, tmp_path: Path) -> None:
    episodes = dataset / "R2R_train.json"
    paths = dataset_from_args(parse_dataset_args("--connectivity", dataset / "connectivity", "--episodes", episodes))
    assert paths.connectivity == dataset / "connectivity" and paths.episodes == (episodes,)
    assert paths.features is None  # the (missing) default dataset has no features file
    explicit = dataset_from_args(
        parse_dataset_args(
            "--dataset",
            tmp_path,
            "--connectivity",
            dataset / "connectivity",
            "--episodes",
            episodes,
            "--features",
            dataset / FEATURES_FILE,
        )
    )
    assert explicit.features == dataset / FEATURES_FILE
    with explicit.open_features() as store:
        assert store.dim == FEATURE_DIM and (CORRIDOR, "a3") in store


def test_dataset_by_files_ignores_default_dataset_features(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = write_dataset(tmp_path / "other", {"train": [episode(5, STAR, ("n", "c", "s"))]}, scans=(STAR,))
    monkeypatch.setenv("SELFMON_DATA_DIR", str(other))
    paths = dataset_from_args(
        parse_dataset_args("--connectivity", dataset / "connectivity", "--episodes", dataset / "R2R_train.json")
    )
    assert paths.features is None


def test_dataset_without_features(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "bare", {"val_unseen": VAL_EPISODES}, with_features=False)
    paths = dataset_from_args(parse_dataset_args("--dataset", root))
    assert paths.features is None
    paths.check()
    with pytest.raises(FileNotFoundError, match="no features file"):
        paths.open_features()


def test_dataset_check_names_the_missing_file(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="R2R_nosuch.json"):
        DatasetPaths(dataset / "connectivity", (split_file(dataset, "nosuch"),), None).check()
    with pytest.raises(FileNotFoundError, match="connectivity directory not found: .*nowhere"):
        DatasetPaths(tmp_path / "nowhere", (), None).check()
    with pytest.raises(FileNotFoundError, match="features file not found: .*gone.tsv"):
        DatasetPaths(dataset / "connectivity", (), dataset / "gone.tsv").check()


def test_load_world_only_loads_scans_the_episodes_use(dataset: Path) -> None:
    paths = dataset_from_args(parse_dataset_args("--dataset", dataset, "--split", "train"))
    world = paths.load_world(paths.load_episodes())
    assert list(world) == [CORRIDOR]
    assert sorted(paths.load_world()) == [CORRIDOR, DEADEND]


# ---------------------------------------------------------------------------- stats


def test_check_episodes_clean_file(dataset: Path) -> None:
    world = make_world([CORRIDOR, DEADEND])
    stats = check_episodes(world, dataset / "R2R_val_unseen.json", VAL_EPISODES)
    assert (stats.episodes, stats.instructions, stats.scans) == (3, VAL_INSTRUCTIONS, 2)
    assert stats.mean_hops == pytest.approx((4 + 4 + 1) / 3)
    assert stats.mean_distance == pytest.approx((11.0 + 11.5 + 2.0) / 3)
    assert not (stats.distance_mismatches or stats.broken_paths or stats.excluded_viewpoints or stats.unknown)


def test_check_episodes_finds_every_kind_of_problem(tmp_path: Path) -> None:
    world = make_world([CORRIDOR, DEADEND])
    bad = [
        episode(1, CORRIDOR, ("a0", "a1"), distance=2.0 + DISTANCE_TOLERANCE * 0.9),  # rounding: fine
        episode(2, CORRIDOR, ("a0", "a1", "a2"), distance=4.5),  # mismatch
        episode(3, CORRIDOR, ("a0", "a2"), distance=4.0),  # a0, a2 are not neighbours
        episode(4, CORRIDOR, ("a1", "ax"), distance=1.0),  # excluded viewpoint
        episode(5, CORRIDOR, ("a0", "zz"), distance=1.0),  # unknown viewpoint
        episode(6, "nowhere", ("a0", "a1"), distance=2.0),  # unknown scan
    ]
    stats = check_episodes(world, tmp_path / "R2R_bad.json", bad)
    assert len(stats.distance_mismatches) == 1 and stats.distance_mismatches[0].startswith("path_id 2:")
    assert "4.5" in stats.distance_mismatches[0] and "4.0000" in stats.distance_mismatches[0]
    assert len(stats.broken_paths) == 1 and stats.broken_paths[0].startswith("path_id 3:")
    assert stats.excluded_viewpoints == ["path_id 4: ax"]
    assert stats.unknown == ["path_id 5: viewpoint zz", "path_id 6: scan nowhere"]
    assert stats.mean_hops == pytest.approx(1.5)  # only the two checkable paths


def test_format_report_counts(dataset: Path) -> None:
    world = make_world([CORRIDOR, DEADEND])
    stats = check_episodes(world, dataset / "R2R_val_unseen.json", VAL_EPISODES)
    report = format_report(world, 10, [stats])
    assert "scans:       2" in report
    assert "viewpoints:  10 (9 included, 1 excluded)" in report
    assert "edges:       6 undirected" in report
    assert "episodes 3, instructions 6, scans 2, mean hops 3.00, mean path length 8.17 m" in report
    assert "yes, all 3 checked" in report and "-> OK" in report


def test_cli_stats_clean_dataset(capsys, dataset: Path) -> None:
    code, out, _ = run(capsys, "stats", "--dataset", dataset)
    assert code == 0
    assert "viewpoints:  10 (9 included, 1 excluded)" in out and "edges:       6" in out
    # with no --split, every split file beside the graphs is checked
    assert "R2R_train.json:" in out and "R2R_val_unseen.json:" in out
    assert "PROBLEMS" not in out and out.count("-> OK") == 2


def test_cli_stats_flags_problems(capsys, dataset: Path) -> None:
    bad = [
        episode(20, CORRIDOR, ("a0", "a1", "a2"), distance=5.0),
        episode(21, CORRIDOR, ("a0", "a2"), distance=4.0),
        episode(22, CORRIDOR, ("a1", "ax"), distance=1.0),
    ]
    formats.write_episodes(dataset / "R2R_bad.json", bad)
    code, out, _ = run(capsys, "stats", "--dataset", dataset, "--split", "bad")
    assert code == 1
    assert "R2R_bad.json:" in out and "R2R_train.json" not in out
    assert "NO, 1 of 1 checked" in out
    assert "broken paths 1, excluded viewpoints used 1, unknown scans/viewpoints 0  -> PROBLEMS" in out
    assert "path_id 20: distance 5.0 but path length 4.0000" in out
    assert "path_id 22: ax" in out


def test_cli_stats_explicit_episode_file(capsys, dataset: Path) -> None:
    code, out, _ = run(
        capsys, "stats", "--connectivity", dataset / "connectivity", "--episodes", dataset / "R2R_train.json"
    )
    assert code == 0 and "R2R_train.json:" in out and "R2R_val_unseen" not in out


def test_cli_stats_connectivity_only_ignores_default_dataset(
    capsys, dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = write_dataset(tmp_path / "other", {"train": [episode(5, STAR, ("n", "c", "s"))]}, scans=(STAR,))
    monkeypatch.setenv("SELFMON_DATA_DIR", str(other))
    code, out, _ = run(capsys, "stats", "--connectivity", dataset / "connectivity")
    assert str(other) not in out and "path_id 5" not in out
    assert code == 0


def test_cli_stats_missing_dataset(capsys, tmp_path: Path) -> None:
    code, out, err = run(capsys, "stats", "--dataset", tmp_path / "absent")
    assert code == 2 and out == ""
    assert "graph_sim stats: error:" in err and str(tmp_path / "absent" / "connectivity") in err


# ---------------------------------------------------------------------------- baselines + eval


def test_cli_oracle_writes_a_valid_submission_that_scores_perfectly(capsys, dataset: Path, tmp_path: Path) -> None:
    out_file = tmp_path / "oracle.json"
    code, out, _ = run(capsys, "oracle", "--dataset", dataset, "--out", out_file)
    assert code == 0 and f"wrote {VAL_INSTRUCTIONS} oracle trajectories to {out_file}" in out
    submission = formats.load_submission(out_file)
    assert sorted(submission) == ["1_0", "1_1", "1_2", "2_0", "3_0", "3_1"]
    assert [step[0] for step in submission["1_2"]] == ["a0", "a1", "a2", "a3", "a4"]
    assert submission["3_0"][0] == ("b0", 1.0, 0.0)

    per_episode = tmp_path / "per_episode.json"
    code, out, _ = run(capsys, "eval", out_file, "--dataset", dataset, "--per-episode", per_episode)
    assert code == 0
    for column in ("NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS", "TL", "Steps", "Episodes"):
        assert f" {column} " in out.splitlines()[0]
    assert "| oracle |" in out
    assert table_value(out, "SR") == 1.0 and table_value(out, "SPL") == 1.0 and table_value(out, "NE") == 0.0
    assert table_value(out, "Episodes") == VAL_INSTRUCTIONS
    assert table_value(out, "TL") == pytest.approx((3 * 11.0 + 11.5 + 2 * 2.0) / 6, abs=0.005)
    detail = json.loads(per_episode.read_text())
    assert sorted(detail) == sorted(submission)
    assert all(m["success"] == 1.0 and m["nav_error"] == 0.0 for m in detail.values())


def test_cli_eval_partial_success_and_name(capsys, dataset: Path, tmp_path: Path) -> None:
    # oracle everywhere except 1_0, which never leaves its start, 11 m from the goal
    world = make_world([CORRIDOR, DEADEND])
    trajectories = {
        instr.instr_id: [(v, 0.0, 0.0) for v in world[instr.scan].shortest_path(instr.path[0], instr.path[-1])]
        for instr in formats.expand_instructions(VAL_EPISODES)
    }
    trajectories["1_0"] = [("a0", 0.3, 0.0), ("a0", 1.0, 0.0)]
    submission = tmp_path / "mixed.json"
    formats.write_submission(submission, trajectories)
    code, out, _ = run(capsys, "eval", submission, "--dataset", dataset, "--name", "mine")
    assert code == 0 and "| mine |" in out
    assert table_value(out, "SR") == pytest.approx(5 / 6, abs=5e-4)
    assert table_value(out, "OSR") == pytest.approx(5 / 6, abs=5e-4)
    assert table_value(out, "NE") == pytest.approx(11.0 / 6, abs=0.005)


def test_cli_eval_missing_episodes(capsys, dataset: Path, tmp_path: Path) -> None:
    submission = tmp_path / "one.json"
    formats.write_submission(submission, {"3_1": [("b0", 0.0, 0.0), ("b1", 3.14, 0.0)]})
    code, _, err = run(capsys, "eval", submission, "--dataset", dataset)
    assert code == 2 and "5 of 6 reference episodes have no trajectory" in err
    code, out, _ = run(capsys, "eval", submission, "--dataset", dataset, "--allow-missing")
    assert code == 0 and table_value(out, "Episodes") == 1 and table_value(out, "SR") == 1.0


def test_cli_eval_unknown_instruction(capsys, dataset: Path, tmp_path: Path) -> None:
    submission = tmp_path / "stray.json"
    formats.write_submission(submission, {"99_0": [("a0", 0.0, 0.0)]})
    code, _, err = run(capsys, "eval", submission, "--dataset", dataset, "--allow-missing")
    assert code == 2 and "99_0" in err


def test_cli_eval_missing_submission_file(capsys, dataset: Path, tmp_path: Path) -> None:
    missing = tmp_path / "not_there.json"
    code, out, err = run(capsys, "eval", missing, "--dataset", dataset)
    assert code == 2 and out == ""
    assert err.startswith("graph_sim eval: error:") and str(missing) in err


def test_cli_missing_split_file(capsys, dataset: Path, tmp_path: Path) -> None:
    code, _, err = run(capsys, "random", "--dataset", dataset, "--split", "nosuch", "--out", tmp_path / "r.json")
    assert code == 2 and str(dataset / "R2R_nosuch.json") in err
    assert not (tmp_path / "r.json").exists()


def test_cli_malformed_submission(capsys, dataset: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text('[{"instr_id": "1_0", "trajectory": []}]')
    code, _, err = run(capsys, "eval", broken, "--dataset", dataset)
    assert code == 2 and str(broken) in err and "trajectory" in err


def test_cli_random_writes_valid_deterministic_submissions(capsys, dataset: Path, tmp_path: Path) -> None:
    first, again, other = tmp_path / "r1.json", tmp_path / "r2.json", tmp_path / "r3.json"
    for path, seed in ((first, 5), (again, 5), (other, 6)):
        code, out, _ = run(
            capsys,
            "random",
            "--dataset",
            dataset,
            "--split",
            "val_unseen",
            "--split",
            "train",
            "--out",
            path,
            "--seed",
            seed,
        )
        assert code == 0 and f"wrote {VAL_INSTRUCTIONS + 1} random trajectories" in out
    submission = formats.load_submission(first)
    assert formats.load_submission(again) == submission
    assert formats.load_submission(other) != submission
    world = make_world([CORRIDOR, DEADEND])
    starts = {i.instr_id: i for i in formats.expand_instructions(TRAIN_EPISODES + VAL_EPISODES)}
    assert sorted(submission) == sorted(starts)
    for instr_id, trajectory in submission.items():
        scan = world[starts[instr_id].scan]
        assert trajectory[0][0] == starts[instr_id].path[0]
        viewpoints = [step[0] for step in trajectory]
        moves = [(a, b) for a, b in zip(viewpoints, viewpoints[1:], strict=False) if a != b]
        assert len(moves) == 5 and all(scan.is_neighbor(a, b) for a, b in moves)
    code, out, _ = run(capsys, "eval", first, "--dataset", dataset, "--split", "val_unseen", "--split", "train")
    assert code == 0 and table_value(out, "Episodes") == VAL_INSTRUCTIONS + 1
    assert table_value(out, "Steps") == 5.0


def test_cli_requires_a_command(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([])
    assert exit_info.value.code == 2
    capsys.readouterr()


# ---------------------------------------------------------------------------- generate


def test_cli_generate_tiny_benchmark_and_if_absent(capsys, tmp_path: Path) -> None:
    from graph_sim.synthetic.generate import SPLITS, SyntheticConfig

    out_dir = tmp_path / "synthetic"
    config = SyntheticConfig(seed=2, scale=0.05, dim=8)
    houses = sum(config.houses(split) for split in ("train", "val_unseen", "test"))
    args = ("generate", "--scale", "0.05", "--seed", "2", "--dim", "8", "--out", out_dir, "--quiet")
    code, out, _ = run(capsys, *args)
    assert code == 0 and f"wrote {houses} houses to {out_dir}" in out

    manifest = json.loads((out_dir / "dataset.json").read_text())
    assert manifest["scans"] == houses and manifest["config"]["dim"] == 8
    graphs = formats.load_connectivity_dir(out_dir / "connectivity")
    assert len(graphs) == houses
    for split in SPLITS:
        episodes = formats.load_episodes(out_dir / f"R2R_{split}.json")
        assert len(episodes) == manifest["episodes"][split]
        assert sum(len(e.instructions) for e in episodes) == manifest["instructions"][split]
        assert f"{split:<11} {len(episodes):5d} paths" in out
    with FeatureStore(out_dir / "features.tsv") as store:
        assert store.dim == 8 and len(store) == sum(len(records) for records in graphs.values())

    stamp = (out_dir / "dataset.json").stat().st_mtime_ns
    code, out, _ = run(capsys, *args, "--if-absent")
    assert code == 0 and "already present" in out
    assert (out_dir / "dataset.json").stat().st_mtime_ns == stamp

    # the generated data pass their own consistency checks, and the oracle solves them
    code, out, _ = run(capsys, "stats", "--dataset", out_dir)
    assert code == 0 and "PROBLEMS" not in out
    submission = tmp_path / "oracle.json"
    assert run(capsys, "oracle", "--dataset", out_dir, "--out", submission)[0] == 0
    code, out, _ = run(capsys, "eval", submission, "--dataset", out_dir)
    assert code == 0 and table_value(out, "SR") == 1.0


def test_cli_generate_if_absent_regenerates_for_another_config(capsys, tmp_path: Path) -> None:
    out_dir = tmp_path / "synthetic"
    base = ("generate", "--scale", "0.05", "--dim", "4", "--out", out_dir, "--quiet", "--if-absent")
    assert run(capsys, *base, "--seed", "0")[0] == 0
    code, out, _ = run(capsys, *base, "--seed", "1")
    assert code == 0 and "already present" not in out and "wrote" in out
    assert json.loads((out_dir / "dataset.json").read_text())["config"]["seed"] == 1
