"""The paper's setting by path: ``paper`` preset, a 2048-d features TSV, files anywhere.

What a user with the R2R ResNet-152 features runs; here on a tiny generated dataset whose
TSV has the real width (36 x 2048 per viewpoint), so the candidate features are 2176 wide.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from agent_data import graph_cache, one_torch_thread  # noqa: F401  (fixtures)
from graph_sim.synthetic.generate import SyntheticConfig, generate
from selfmon_ros.agent.__main__ import main as agent_main
from selfmon_ros.agent.checkpoint import read_checkpoint

PAPER_WIDTH = SyntheticConfig(
    scale=0.05, dim=2048, train_paths_per_house=4, val_seen_paths_per_house=1, eval_paths_per_house=2
)


@pytest.fixture(scope="module")
def scattered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Graphs, episode files and features in three unrelated places, not named R2R_<split>."""
    root = tmp_path_factory.mktemp("generated")
    generate(root, PAPER_WIDTH, progress=False, splits=("train", "val_unseen"))
    base = tmp_path_factory.mktemp("scattered")
    shutil.copytree(root / "connectivity", base / "graphs")
    (base / "episodes").mkdir()
    shutil.copy(root / "R2R_train.json", base / "episodes" / "walks_train.json")
    shutil.copy(root / "R2R_val_unseen.json", base / "episodes" / "walks_new_houses.json")
    (base / "img").mkdir()
    shutil.copy(root / "features.tsv", base / "img" / "ResNet-152-imagenet.tsv")
    return {
        "graphs": base / "graphs",
        "train": base / "episodes" / "walks_train.json",
        "val": base / "episodes" / "walks_new_houses.json",
        "tsv": base / "img" / "ResNet-152-imagenet.tsv",
    }


def train_paper_args(
    scattered: dict[str, Path], out: Path, val_episodes: str, feature_args: list[str], *settings: str
) -> list[str]:
    """``train --preset paper`` on the scattered files for one iteration, then ``--set`` each of ``settings``."""
    return [
        "train",
        "--preset",
        "paper",
        "--connectivity",
        str(scattered["graphs"]),
        "--train-episodes",
        str(scattered["train"]),
        "--val-episodes",
        val_episodes,
        *feature_args,
        "--out",
        str(out),
        "--quiet",
        *[arg for setting in ("iterations=1", *settings) for arg in ("--set", setting)],
    ]


def test_paper_preset_trains_and_evaluates_on_a_2048_d_tsv_by_path(scattered, tmp_path, capsys) -> None:
    out = tmp_path / "paper"
    code = agent_main(
        train_paper_args(
            scattered,
            out,
            f"unseen={scattered['val']}",
            ["--feature-source", "tsv", "--features", str(scattered["tsv"])],
            "eval_every=1",
            "batch_size=4",
            "max_steps=3",
        )
    )
    assert code == 0
    checkpoint = read_checkpoint(out / "best.pt")
    cfg = checkpoint.config
    assert (cfg.feature_dim, cfg.projected, cfg.hidden, cfg.word_embedding) == (2176, 1024, 512, 256)
    assert cfg.view_features == "tsv"
    facts = json.loads((out / "data.json").read_text())
    assert facts["view_dim"] == 2048 and facts["data"]["select"] == "unseen"
    assert facts["data"]["features"] == str(scattered["tsv"])
    capsys.readouterr()

    evaluated = tmp_path / "eval"
    code = agent_main(
        [
            "eval",
            str(out / "best.pt"),
            "--connectivity",
            str(scattered["graphs"]),
            "--episodes",
            str(scattered["val"]),
            "--features",
            str(scattered["tsv"]),
            "--out",
            str(evaluated),
        ]
    )
    assert code == 0
    rows = json.loads((evaluated / "metrics.json").read_text())
    assert list(rows) == ["walks_new_houses"] and rows["walks_new_houses"]["episodes"] > 0
    assert (evaluated / "walks_new_houses" / "greedy_submission.json").is_file()


def test_paper_checkpoint_refuses_features_of_another_width(scattered, tmp_path, capsys) -> None:
    out = tmp_path / "paper"
    assert agent_main(train_paper_args(scattered, out, str(scattered["val"]), ["--feature-source", "geometry"])) == 2
    err = capsys.readouterr().err
    assert "geometry features: views have D = 18" in err and "set feature_dim=146" in err
