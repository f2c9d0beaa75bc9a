"""Any R2R-format dataset by path: graph_sim's commands and agent training on named files.

The files are deliberately not laid out like an R2R download: graphs in ``a/`` (no
``scans.txt``), episodes in ``b/my_walks.json`` and ``b/other.json``, features in
``c/feats.tsv``. ``$SELFMON_DATA_DIR`` points at an empty directory, so nothing can come
from the default synthetic dataset.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from agent_data import graph_cache, one_torch_thread  # noqa: F401  (fixtures)
from fixtures import CORRIDOR, DEADEND, FEATURE_DIM, LAYOUTS, episode, layout_records, panorama
from graph_sim import formats
from graph_sim.cli import main as graph_sim_main
from graph_sim.features import write_features_tsv
from graph_sim.formats import InstructionEpisode
from selfmon_ros.agent.__main__ import main as agent_main
from selfmon_ros.agent.checkpoint import read_checkpoint
from selfmon_ros.agent.data import language_report
from selfmon_ros.agent.runlog import LOG_JSONL
from selfmon_ros.agent.train import BEST_CHECKPOINT, DATA_FACTS, LAST_CHECKPOINT
from selfmon_ros.agent.vocab import Vocabulary

TRAIN_WALKS = [
    episode(
        1, CORRIDOR, ["a0", "a1", "a2"], instructions=("Walk forward to the end of the hall.", "go straight ahead")
    ),
    episode(
        2,
        CORRIDOR,
        ["a2", "a3", "a4"],
        heading=1.57,
        instructions=("Turn right and walk past the sofa.", "go right, then straight"),
    ),
    episode(3, CORRIDOR, ["a3", "a4", "a5"], instructions=("Walk straight to the door.", "go ahead to the door")),
    episode(
        4,
        CORRIDOR,
        ["a5", "a4", "a3", "a2"],
        heading=3.14,
        instructions=("Turn around and go back to the hall.", "walk back, then left"),
    ),
    episode(5, CORRIDOR, ["a1", "a0"], heading=3.14, instructions=("Turn around and stop.",)),
    episode(
        6,
        CORRIDOR,
        ["a0", "a1", "a2", "a3"],
        instructions=("Walk forward, then turn right.", "go ahead and right", "straight then right"),
    ),
    episode(7, DEADEND, ["b0", "b1"], heading=3.14, instructions=("Turn around and walk forward.", "go back")),
    episode(8, DEADEND, ["b1", "b0"], instructions=("Walk straight ahead and stop.", "go ahead")),
]
OTHER_WALKS = [
    episode(
        11,
        CORRIDOR,
        ["a1", "a2", "a3"],
        instructions=("Walk to the crimson door, then turn right.", "go ahead then right"),
    ),
    episode(12, CORRIDOR, ["a4", "a5"], instructions=("Walk straight ahead.",)),
    episode(13, DEADEND, ["b0", "b1"], heading=3.14, instructions=("Turn around and walk forward.",)),
]


@dataclass(frozen=True)
class Files:
    connectivity: Path
    train: Path
    other: Path
    features: Path


@pytest.fixture(autouse=True)
def no_default_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The default dataset directory exists but is empty: only the named files can be read."""
    (tmp_path / "default-dataset").mkdir()
    monkeypatch.setenv("SELFMON_DATA_DIR", str(tmp_path / "default-dataset"))


@pytest.fixture
def files(tmp_path: Path) -> Files:
    connectivity = tmp_path / "a"
    connectivity.mkdir()
    for scan in (CORRIDOR, DEADEND):
        formats.write_connectivity(formats.connectivity_path(connectivity, scan), layout_records(scan))
    (tmp_path / "b").mkdir()
    formats.write_episodes(tmp_path / "b" / "my_walks.json", TRAIN_WALKS)
    formats.write_episodes(tmp_path / "b" / "other.json", OTHER_WALKS)
    (tmp_path / "c").mkdir()
    write_features_tsv(
        tmp_path / "c" / "feats.tsv",
        [(scan, v, panorama(scan, v)) for scan in (CORRIDOR, DEADEND) for v in LAYOUTS[scan][0]],
    )
    return Files(
        connectivity, tmp_path / "b" / "my_walks.json", tmp_path / "b" / "other.json", tmp_path / "c" / "feats.tsv"
    )


def instruction_count(episodes) -> int:
    return sum(len(e.instructions) for e in episodes)


# ---------------------------------------------------------------------------- graph_sim commands


def test_stats_by_path_prints_the_checks_of_each_file(files: Files, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        graph_sim_main(
            ["stats", "--connectivity", str(files.connectivity), "--episodes", str(files.train), str(files.other)]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "scans:       2" in out
    assert "viewpoints:  10 (9 included, 1 excluded)" in out  # ax of the corridor is excluded
    assert "edges:       6 undirected" in out
    for path, walks in ((files.train, TRAIN_WALKS), (files.other, OTHER_WALKS)):
        block = out.split(f"{path.name}:\n", 1)[1]
        assert block.startswith(f"  episodes {len(walks)}, instructions {instruction_count(walks)}, scans 2,")
        assert f"distance == reference path length: yes, all {len(walks)} checked" in block
        assert block.split("\n")[2].endswith("-> OK")


def test_stats_of_graphs_alone(files: Files, capsys: pytest.CaptureFixture[str]) -> None:
    assert graph_sim_main(["stats", "--connectivity", str(files.connectivity)]) == 0
    out = capsys.readouterr().out
    assert "scans:       2" in out and ".json:" not in out


def test_stats_reports_a_wrong_distance(files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "b" / "wrong_distance.json"
    formats.write_episodes(
        bad, [episode(21, CORRIDOR, ["a0", "a1"]), episode(22, CORRIDOR, ["a1", "a2", "a3"], distance=4.5)]
    )
    assert graph_sim_main(["stats", "--connectivity", str(files.connectivity), "--episodes", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "distance == reference path length: NO, 1 of 2 checked" in out
    assert "path_id 22: distance 4.5 but path length 5.0000" in out  # 2 m north, then 3 m east
    assert "-> PROBLEMS" in out and "path_id 21" not in out


def test_stats_reports_an_excluded_viewpoint(files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "b" / "uses_excluded.json"
    formats.write_episodes(bad, [episode(31, CORRIDOR, ["a0", "a1", "ax"], distance=3.0)])
    assert graph_sim_main(["stats", "--connectivity", str(files.connectivity), "--episodes", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "excluded viewpoints used 1" in out and "path_id 31: ax" in out and "-> PROBLEMS" in out


def test_random_oracle_and_eval_by_path(files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dataset = ["--connectivity", str(files.connectivity), "--episodes", str(files.train), str(files.other)]
    items = formats.expand_instructions(TRAIN_WALKS + OTHER_WALKS)
    random_file, oracle_file = tmp_path / "random.json", tmp_path / "oracle.json"
    assert graph_sim_main(["random", *dataset, "--out", str(random_file), "--seed", "1"]) == 0
    assert graph_sim_main(["oracle", *dataset, "--out", str(oracle_file)]) == 0
    for path in (random_file, oracle_file):
        submission = formats.load_submission(path)
        assert set(submission) == {e.instr_id for e in items}
        assert all(submission[e.instr_id][0][0] == e.path[0] for e in items)
    oracle = formats.load_submission(oracle_file)
    assert all([step[0] for step in oracle[e.instr_id]] == list(e.path) for e in items)

    capsys.readouterr()
    per_episode = tmp_path / "per_episode.json"
    assert graph_sim_main(["eval", str(oracle_file), *dataset, "--per-episode", str(per_episode)]) == 0
    assert "| oracle" in capsys.readouterr().out
    scores = json.loads(per_episode.read_text())
    assert set(scores) == {e.instr_id for e in items}
    assert all(s["success"] == 1.0 and s["nav_error"] == 0.0 for s in scores.values())
    assert graph_sim_main(["eval", str(random_file), *dataset]) == 0
    # Scored against one of the two files, the other file's trajectories have no reference.
    capsys.readouterr()
    assert (
        graph_sim_main(
            ["eval", str(oracle_file), "--connectivity", str(files.connectivity), "--episodes", str(files.other)]
        )
        == 2
    )
    assert "trajectories for instruction ids with no reference path: '1_0', '1_1'" in capsys.readouterr().err


def test_a_missing_episode_file_is_named(files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "b" / "nowhere.json"
    assert (
        graph_sim_main(
            [
                "oracle",
                "--connectivity",
                str(files.connectivity),
                "--episodes",
                str(missing),
                "--out",
                str(tmp_path / "o.json"),
            ]
        )
        == 2
    )
    assert f"episode file not found: {missing}" in capsys.readouterr().err


# ---------------------------------------------------------------------------- holdout


def test_holdout_splits_paths_without_overlap_and_keeps_instructions_together(
    files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "split"
    assert graph_sim_main(["holdout", str(files.train), "--paths", "3", "--out-dir", str(out), "--seed", "4"]) == 0
    held = formats.load_episodes(out / "my_walks_holdout.json")
    rest = formats.load_episodes(out / "my_walks_rest.json")
    assert len(held) == 3 and len(rest) == len(TRAIN_WALKS) - 3
    assert {e.path_id for e in held}.isdisjoint({e.path_id for e in rest})
    original = {e.path_id: e for e in TRAIN_WALKS}
    assert sorted(e.path_id for e in held + rest) == sorted(original)
    for e in held + rest:  # every instruction of a path went with it
        assert e == original[e.path_id]
    printed = capsys.readouterr().out
    assert f"my_walks_holdout.json: 3 paths, {instruction_count(held)} instructions" in printed


def test_holdout_is_deterministic_by_seed(files: Files, tmp_path: Path) -> None:
    def held_ids(seed: int, name: str) -> list[int]:
        out = tmp_path / name
        assert (
            graph_sim_main(["holdout", str(files.train), "--paths", "3", "--out-dir", str(out), "--seed", str(seed)])
            == 0
        )
        return [e.path_id for e in formats.load_episodes(out / "my_walks_holdout.json")]

    first = held_ids(7, "one")
    assert held_ids(7, "two") == first
    rest = [(tmp_path / name / "my_walks_rest.json").read_bytes() for name in ("one", "two")]
    assert rest[0] == rest[1]
    assert any(sorted(held_ids(seed, f"seed{seed}")) != sorted(first) for seed in range(5))


def test_holdout_by_scan_keeps_whole_houses_apart(
    files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "houses"
    scans = sorted({e.scan for e in TRAIN_WALKS})
    assert len(scans) >= 2
    assert graph_sim_main(["holdout", str(files.train), "--scans", "1", "--out-dir", str(out)]) == 0
    held = formats.load_episodes(out / "my_walks_holdout.json")
    rest = formats.load_episodes(out / "my_walks_rest.json")
    assert len({e.scan for e in held}) == 1 and {e.scan for e in held}.isdisjoint({e.scan for e in rest})
    assert sorted(e.path_id for e in held + rest) == sorted(e.path_id for e in TRAIN_WALKS)
    assert graph_sim_main(["holdout", str(files.train), "--scans", str(len(scans)), "--out-dir", str(out)]) == 2
    assert f"--scans must be between 1 and {len(scans) - 1}" in capsys.readouterr().err


@pytest.mark.parametrize("paths", ["0", "8", "-1"])
def test_holdout_refuses_a_bad_path_count(
    files: Files, tmp_path: Path, paths: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert graph_sim_main(["holdout", str(files.train), "--paths", paths, "--out-dir", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"--paths must be between 1 and 7 for {files.train} (8 paths), got {paths}" in err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------- training by path

TINY = [
    "--set",
    "iterations=2",
    "--set",
    "eval_every=2",
    "--set",
    "batch_size=4",
    "--set",
    "hidden=16",
    "--set",
    "word_embedding=8",
    "--set",
    "projected=16",
    "--set",
    "max_steps=4",
]


def train_args(files: Files, out: Path, *extra: str, feature_dim: int = 146) -> list[str]:
    return [
        "train",
        "--preset",
        "compact",
        "--connectivity",
        str(files.connectivity),
        "--train-episodes",
        str(files.train),
        "--val-episodes",
        f"held={files.other}",
        "--set",
        f"feature_dim={feature_dim}",
        *TINY,
        *extra,
        "--out",
        str(out),
        "--quiet",
    ]


def eval_args(files: Files, checkpoint: Path, out: Path, *extra: str) -> list[str]:
    """``eval`` of ``checkpoint`` on the held-out file by path, ``extra`` before ``--out``."""
    return [
        "eval",
        str(checkpoint),
        "--connectivity",
        str(files.connectivity),
        "--episodes",
        str(files.other),
        *extra,
        "--out",
        str(out),
    ]


def test_train_by_path_on_geometry_features_then_eval_with_the_checkpoints_source(
    files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert agent_main(train_args(files, out, "--feature-source", "geometry")) == 0
    assert (out / BEST_CHECKPOINT).is_file() and (out / LAST_CHECKPOINT).is_file()
    facts = json.loads((out / DATA_FACTS).read_text())
    assert facts["data"] == {
        "connectivity": str(files.connectivity),
        "train": [str(files.train)],
        "validation": {"held": [str(files.other)]},
        "feature_source": "geometry",
        "features": None,
        "select": "held",
    }
    assert facts["view_dim"] == 18 and facts["panoramas"] == 9  # every included viewpoint of both scans
    language = facts["language"]
    assert set(language) == {"train", "held"}
    assert language["train"]["instructions"] == instruction_count(TRAIN_WALKS)
    assert language["held"]["instructions"] == instruction_count(OTHER_WALKS)
    assert language["train"]["unknown_token_fraction"] == 0.0  # the vocabulary is the training words
    assert language["held"]["unknown_token_fraction"] > 0.0  # "crimson" was never seen in training
    rows = [json.loads(line) for line in (out / LOG_JSONL).read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [2] and rows[0]["held"]["episodes"] == instruction_count(OTHER_WALKS)
    best = read_checkpoint(out / BEST_CHECKPOINT)
    assert best.config.view_features == "geometry" and best.config.feature_dim == 146
    assert best.best["split"] == "held"

    evaluated = tmp_path / "eval"
    capsys.readouterr()
    assert agent_main(eval_args(files, out / BEST_CHECKPOINT, evaluated)) == 0
    scores = json.loads((evaluated / "metrics.json").read_text())
    assert set(scores) == {"other"}  # the split is named after the file
    assert scores["other"] == pytest.approx(rows[0]["held"])  # the same greedy decoding as in training
    assert formats.load_submission(evaluated / "other" / "greedy_submission.json").keys() == {
        e.instr_id for e in formats.expand_instructions(OTHER_WALKS)
    }
    # Naming another source overrides the checkpoint's, and the width check says what is wrong.
    other_source = eval_args(files, out / BEST_CHECKPOINT, tmp_path / "eval2", "--feature-source", "orientation")
    assert agent_main(other_source) == 2
    assert "(set feature_dim=128)" in capsys.readouterr().err


def test_train_by_path_on_a_features_file(files: Files, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert (
        agent_main(
            train_args(
                files, out, "--feature-source", "tsv", "--features", str(files.features), feature_dim=FEATURE_DIM + 128
            )
        )
        == 0
    )
    facts = json.loads((out / DATA_FACTS).read_text())
    assert facts["data"]["feature_source"] == "tsv" and facts["data"]["features"] == str(files.features)
    assert facts["view_dim"] == FEATURE_DIM
    assert read_checkpoint(out / BEST_CHECKPOINT).config.view_features == "tsv"


@pytest.mark.parametrize("case", ["no-validation", "unknown-select", "features-with-geometry", "feature-dim"])
def test_train_by_path_errors(case: str, files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    geometry = ["--feature-source", "geometry"]
    args, message = {
        "no-validation": (
            [a for a in train_args(files, out, *geometry) if a not in ("--val-episodes", f"held={files.other}")],
            "training data by path needs --val-episodes as well",
        ),
        "unknown-select": (
            train_args(files, out, *geometry, "--select", "val_unseen"),
            "selection split 'val_unseen' is not one of the validation splits ['held']",
        ),
        "features-with-geometry": (
            train_args(files, out, *geometry, "--features", str(files.features)),
            f"--features {files.features} is not read by --feature-source geometry",
        ),
        "feature-dim": (
            train_args(files, out, *geometry, feature_dim=256),
            "views have D = 18, so candidate features are 146 wide, but the config has "
            "feature_dim = 256 (set feature_dim=146)",
        ),
    }[case]
    assert agent_main(args) == 2
    assert message in capsys.readouterr().err
    assert not (out / LAST_CHECKPOINT).exists()


# ---------------------------------------------------------------------------- language report


def instruction_episode(instr_id: str, text: str) -> InstructionEpisode:
    return InstructionEpisode(instr_id, int(instr_id.split("_")[0]), CORRIDOR, ("a0", "a1"), 0.0, 2.0, text)


def test_language_report_counts_tokens_truncation_and_unknown_words() -> None:
    vocab = Vocabulary(["walk", "past", "the", "sofa", ",", "stop", ".", "wait", "..."], max_words=8)
    texts = [
        "Walk past the SOFA, then stop.",  # walk past the sofa , then stop . -> 8 tokens: cut at 7 + <eos>
        "Walk past the sofa, stop.",  # 7 tokens: exactly fits
        "Wait... STOP!?",  # wait ... stop ! ? -> 5 tokens, "!" and "?" unknown
    ]
    report = language_report(
        vocab, {"mine": [instruction_episode(f"{k}_0", t) for k, t in enumerate(texts)], "empty": []}
    )
    mine = report["mine"]
    assert mine["instructions"] == 3
    assert mine["max_tokens"] == 8 and mine["mean_tokens"] == pytest.approx((8 + 7 + 5) / 3)
    assert mine["truncated"] == 1 and mine["truncated_fraction"] == pytest.approx(1 / 3)
    assert mine["unknown_token_fraction"] == pytest.approx(3 / 20)  # then, !, ?
    assert [vocab.encode(t)[1] for t in texts] == [True, False, False]  # what training's encoder cuts
    assert report["empty"]["instructions"] == 0 and report["empty"]["truncated"] == 0
    assert report["empty"]["unknown_token_fraction"] == 0.0
