"""Up-front data checks: reference paths against the graphs, and every features line decoded.

A bad record must fail before an episode runs, naming its file, record and field, not as a
KeyError while the episode is scored or as a corrupt features line met mid-evaluation.
Datasets are the tiny hand-made layouts of tests/fixtures.py (corridor: a0 -2- a1 -2- a2
-3- a3 -4- a4 -2.5- a5, ax excluded; deadend: b0 -2- b1, b2 alone), written into tmp_path.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fixtures import CORRIDOR, DEADEND, FEATURE_DIM, LAYOUTS, episode, make_world, write_dataset
from graph_sim import formats
from graph_sim.cli import main as graph_sim_main
from graph_sim.dataset import check_reference_paths, path_problems
from graph_sim.features import ComputedFeatures, FeatureStore
from graph_sim.formats import Episode, FormatError
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.stats import check_episodes
from selfmon_ros.agent.__main__ import main as agent_main
from selfmon_ros.agent.checkpoint import save_checkpoint
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.vocab import Vocabulary

REPO_ROOT = Path(__file__).resolve().parent.parent
GOOD_EPISODES = [
    episode(1, CORRIDOR, ("a0", "a1", "a2", "a3"), instructions=("walk ahead", "go straight then right")),
    episode(2, DEADEND, ("b0", "b1"), heading=3.14, instructions=("turn around and walk",)),
]
FEATURE_LINES = sum(len(LAYOUTS[scan][0]) for scan in (CORRIDOR, DEADEND))  # write_dataset writes every viewpoint
CORRUPT_LINE = 3  # corridor/a2: the third line of write_dataset's features.tsv


def bad_episode(path: tuple[str, ...], scan: str = CORRIDOR, path_id: int = 7) -> Episode:
    """An episode whose path may not exist on the graph (fixtures.episode measures the path)."""
    return Episode(path_id, scan, path, 0.0, 4.0, ("walk ahead", "go on"))


def assert_names(error: FormatError, file: Path, record: str, field: str) -> None:
    message = str(error)
    assert error.file == str(file) and str(file) in message
    assert error.record == record and f"record {record}" in message
    assert error.field == field and f"field '{field}'" in message


pytestmark = pytest.mark.usefixtures("isolated_dirs")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "ds", {"val_unseen": GOOD_EPISODES})


def corrupt_features_line(path: Path, line_number: int) -> None:
    """Replace the first base64 character of a line's features by '!': same length, so the index accepts it."""
    lines = path.read_bytes().split(b"\n")
    head, encoded = lines[line_number - 1].rsplit(b"\t", 1)
    lines[line_number - 1] = head + b"\t!" + encoded[1:]
    path.write_bytes(b"\n".join(lines))


# ---------------------------------------------------------------------------- reference paths


def test_check_reference_paths_accepts_valid_paths(tmp_path: Path) -> None:
    world = make_world([CORRIDOR, DEADEND])
    staying_put = episode(3, CORRIDOR, ("a0", "a0", "a1"))  # a zero-length step, as the simulator allows
    check_reference_paths(world, formats.expand_instructions([*GOOD_EPISODES, staying_put]), str(tmp_path / "ok.json"))


@pytest.mark.parametrize(
    ("scan", "path", "problem"),
    [
        (CORRIDOR, ("a0", "zz", "a2"), "unknown viewpoint 'zz' at index 1 in scan 'corridor'"),
        (CORRIDOR, ("a0", "a1", "a3"), "hop 1 from 'a1' (index 1) to 'a3' (index 2) is not a navigable edge"),
        (CORRIDOR, ("a0", "a1", "ax"), "viewpoint 'ax' at index 2 is excluded (not navigable)"),
        ("nowhere", ("a0", "a1"), "scan 'nowhere' is not among the 2 scans loaded"),
    ],
    ids=["unknown-middle-viewpoint", "non-edge-hop", "excluded-viewpoint", "unknown-scan"],
)
def test_check_reference_paths_names_file_record_and_field(
    tmp_path: Path, scan: str, path: tuple[str, ...], problem: str
) -> None:
    world = make_world([CORRIDOR, DEADEND])
    file = tmp_path / "R2R_bad.json"
    items = formats.expand_instructions([GOOD_EPISODES[0], bad_episode(path, scan)])
    with pytest.raises(FormatError) as caught:
        check_reference_paths(world, items, str(file))
    assert_names(caught.value, file, "7_0", "path")  # the first instruction of the bad path
    assert problem in caught.value.problem


def test_check_reference_paths_with_a_world_of_the_selected_scans_only(tmp_path: Path) -> None:
    """A world loaded for some scans: their episodes pass, another scan's is named, not a KeyError."""
    world = make_world([CORRIDOR])
    check_reference_paths(world, formats.expand_instructions(GOOD_EPISODES[:1]), "walks.json")
    with pytest.raises(FormatError, match="scan 'deadend' is not among the 1 scans loaded") as caught:
        check_reference_paths(world, formats.expand_instructions(GOOD_EPISODES), "walks.json")
    assert (caught.value.record, caught.value.field) == ("2_0", "path")


def test_stats_and_check_reference_paths_judge_paths_alike(tmp_path: Path) -> None:
    world = make_world([CORRIDOR, DEADEND])
    broken = bad_episode(("a0", "a2"))
    [problem] = path_problems(world, CORRIDOR, broken.path)
    assert (problem.kind, problem.index, problem.viewpoint) == ("hop", 0, "a0")
    stats = check_episodes(world, tmp_path / "R2R_bad.json", [broken])
    assert stats.broken_paths == [f"path_id 7: {problem.message}"]
    with pytest.raises(FormatError) as caught:
        check_reference_paths(world, formats.expand_instructions([broken]), "R2R_bad.json")
    assert caught.value.problem == problem.message


# ---------------------------------------------------------------------------- features lines


def test_check_lines_decodes_every_line_and_leaves_the_cache_alone(dataset: Path, decodes: list[int]) -> None:
    with FeatureStore(dataset / "features.tsv", cache_size=4) as store:
        assert store.check_lines() == FEATURE_LINES == len(decodes)
        keys = [(CORRIDOR, "a1"), (DEADEND, "b0"), (CORRIDOR, "a1")]
        assert store.check_lines(keys) == 2  # each key once
        assert len(decodes) == FEATURE_LINES + 2
        store.get(CORRIDOR, "a1")
        assert len(decodes) == FEATURE_LINES + 3  # not served from a cache that check_lines filled
        with pytest.raises(KeyError, match="'corridor'.*'zz'"):
            store.check_lines([(CORRIDOR, "zz")])


def test_check_lines_names_the_file_and_line_of_corrupt_base64(dataset: Path) -> None:
    path = dataset / "features.tsv"
    corrupt_features_line(path, CORRUPT_LINE)
    with FeatureStore(path) as store:  # the index cannot see it: the length is right
        with pytest.raises(FormatError, match="invalid base64") as caught:
            store.check_lines()
        assert_names(caught.value, path, f"{CORRUPT_LINE} (corridor/a2)", "features")
        with pytest.raises(FormatError) as from_get:
            store.get(CORRIDOR, "a2")
        assert str(from_get.value) == str(caught.value)  # exactly what get raises
        assert store.check_lines([(CORRIDOR, "a1"), (DEADEND, "b2")]) == 2  # other lines are fine


def test_check_lines_progress_bar_goes_to_stderr(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with FeatureStore(dataset / "features.tsv") as store:
        assert store.check_lines(progress=True) == FEATURE_LINES
    captured = capsys.readouterr()
    assert "checking features.tsv" in captured.err and captured.out == ""


def test_computed_features_check_lines_has_the_same_signature() -> None:
    empty = np.zeros((36, 0), dtype=np.float32)
    source = ComputedFeatures({(CORRIDOR, "a0"): empty, (CORRIDOR, "a1"): empty}, "orientation features", 0)
    assert source.check_lines() == 2
    assert source.check_lines([(CORRIDOR, "a1"), (CORRIDOR, "a1")], progress=True) == 1
    with pytest.raises(KeyError, match="orientation features"):
        source.check_lines([(CORRIDOR, "zz")])


# ---------------------------------------------------------------------------- graph_sim stats --features


def test_cli_stats_features_checks_every_line(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert graph_sim_main(["stats", "--dataset", str(dataset), "--features", str(dataset / "features.tsv")]) == 0
    captured = capsys.readouterr()
    assert f"{FEATURE_LINES} lines, D = {FEATURE_DIM}, all {FEATURE_LINES} features fields decode" in captured.out
    assert "included viewpoints of the graphs without a line: 0" in captured.out
    assert "checking features.tsv" in captured.err  # the progress bar


def test_cli_stats_features_exits_1_on_a_corrupt_line(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = dataset / "features.tsv"
    corrupt_features_line(path, CORRUPT_LINE)
    assert graph_sim_main(["stats", "--dataset", str(dataset), "--features", str(path), "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "-> PROBLEMS" in captured.out
    assert f"{path}, record {CORRUPT_LINE} (corridor/a2), field 'features': invalid base64" in captured.out
    assert captured.err == ""  # --quiet: no progress bar
    # Without --features the file is not decoded (a multi-GB read), and the report says so.
    assert graph_sim_main(["stats", "--dataset", str(dataset)]) == 0
    assert "features features.tsv: not decoded" in capsys.readouterr().out


# ---------------------------------------------------------------------------- agent eval


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained, seeded tiny agent for the hand-made layouts (candidate width D + orientation code)."""
    vocab = Vocabulary.build([text for e in GOOD_EPISODES for text in e.instructions])
    cfg = AgentConfig.preset(
        "compact", feature_dim=FEATURE_DIM + ORIENTATION_DIM, max_steps=3, hidden=16, projected=16, word_embedding=8
    )
    torch.manual_seed(0)
    model = SelfMonitoringAgent(cfg, len(vocab)).eval()
    return save_checkpoint(tmp_path_factory.mktemp("agent") / "agent.pt", cfg, vocab, model, iteration=0)


def test_agent_eval_of_an_unknown_middle_viewpoint_is_a_one_line_error(
    dataset: Path, checkpoint: Path, tmp_path: Path
) -> None:
    bad = dataset / "R2R_bad.json"
    formats.write_episodes(bad, [GOOD_EPISODES[0], bad_episode(("a0", "zz", "a2"))])
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "selfmon_ros.agent",
            "eval",
            str(checkpoint),
            "--dataset",
            str(dataset),
            "--split",
            "bad",
            "--out",
            str(tmp_path / "eval"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO_ROOT,
        env=dict(os.environ),
    )
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        f"selfmon_ros.agent eval: error: {bad}, record 7_0, field 'path': "
        "unknown viewpoint 'zz' at index 1 in scan 'corridor'"
    ]
    assert not (tmp_path / "eval" / "bad" / "greedy_submission.json").exists()


def test_agent_eval_checks_the_features_lines_up_front(
    dataset: Path, checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = dataset / "features.tsv"
    corrupt_features_line(path, CORRUPT_LINE)
    out = tmp_path / "eval"
    assert agent_main(["eval", str(checkpoint), "--dataset", str(dataset), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}, record {CORRUPT_LINE} (corridor/a2), field 'features': invalid base64" in err
    assert not out.exists()


def test_agent_eval_of_valid_data_runs(
    dataset: Path, checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    assert agent_main(["eval", str(checkpoint), "--dataset", str(dataset), "--out", str(out)]) == 0
    assert "| val_unseen |" in capsys.readouterr().out
    assert len(formats.load_submission(out / "val_unseen" / "greedy_submission.json")) == 3
