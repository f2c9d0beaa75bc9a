"""Agent checkpoints: one file with everything needed to rebuild, resume or evaluate an agent.

A checkpoint is a ``torch.save`` of a plain dictionary (so ``torch.load(weights_only=True)``
reads it and no pickled code is ever executed)::

    format_version  int        CHECKPOINT_FORMAT_VERSION of the code that wrote it
    config          dict       AgentConfig.to_dict()
    vocab           dict       Vocabulary.to_dict()
    model           dict       the model's state_dict (parameters and BatchNorm buffers)
    optimizer       dict|None  the optimizer's state_dict (None for an inference-only export)
    iteration       int        training iterations completed
    best            dict       best validation result so far ({} before the first evaluation)
    train_state     dict       batch-sampler position and RNG states, for an exact resume

Writes are atomic and synced (:func:`graph_sim.formats.atomic_output`). Every way a file
can be unusable raises :class:`CheckpointError` naming the file and what is wrong, before
any tensor is copied into a model; a file holding other pickled objects (a class,
``os.system``) is refused unread, naming the global torch refused.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import torch

from graph_sim.formats import PathLike, atomic_output

# Finding the file, the format and the checks that need no tensor live torch-free in checkpoint_header.
from selfmon_ros.agent.checkpoint_header import CHECKPOINT_FORMAT_VERSION as CHECKPOINT_FORMAT_VERSION
from selfmon_ros.agent.checkpoint_header import DEFAULT_CHECKPOINT as DEFAULT_CHECKPOINT
from selfmon_ros.agent.checkpoint_header import MAX_NAMES_IN_MESSAGE, check_entries, listed_names, rebuild_entry
from selfmon_ros.agent.checkpoint_header import CheckpointError as CheckpointError
from selfmon_ros.agent.checkpoint_header import checkpoint_file as checkpoint_file
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.vocab import Vocabulary


@dataclass
class Checkpoint:
    """The validated content of a checkpoint file (tensors on the CPU)."""

    config: AgentConfig
    vocab: Vocabulary
    model_state: dict[str, torch.Tensor]
    iteration: int
    optimizer_state: dict[str, Any] | None = None
    best: dict[str, Any] = field(default_factory=dict)
    train_state: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def save_checkpoint(
    path: PathLike,
    config: AgentConfig,
    vocab: Vocabulary,
    model: torch.nn.Module,
    iteration: int,
    optimizer: torch.optim.Optimizer | None = None,
    best: Mapping[str, Any] | None = None,
    train_state: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically; tensors are moved to the CPU so any device can load it."""
    state = {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()}
    content = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": config.to_dict(),
        "vocab": vocab.to_dict(),
        "model": state,
        "optimizer": None if optimizer is None else _optimizer_state_to_cpu(optimizer.state_dict()),
        "iteration": int(iteration),
        "best": dict(best or {}),
        "train_state": dict(train_state or {}),
    }
    target = Path(path)
    with atomic_output(target, "wb", fsync=True) as stream:
        torch.save(content, stream)
    return target


def _optimizer_state_to_cpu(state: dict[str, Any]) -> dict[str, Any]:
    moved = {
        key: {k: v.detach().cpu() if isinstance(v, torch.Tensor) else v for k, v in values.items()}
        for key, values in state["state"].items()
    }
    return {**state, "state": moved}


# torch's weights-only unpickler stops at the first global it refuses, saying so in one of
# these ways (torch 2.6 to 2.13): a module on its blocklist (os / posix, subprocess, ...), or
# any other global not on its allowlist (a custom class, a function).
_REFUSED_GLOBAL = re.compile(
    r"unsupported GLOBAL (?P<blocked>\S+) whose module (?P<module>\S+) is blocked"
    r"|Unsupported global: GLOBAL (?P<unlisted>\S+) was not an allowed global"
)
_WEIGHTS_ONLY_FAILURE = "Weights only load failed"
# Lines of torch's text around the reason, all about how to load the file anyway.
_ADVICE_WORDS = ("weights_only", "safe_globals", "trust", "documentation of torch.load")
_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")


def _refused_globals(message: str) -> list[str]:
    """The globals torch's message says it refused, each with why, in the order named."""
    refused: list[str] = []
    for match in _REFUSED_GLOBAL.finditer(message):
        if match["blocked"]:
            described = f"{match['blocked']}, whose module {match['module']} torch always blocks"
        else:
            described = f"{match['unlisted']}, which is not on torch's list of allowed globals"
        if described not in refused:
            refused.append(described)
    return refused


def _unpickler_reason(message: str) -> str:
    """torch's reason for a weights-only failure, without its advice to load the file unsafely."""
    kept = []
    for line in _ANSI_ESCAPE.sub("", message).splitlines():
        line = line.strip().removeprefix(f"{_WEIGHTS_ONLY_FAILURE}.").strip()
        line = line.removeprefix("WeightsUnpickler error:").strip()
        if line and not any(word in line for word in _ADVICE_WORDS):
            kept.append(line)
    return " ".join(" ".join(kept).split()) or "no detail"


def _torch_load(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(path, None, "empty file (0 bytes), not a checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        message = str(error)
        if _WEIGHTS_ONLY_FAILURE not in message:
            raise _load_failed(path, type(error).__name__, message) from error
        # Not chained (from None): torch's text invites loading the file unsafely. What
        # matters of it -- the refused global, or the unpickler's reason -- is in ours.
        refused = _refused_globals(message)
        if not refused:
            raise _load_failed(path, type(error).__name__, _unpickler_reason(message)) from None
        raise CheckpointError(
            path,
            None,
            f"holds pickled Python objects that are not tensors: torch refused the global "
            f"{'; '.join(refused)} (torch stops at the first global it refuses, so there may be more). "
            f"The file was not loaded, for safety: unpickling such objects can run arbitrary code. "
            f"A checkpoint holds only tensors, numbers, strings, lists and dictionaries, "
            f"as save_checkpoint writes them.",
        ) from None
    except Exception as error:  # torch raises RuntimeError, EOFError, ...
        raise _load_failed(path, type(error).__name__, str(error)) from error


def _load_failed(path: Path, kind: str, detail: str) -> CheckpointError:
    detail = detail.strip()
    return CheckpointError(
        path,
        None,
        f"torch.load failed, the file is truncated, corrupt or not a checkpoint "
        f"({kind}: {detail.splitlines()[0] if detail else 'no detail'})",
    )


def _state_dict(path: Path, raw: Any) -> dict[str, torch.Tensor]:
    if not isinstance(raw, Mapping):
        raise CheckpointError(path, "model", f"expected a state dict, got {type(raw).__name__}")
    not_tensors = sorted(str(k) for k, v in raw.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if not_tensors:
        raise CheckpointError(path, "model", f"entries that are not named tensors: {listed_names(not_tensors)}")
    return dict(raw)


def read_checkpoint(path: PathLike) -> Checkpoint:
    """Load and validate a checkpoint's content without building a model."""
    path = Path(path)
    raw = _torch_load(path)
    check_entries(path, raw)
    iteration, optimizer = raw["iteration"], raw.get("optimizer")
    return Checkpoint(
        config=rebuild_entry(path, "config", raw["config"], AgentConfig),
        vocab=rebuild_entry(path, "vocab", raw["vocab"], Vocabulary),
        model_state=_state_dict(path, raw["model"]),
        iteration=iteration,
        optimizer_state=None if optimizer is None else dict(optimizer),
        best=dict(raw.get("best", {})),
        train_state=dict(raw.get("train_state", {})),
        path=path,
    )


def check_state_fits(
    path: PathLike, model: torch.nn.Module, state: Mapping[str, torch.Tensor], vocab_size: int
) -> None:
    """Raise a :class:`CheckpointError` unless ``state`` loads into ``model`` exactly.

    Reports missing and unexpected tensors and every shape mismatch; a mismatch whose
    checkpoint shape disagrees with the vocabulary size (the word embedding) is called out,
    since that means the saved vocabulary and weights do not belong together.
    """
    expected = model.state_dict()
    missing = [name for name in expected if name not in state]
    unexpected = [name for name in state if name not in expected]
    problems = []
    if missing:
        problems.append(f"missing tensors {listed_names(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors {listed_names(unexpected)}")
    mismatched = [
        (name, tuple(state[name].shape), tuple(tensor.shape))
        for name, tensor in expected.items()
        if name in state and state[name].shape != tensor.shape
    ]
    for name, saved, wanted in mismatched[:MAX_NAMES_IN_MESSAGE]:
        note = ""
        if wanted and wanted[0] == vocab_size and saved and saved[0] != vocab_size:
            note = f" (the vocabulary has {vocab_size} words, these weights were trained with {saved[0]})"
        problems.append(f"{name} has shape {saved}, the model built from the config expects {wanted}{note}")
    if len(mismatched) > MAX_NAMES_IN_MESSAGE:
        problems.append(f"and {len(mismatched) - MAX_NAMES_IN_MESSAGE} more shape mismatches")
    if problems:
        problem = "state dict does not fit the config and vocabulary: " + "; ".join(problems)
        raise CheckpointError(path, "model", problem)


def build_agent(checkpoint: Checkpoint, device: str | torch.device = "cpu") -> SelfMonitoringAgent:
    """The agent described by a checkpoint's config and vocabulary, with its weights loaded."""
    model = SelfMonitoringAgent(checkpoint.config, len(checkpoint.vocab))
    check_state_fits(checkpoint.path or "<checkpoint>", model, checkpoint.model_state, len(checkpoint.vocab))
    model.load_state_dict(checkpoint.model_state)
    return model.to(device)


def load_agent(path: PathLike, device: str | torch.device = "cpu") -> tuple[SelfMonitoringAgent, Checkpoint]:
    """Read a checkpoint and rebuild its agent (in eval mode) in one call."""
    checkpoint = read_checkpoint(path)
    model = build_agent(checkpoint, device)
    model.eval()
    return model, checkpoint


def restore_optimizer(checkpoint: Checkpoint, optimizer: torch.optim.Optimizer) -> None:
    """Load the saved optimizer state, checking it belongs to the same parameters.

    ``Optimizer.load_state_dict`` only compares group sizes; per-parameter state tensors
    of the wrong shape would fail much later, in the first ``step``, so they are checked here.
    """
    unusable = partial(CheckpointError, checkpoint.path or "<checkpoint>", "optimizer")
    saved = checkpoint.optimizer_state
    if saved is None:
        raise unusable("no optimizer state saved (an inference-only checkpoint cannot resume)")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    saved_ids = [i for group in saved["param_groups"] for i in group["params"]]
    if len(saved_ids) != len(params):
        raise unusable(f"state is for {len(saved_ids)} parameters, the model has {len(params)}")
    for position, (saved_id, param) in enumerate(zip(saved_ids, params, strict=False)):
        for name, value in saved["state"].get(saved_id, {}).items():
            if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape != param.shape:
                raise unusable(
                    f"state '{name}' of parameter {position} has shape {tuple(value.shape)}, "
                    f"the parameter has {tuple(param.shape)}"
                )
    try:
        optimizer.load_state_dict(saved)
    except (KeyError, TypeError, ValueError) as error:
        raise unusable(f"does not load into the optimizer: {error}") from error
