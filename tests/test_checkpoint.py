"""Tests for selfmon_ros.agent.checkpoint: round trips, atomic writes, and clear errors.

Every checkpoint here is of a tiny agent built in memory (no dataset needed); broken
files are made by truncating, overwriting or editing a good one.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from graph_sim.panorama import ORIENTATION_DIM
from selfmon_ros.agent import checkpoint as ckpt
from selfmon_ros.agent.checkpoint import (
    CheckpointError,
    build_agent,
    load_agent,
    read_checkpoint,
    restore_optimizer,
    save_checkpoint,
)
from selfmon_ros.agent.checkpoint_header import CHECKPOINT_FORMAT_VERSION, checkpoint_file, read_config
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.vocab import Vocabulary

VIEW_DIM = 8
TEXTS = ["walk past the sofa and stop", "turn left at the door", "go up the stairs, then wait"]


class ShellPayload:
    """Pickles as a call of ``os.system(command)``: what a malicious checkpoint would hold."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class CustomObject:
    """A harmless class of no checkpoint's: still not something a checkpoint may hold."""

    def __init__(self) -> None:
        self.value = 1


def tiny_config(**overrides) -> AgentConfig:
    values = dict(feature_dim=VIEW_DIM + ORIENTATION_DIM, word_embedding=8, hidden=16, projected=16, max_words=12)
    return AgentConfig.preset("compact", **{**values, **overrides})


def trained_parts(
    cfg: AgentConfig | None = None,
) -> tuple[AgentConfig, Vocabulary, SelfMonitoringAgent, torch.optim.Adam]:
    """A tiny agent after one Adam step, so the optimizer has per-parameter state."""
    cfg = cfg or tiny_config()
    torch.manual_seed(0)
    vocab = Vocabulary.build(TEXTS, max_words=cfg.max_words)
    model = SelfMonitoringAgent(cfg, len(vocab))
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    loss = sum(p.square().sum() for p in model.parameters())
    loss.backward()
    optimizer.step()
    return cfg, vocab, model, optimizer


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, AgentConfig, Vocabulary, SelfMonitoringAgent, torch.optim.Adam]:
    cfg, vocab, model, optimizer = trained_parts()
    path = save_checkpoint(
        tmp_path / "agent.pt",
        cfg,
        vocab,
        model,
        iteration=7,
        optimizer=optimizer,
        best={"iteration": 5, "split": "val_unseen", "metrics": {"success": 0.5, "spl": 0.4}},
        train_state={"sampler": {"epoch": 1, "position": 3}},
    )
    return path, cfg, vocab, model, optimizer


def rewrite(path: Path, edit) -> None:
    """Load the raw dictionary, apply ``edit`` to it, and save it back."""
    raw = torch.load(path, weights_only=True)
    edit(raw)
    torch.save(raw, path)


def test_round_trip_restores_everything(saved) -> None:
    path, cfg, vocab, model, optimizer = saved
    loaded = read_checkpoint(path)
    assert loaded.config == cfg and loaded.vocab == vocab
    assert loaded.iteration == 7 and loaded.best["metrics"]["success"] == 0.5
    assert loaded.train_state == {"sampler": {"epoch": 1, "position": 3}}
    rebuilt = build_agent(loaded)
    for name, tensor in model.state_dict().items():
        assert torch.equal(rebuilt.state_dict()[name], tensor), name

    fresh_optimizer = torch.optim.Adam(rebuilt.parameters(), lr=cfg.lr)
    restore_optimizer(loaded, fresh_optimizer)
    before, after = optimizer.state_dict(), fresh_optimizer.state_dict()
    assert before["param_groups"] == after["param_groups"]
    for key, state in before["state"].items():
        for name, value in state.items():
            assert torch.equal(after["state"][key][name], value), (key, name)


def test_load_agent_is_in_eval_mode(saved) -> None:
    model, loaded = load_agent(saved[0])
    assert not model.training and loaded.path == saved[0]


def test_a_failed_save_keeps_the_previous_file(saved, monkeypatch: pytest.MonkeyPatch) -> None:
    path, cfg, vocab, model, optimizer = saved
    good = path.read_bytes()

    def failing_save(obj, stream) -> None:
        stream.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, cfg, vocab, model, iteration=8, optimizer=optimizer)
    assert path.read_bytes() == good
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind


def test_saved_file_has_umask_permissions(saved) -> None:
    umask = os.umask(0)
    os.umask(umask)
    assert saved[0].stat().st_mode & 0o777 == 0o666 & ~umask


def test_truncated_file_is_reported(saved) -> None:
    path = saved[0]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="torch.load failed, the file is truncated") as error:
        read_checkpoint(path)
    assert str(path) in str(error.value)


@pytest.mark.parametrize("content", [b"not a checkpoint at all", b""])
def test_garbage_and_empty_files_are_reported(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=str(path)):
        read_checkpoint(path)


def assert_refused_safely(message: str, path: Path, global_name: str) -> None:
    assert message.startswith(f"{path}: holds pickled Python objects that are not tensors")
    assert f"torch refused the global {global_name}" in message
    assert "was not loaded, for safety" in message
    assert "weights_only" not in message and "safe_globals" not in message and "trust" not in message
    assert "\n" not in message and "\x1b" not in message  # one paragraph, as the agent node prints it


def test_pickled_os_system_is_refused_unrun(saved, tmp_path: Path) -> None:
    """A checkpoint-like file whose unpickling would call os.system: named, refused, never run."""
    marker = tmp_path / "payload_ran"
    path = tmp_path / "malicious.pt"
    raw = torch.load(saved[0], weights_only=True)
    raw["best"] = {"note": ShellPayload(f"touch {marker}")}
    torch.save(raw, path)
    with pytest.raises(CheckpointError) as error:
        load_agent(path)
    system = f"{os.system.__module__}.{os.system.__name__}"  # posix.system, as torch reports it
    assert_refused_safely(str(error.value), path, system)
    assert f"whose module {os.system.__module__} torch always blocks" in str(error.value)
    assert error.value.__cause__ is None and error.value.__suppress_context__  # torch's advice not chained
    assert not marker.exists()


def test_pickled_custom_class_is_refused_and_named(tmp_path: Path) -> None:
    path = tmp_path / "custom.pt"
    torch.save({"format_version": CHECKPOINT_FORMAT_VERSION, "extra": CustomObject()}, path)
    with pytest.raises(CheckpointError) as error:
        read_checkpoint(path)
    qualified = f"{CustomObject.__module__}.{CustomObject.__qualname__}"
    assert_refused_safely(str(error.value), path, qualified)
    assert "not on torch's list of allowed globals" in str(error.value)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_unreadable_pickle_gives_no_unsafe_advice(tmp_path: Path) -> None:
    """A plain protocol-4 pickle: torch's safe loader cannot read it; its advice is left out."""
    path = tmp_path / "plain.pkl"
    path.write_bytes(pickle.dumps({"model": {}}, protocol=4))
    with pytest.raises(CheckpointError) as error:
        read_checkpoint(path)
    message = str(error.value)
    assert message.startswith(f"{path}: torch.load failed") and "Unsupported operand" in message
    assert "weights_only" not in message and "\n" not in message


def test_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        read_checkpoint(tmp_path / "nothing.pt")


def test_not_a_dictionary(tmp_path: Path) -> None:
    path = tmp_path / "list.pt"
    torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError, match="expected a dictionary of checkpoint entries, got list"):
        read_checkpoint(path)


def test_format_version_mismatch(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: raw.update(format_version=CHECKPOINT_FORMAT_VERSION + 1))
    with pytest.raises(CheckpointError, match=f"field 'format_version'.*is {CHECKPOINT_FORMAT_VERSION + 1}"):
        read_checkpoint(path)
    rewrite(path, lambda raw: raw.pop("format_version"))
    with pytest.raises(CheckpointError, match="not a selfmon_ros agent checkpoint"):
        read_checkpoint(path)


def test_missing_entries_are_listed(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: (raw.pop("vocab"), raw.pop("iteration")))
    with pytest.raises(CheckpointError, match="missing entries: vocab, iteration"):
        read_checkpoint(path)


def test_unknown_config_key_is_named(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: raw["config"].update(hiden=3))
    with pytest.raises(CheckpointError, match="field 'config'.*hiden"):
        read_checkpoint(path)


def test_bad_vocabulary_is_reported(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: raw["vocab"].update(words=["walk", "<pad>"]))
    with pytest.raises(CheckpointError, match="field 'vocab'.*specials"):
        read_checkpoint(path)


def test_config_that_does_not_fit_the_weights(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: raw["config"].update(hidden=24))
    loaded = read_checkpoint(path)  # the content is well-formed ...
    expected = r"field 'model'.*does not fit.*encoder\.weight_hh_l0 has shape \(64, 16\)"
    with pytest.raises(CheckpointError, match=expected):
        build_agent(loaded)  # ... but the weights are not those of a hidden=24 model


def test_vocabulary_size_mismatch_is_called_out(saved) -> None:
    path = saved[0]
    rewrite(path, lambda raw: raw["vocab"]["words"].extend(["extra", "words"]))
    vocab_size = len(read_checkpoint(path).vocab)
    expected = f"the vocabulary has {vocab_size} words, these weights were trained with {vocab_size - 2}"
    with pytest.raises(CheckpointError, match=expected):
        load_agent(path)


def test_missing_and_unexpected_tensors(saved) -> None:
    path = saved[0]

    def rename(raw) -> None:
        raw["model"]["renamed.weight"] = raw["model"].pop("init_state.weight")

    rewrite(path, rename)
    with pytest.raises(CheckpointError, match="missing tensors init_state.weight; unexpected tensors renamed.weight"):
        load_agent(path)


def test_optimizer_state_of_another_model_is_rejected(saved) -> None:
    path = saved[0]
    _, _, other_model, _ = trained_parts(tiny_config(arch="follower"))
    other = torch.optim.Adam(other_model.parameters())
    with pytest.raises(CheckpointError, match="field 'optimizer'"):
        restore_optimizer(read_checkpoint(path), other)


def test_inference_only_checkpoint_cannot_resume(tmp_path: Path) -> None:
    cfg, vocab, model, _ = trained_parts()
    path = save_checkpoint(tmp_path / "export.pt", cfg, vocab, model, iteration=3)
    loaded = read_checkpoint(path)
    build_agent(loaded)  # fine for inference
    with pytest.raises(CheckpointError, match="no optimizer state saved"):
        restore_optimizer(loaded, torch.optim.Adam(model.parameters()))


# -- the configuration read without torch (evaluate's start-up) ---------------------------


def test_config_is_read_without_torch_as_read_checkpoint_reads_it(saved, monkeypatch: pytest.MonkeyPatch) -> None:
    expected = {path: read_checkpoint(path).config for path in (saved[0], checkpoint_file(""))}
    monkeypatch.setattr(ckpt, "_torch_load", lambda _path: pytest.fail("read through torch"))
    for path, config in expected.items():  # a training checkpoint (optimizer, train state) and the shipped one
        assert read_config(path) == config


def _not_a_tensor(raw) -> None:
    raw["model"]["init_state.weight"] = 3


def _none_for_a_tensor(raw) -> None:
    raw["model"]["init_state.weight"] = None


@pytest.mark.parametrize(
    "edit",
    [
        lambda raw: raw.update(format_version=CHECKPOINT_FORMAT_VERSION + 1),
        lambda raw: raw.pop("format_version"),
        lambda raw: raw.pop("vocab"),
        lambda raw: raw.update(extra=1),
        lambda raw: raw["config"].update(hiden=3),
        lambda raw: raw.update(iteration=-1),
        lambda raw: raw.update(vocab={"words": 3}),
        lambda raw: raw.update(best=[1]),
        lambda raw: raw.update(optimizer={"x": 1}),
        _not_a_tensor,
        _none_for_a_tensor,
        "truncate",
    ],
    ids=[
        "version",
        "no-version",
        "missing-entry",
        "unknown-entry",
        "config-key",
        "iteration",
        "vocab",
        "best",
        "optimizer",
        "not-a-tensor",
        "none-for-a-tensor",
        "truncated",
    ],
)
def test_a_bad_checkpoint_fails_the_config_read_as_read_checkpoint_fails(saved, edit) -> None:
    path = saved[0]
    if edit == "truncate":
        path.write_bytes(path.read_bytes()[:4000])
    else:
        rewrite(path, edit)
    with pytest.raises(Exception) as expected:
        read_checkpoint(path)
    with pytest.raises(type(expected.value)) as error:
        read_config(path)
    assert str(error.value) == str(expected.value)


def test_the_config_read_runs_no_pickled_code(saved, tmp_path: Path) -> None:
    path, marker = saved[0], tmp_path / "ran"
    rewrite(path, lambda raw: raw.update(best={"payload": ShellPayload(f"touch {marker}")}))
    with pytest.raises(CheckpointError, match="holds pickled Python objects"):
        read_config(path)
    assert not marker.exists()


def test_evaluate_reads_its_checkpoint_limits_without_importing_torch() -> None:
    code = (
        "import argparse, sys; from selfmon_ros import evaluate, run_setup; "
        "args = argparse.Namespace(checkpoint='', max_backtracks=-1, mode='progress', rollback_width=5, max_steps=0); "
        "limits = run_setup.checkpoint_limits(args); print(limits.max_steps, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "False" and int(out[0]) > 0
