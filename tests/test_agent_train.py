"""Tests for selfmon_ros.agent.train and the ``python -m selfmon_ros.agent`` CLI.

One tiny synthetic benchmark (two training houses, 16-d views) is generated per module
into a temporary directory; agents are a few thousand parameters, so every training run
here takes a second or two on one CPU core.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, dataset, graph_cache, tiny_config  # noqa: F401  (fixtures)
from graph_sim import formats
from selfmon_ros.agent.__main__ import main
from selfmon_ros.agent.checkpoint import read_checkpoint
from selfmon_ros.agent.data import load_dataset_splits
from selfmon_ros.agent.decoding import GREEDY
from selfmon_ros.agent.distributed import shard
from selfmon_ros.agent.inference import run_inference
from selfmon_ros.agent.runlog import LOG_CSV, LOG_JSONL, csv_columns
from selfmon_ros.agent.train import BEST_CHECKPOINT, LAST_CHECKPOINT, BatchSampler, choose_actions, is_better, train
from selfmon_ros.agent.vocab import Vocabulary


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# -- pieces -------------------------------------------------------------------------------


def test_batch_sampler_covers_each_epoch_once_and_resumes_exactly() -> None:
    sampler = BatchSampler(10, 4, seed=3)
    first_epoch = np.concatenate([sampler.next_batch() for _ in range(2)] + [sampler.next_batch()[:2]])
    assert sorted(first_epoch.tolist()) == list(range(10))
    state = sampler.state_dict()
    expected = [sampler.next_batch() for _ in range(3)]
    again = BatchSampler(10, 4, seed=3)
    again.load_state_dict(state)
    assert all(np.array_equal(a, b) for a, b in zip(expected, [again.next_batch() for _ in range(3)], strict=False))
    assert not np.array_equal(BatchSampler(10, 10, seed=3).next_batch(), BatchSampler(10, 10, seed=4).next_batch())


def test_shards_partition_the_global_batch() -> None:
    batch = list(range(11))
    parts = [shard(batch, rank, 3) for rank in range(3)]
    assert sorted(sum(parts, [])) == batch
    assert all(len(p) in (3, 4) for p in parts)


def test_choose_actions_respects_the_mask() -> None:
    logits = torch.tensor([[0.0, 5.0, -torch.inf], [1.0, -torch.inf, -torch.inf]])
    teacher = torch.tensor([0, 0])
    assert choose_actions(logits, teacher, "teacher").tolist() == [0, 0]
    assert choose_actions(logits, teacher, "argmax").tolist() == [1, 0]
    torch.manual_seed(0)
    samples = torch.stack([choose_actions(logits, teacher, "sample") for _ in range(200)])
    assert set(samples[:, 0].tolist()) == {0, 1} and set(samples[:, 1].tolist()) == {0}


def test_best_is_higher_success_then_higher_spl() -> None:
    assert is_better({"success": 0.2, "spl": 0.1}, None)
    assert is_better({"success": 0.3, "spl": 0.0}, {"success": 0.2, "spl": 0.9})
    assert is_better({"success": 0.2, "spl": 0.2}, {"success": 0.2, "spl": 0.1})
    assert not is_better({"success": 0.2, "spl": 0.1}, {"success": 0.2, "spl": 0.1})  # first of equals kept
    assert not is_better({"success": 0.1, "spl": 0.9}, {"success": 0.2, "spl": 0.0})


# -- training -----------------------------------------------------------------------------


def test_teacher_forcing_lowers_the_imitation_loss(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(feedback="teacher", iterations=30, eval_every=10)
    result = train(cfg, dataset, tmp_path / "run", progress=False)
    assert len(result.losses) == 30
    early, late = np.mean(result.losses[:5]), np.mean(result.losses[-5:])
    assert late < 0.7 * early, (early, late)
    # The cross-entropy of the teacher's actions is the real signal (the MSE term could fall alone).
    rows = [r["train"] for r in result.history]  # means over iterations 1-10, 11-20, 21-30
    assert rows[-1]["cross_entropy"] < 0.8 * rows[0]["cross_entropy"], rows
    assert rows[-1]["teacher_accuracy"] > max(rows[0]["teacher_accuracy"], 0.5)  # chance is ~1/6


def test_resume_continues_exactly(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(iterations=6, eval_every=3)  # feedback "sample": RNG states matter
    straight = train(cfg, dataset, tmp_path / "straight", progress=False)

    train(cfg.replace(iterations=3), dataset, tmp_path / "split", progress=False)
    paused = read_checkpoint(tmp_path / "split" / LAST_CHECKPOINT)
    assert paused.iteration == 3
    resumed = train(cfg, dataset, tmp_path / "split", resume=paused, progress=False)

    assert resumed.iteration == 6 and len(resumed.losses) == 3
    assert resumed.losses == straight.losses[3:]
    for name, tensor in straight.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[name], tensor), name
    a, b = (read_checkpoint(p / LAST_CHECKPOINT).optimizer_state for p in (tmp_path / "straight", tmp_path / "split"))
    assert a["param_groups"] == b["param_groups"]
    for key, state in a["state"].items():
        for name, value in state.items():
            assert torch.equal(b["state"][key][name], value), (key, name)
    assert [r["iteration"] for r in read_jsonl(tmp_path / "split" / LOG_JSONL)] == [3, 6]


def test_logs_and_best_checkpoint(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = train(tiny_config(iterations=8, eval_every=2), dataset, out, progress=False)
    rows = read_jsonl(out / LOG_JSONL)
    assert [r["iteration"] for r in rows] == [2, 4, 6, 8]
    for row in rows:
        assert {"val_seen", "val_unseen"} <= row.keys()
        assert row["val_unseen"]["episodes"] == 4 * 3  # one house x 4 paths x 3 instructions
        assert row["train"]["env_s"] > 0 and row["train"]["model_s"] > 0 and row["iterations_per_s"] > 0
    with open(out / LOG_CSV, newline="") as stream:
        table = list(csv.DictReader(stream))
    assert list(table[0].keys()) == csv_columns(["val_seen", "val_unseen"])
    assert [float(r["val_unseen_success"]) for r in table] == [r["val_unseen"]["success"] for r in rows]

    # best = first row with the highest (SR, SPL) on val_unseen
    keys = [(r["val_unseen"]["success"], r["val_unseen"]["spl"]) for r in rows]
    winner = rows[keys.index(max(keys))]
    best = read_checkpoint(out / BEST_CHECKPOINT)
    assert best.iteration == winner["iteration"] == result.best["iteration"]
    assert best.best["metrics"] == winner["val_unseen"]
    improvements = [i for i, key in enumerate(keys) if all(key > earlier for earlier in keys[:i])]
    assert [i for i, row in enumerate(rows) if row["best"]] == improvements
    assert read_checkpoint(out / LAST_CHECKPOINT).iteration == 8


def test_batched_greedy_decoding_matches_one_at_a_time(dataset: Path, tmp_path: Path) -> None:
    result = train(tiny_config(iterations=4, eval_every=4), dataset, tmp_path / "run", progress=False)
    cfg = tiny_config(iterations=4, eval_every=4)
    data = load_dataset_splits(dataset, ["train", "val_unseen"])
    vocab = read_checkpoint(tmp_path / "run" / LAST_CHECKPOINT).vocab
    episodes = data.splits["val_unseen"]

    def decode(batch_size: int) -> dict:
        return run_inference(
            result.model, vocab, data.world, data.feature, episodes, GREEDY, cfg, batch_size=batch_size
        ).final_trajectories()

    assert decode(len(episodes)) == decode(1)


def test_feature_width_mismatch_is_explained(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=rf"D = {VIEW_DIM}.*feature_dim = 256 \(set feature_dim={VIEW_DIM + 128}\)"):
        train(tiny_config(feature_dim=256), dataset, tmp_path / "run", progress=False)


# -- command line -------------------------------------------------------------------------


def test_cli_train_resume_and_eval(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    overrides = [
        "--set",
        f"feature_dim={VIEW_DIM + 128}",
        "--set",
        "hidden=32",
        "--set",
        "projected=32",
        "--set",
        "word_embedding=16",
        "--set",
        "batch_size=8",
        "--set",
        "max_steps=6",
    ]
    assert (
        main(
            [
                "train",
                "--preset",
                "compact",
                *overrides,
                "--set",
                "iterations=2",
                "--set",
                "eval_every=2",
                "--dataset",
                str(dataset),
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            ["train", "--resume", "--set", "iterations=4", "--dataset", str(dataset), "--out", str(out), "--on-device"]
        )
        == 0
    )
    assert read_checkpoint(out / LAST_CHECKPOINT).iteration == 4
    assert "rollouts on the device" in capsys.readouterr().out  # a host-trained run resumed with --on-device
    assert main(["train", "--resume", "--preset", "compact", "--out", str(out), "--quiet"]) == 2
    assert (
        main(["train", "--preset", "compact", *overrides, "--dataset", str(dataset), "--out", str(out), "--quiet"]) == 2
    )  # a fresh run never appends to another run's logs
    assert "already holds a training run" in capsys.readouterr().err

    evaluated = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                str(out / LAST_CHECKPOINT),
                "--dataset",
                str(dataset),
                "--split",
                "val_unseen",
                "--out",
                str(evaluated),
            ]
        )
        == 0
    )
    printed = capsys.readouterr()
    assert "| val_unseen |" in printed.out and "iteration 4" in printed.out and "; greedy" in printed.out
    assert f"wrote {evaluated / 'val_unseen' / 'greedy_submission.json'}" in printed.err
    assert f"wrote {evaluated / 'metrics.json'}" in printed.err
    submission = formats.load_submission(evaluated / "val_unseen" / "greedy_submission.json")
    assert len(submission) == 12
    logged = read_jsonl(out / LOG_JSONL)[-1]["val_unseen"]
    assert json.loads((evaluated / "metrics.json").read_text())["val_unseen"] == pytest.approx(logged)

    records = read_jsonl(evaluated / "val_unseen" / "greedy_records.jsonl")
    assert {r["instr_id"] for r in records} == set(submission)
    for record in records:
        assert 0.0 < record["action_probability"] <= 1.0
        assert sum(record["text_attention"]) == pytest.approx(1.0, abs=1e-3)
        assert -1.0 <= record["progress"] <= 1.0
    # each episode's records follow its trajectory: the chosen moves are the submission's viewpoints
    first = next(iter(submission))
    moves = [r["action_viewpoint"] for r in records if r["instr_id"] == first and r["action"] != 0]
    assert moves == [step[0] for step in submission[first][1:]]


@pytest.mark.parametrize(
    ("mode", "precision", "early_stop"),
    [
        ("greedy", "float32", False),
        ("progress", "float32", False),
        ("beam", "float32", False),
        ("beam", "float32", True),
        ("rollback", "float32", False),
        ("greedy", "int8", False),
    ],
)
def test_cli_eval_equals_run_inference_in_every_mode(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], mode: str, precision: str, early_stop: bool
) -> None:
    from graph_sim.dataset import DatasetPaths
    from selfmon_ros.agent.checkpoint import load_agent, save_checkpoint
    from selfmon_ros.agent.inference import run_inference
    from selfmon_ros.agent.model import SelfMonitoringAgent

    cfg = tiny_config(max_steps=4, beam_size=3)
    torch.manual_seed(3)
    vocab = Vocabulary.build([e.instruction for e in load_dataset_splits(dataset, ["train"]).splits["train"]])
    checkpoint = save_checkpoint(tmp_path / "agent.pt", cfg, vocab, SelfMonitoringAgent(cfg, len(vocab)), iteration=0)
    out = tmp_path / "eval"
    argv = ["eval", str(checkpoint), "--dataset", str(dataset), "--split", "val_unseen", "--out", str(out)]
    search = ["--beam-size", "2", "--max-backtracks", "2", "--rollback-width", "3"]
    early = ["--beam-early-stop"] if early_stop else []
    assert main([*argv, "--mode", mode, *search, *early, "--weight-precision", precision]) == 0
    printed = capsys.readouterr().out
    assert f"; {mode}" in printed and f", {precision} weights" in printed
    assert (", early stop" in printed) == early_stop

    model, loaded = load_agent(checkpoint)
    paths = DatasetPaths(dataset / "connectivity", (dataset / "R2R_val_unseen.json",), dataset / "features.tsv")
    episodes = formats.expand_instructions(paths.load_episodes())
    store = paths.open_features(episodes)
    expected = run_inference(
        model,
        vocab,
        paths.load_world(episodes),
        store.get,
        episodes,
        mode,
        loaded.config.replace(beam_size=2, weight_precision=precision, beam_early_stop=early_stop),
        batch_size=256,
        max_backtracks=2,
        rollback_width=3,
    )
    if precision != "float32":
        assert precision in model._folded[1]  # run_inference used the weights in that precision
    if mode in ("progress", "rollback"):  # the search's own figures are printed
        rolled_back = f", {sum(e.rollbacks for e in expected.episodes)} rollbacks" if mode == "rollback" else ""
        walked_back = sum(e.backtracks for e in expected.episodes)
        assert f"val_unseen: {walked_back} walk-backs{rolled_back} in {len(episodes)} episodes" in printed
    assert formats.load_submission(out / "val_unseen" / f"{mode}_submission.json") == {
        i: [tuple(s) for s in t] for i, t in expected.leaderboard_trajectories().items()
    }
    assert formats.load_submission(out / "val_unseen" / f"{mode}_final.json") == {
        i: [tuple(s) for s in t] for i, t in expected.final_trajectories().items()
    }


def test_cli_eval_reports_a_corrupt_checkpoint(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    assert main(["eval", str(bad), "--dataset", str(dataset), "--out", str(tmp_path / "eval")]) == 2
    assert f"{bad}: torch.load failed" in capsys.readouterr().err


def test_cli_eval_on_device_writes_the_host_decoders_files_and_refuses_other_modes(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from selfmon_ros.agent.checkpoint import save_checkpoint
    from selfmon_ros.agent.model import SelfMonitoringAgent

    cfg = tiny_config(max_steps=4)
    torch.manual_seed(3)
    vocab = Vocabulary.build([e.instruction for e in load_dataset_splits(dataset, ["train"]).splits["train"]])
    checkpoint = save_checkpoint(tmp_path / "agent.pt", cfg, vocab, SelfMonitoringAgent(cfg, len(vocab)), iteration=0)
    argv = ["eval", str(checkpoint), "--dataset", str(dataset), "--split", "val_unseen"]
    assert main([*argv, "--out", str(tmp_path / "host")]) == 0
    assert ", on the device" not in capsys.readouterr().out  # the CPU default observes on the host
    assert main([*argv, "--out", str(tmp_path / "device"), "--on-device"]) == 0
    assert ", on the device" in capsys.readouterr().out
    records = [
        [(r["instr_id"], r["step"], r["viewpoint"], r["action"], r["event"]) for r in map(json.loads, lines)]
        for lines in (open(tmp_path / d / "val_unseen" / "greedy_records.jsonl") for d in ("host", "device"))
    ]
    assert records[0] == records[1] and records[0]
    for kind in ("submission", "final"):
        host, device = (
            formats.load_submission(tmp_path / d / "val_unseen" / f"greedy_{kind}.json") for d in ("host", "device")
        )
        assert host == device and any(len(t) > 1 for t in host.values())
    assert main([*argv, "--out", str(tmp_path / "progress"), "--on-device", "--mode", "progress"]) == 2
    assert "--on-device: on the device decodes greedy with float32 weights, not progress" in capsys.readouterr().err


def test_a_teacher_action_on_padding_is_refused_on_the_host_naming_the_episode(dataset: Path) -> None:
    import dataclasses

    from graph_sim.env import BatchEnv
    from selfmon_ros.agent.train import _step_inputs

    data = load_dataset_splits(dataset, ["train"])
    cfg = tiny_config()
    observations = BatchEnv(data.world, data.feature, max_steps=cfg.max_steps).reset(data.splits["train"][:3])
    features, mask, real_rows, teacher, *_ = _step_inputs(observations, cfg)
    assert torch.equal(real_rows, mask.flatten().nonzero().squeeze(1)) and teacher.tolist() == [
        o.teacher_action for o in observations
    ]
    bad = dataclasses.replace(observations[1], teacher_action=observations[1].action_count)
    with pytest.raises(ValueError, match=rf"episode {bad.instr_id} at {bad.viewpoint}: teacher action \d+ is padding"):
        _step_inputs([observations[0], bad, observations[2]], cfg)
