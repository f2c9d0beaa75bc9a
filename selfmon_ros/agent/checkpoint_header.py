"""Which checkpoint a command loads, and its configuration read without torch.

``evaluate`` sizes the sim's ``max_steps`` and checks the features' width from the
checkpoint's configuration before any node starts; importing torch for that cost the
evaluator about two seconds of CPU beside the nodes' own start-up. A checkpoint is torch's
zip format, a pickle of plain values whose tensors are references to other zip entries, so
its entries can be read with a restricted unpickler that builds nothing but dictionaries and
a stand-in for each tensor, and checked as :func:`selfmon_ros.agent.checkpoint.read_checkpoint`
checks them (the same :func:`check_entries`). A file this reader cannot read, or one that
fails a check, is handed to ``read_checkpoint``, so its error is the one that names the file
and what is wrong (the format: :mod:`selfmon_ros.agent.checkpoint`).
"""

from __future__ import annotations

import pickle
import zipfile
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from graph_sim.formats import FormatError, PathLike
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.vocab import Vocabulary

CHECKPOINT_FORMAT_VERSION = 1
REQUIRED_KEYS = ("format_version", "config", "vocab", "model", "iteration")
OPTIONAL_KEYS = ("optimizer", "best", "train_state")
MAX_NAMES_IN_MESSAGE = 8
# The compact agent trained on the synthetic benchmark, shipped so the nodes run after install.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "data" / "compact_synthetic.pt"


def checkpoint_file(name: PathLike, option: str = "parameter 'checkpoint'") -> Path:
    """The checkpoint a node or command loads: ``name``, or the shipped default when it is empty.

    A missing file is an error naming ``option`` and the path.
    """
    if str(name):
        path = Path(name).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"{option}: no such file: {path}")
        return path
    if not DEFAULT_CHECKPOINT.is_file():
        how = f"give {option} FILE" if option.startswith("--") else "set -p checkpoint:=<file.pt>"
        raise FileNotFoundError(
            f"{option} is not set and the shipped default checkpoint is missing: {DEFAULT_CHECKPOINT} ({how})"
        )
    return DEFAULT_CHECKPOINT


class CheckpointError(FormatError):
    """A checkpoint file cannot be used; the message names the file, the entry and the problem."""

    def __init__(self, file: PathLike, entry: str | None, problem: str):
        super().__init__(str(file), None, entry, problem)


def listed_names(names: list[str]) -> str:
    shown = ", ".join(names[:MAX_NAMES_IN_MESSAGE])
    hidden = len(names) - MAX_NAMES_IN_MESSAGE
    return shown + (f" and {hidden} more" if hidden > 0 else "")


def rebuild_entry(path: Path, entry: str, raw: Any, kind: type[AgentConfig] | type[Vocabulary]) -> Any:
    """``kind.from_dict`` of a saved dictionary; any way it fails is a :class:`CheckpointError`."""
    if not isinstance(raw, dict):
        raise CheckpointError(path, entry, f"expected a dictionary, got {type(raw).__name__}")
    try:
        return kind.from_dict(raw, source=f"{path} ({entry})")
    except (FormatError, KeyError, TypeError, ValueError) as error:
        raise CheckpointError(path, entry, f"does not make a valid {kind.__name__}: {error}") from error


def check_entries(path: Path, raw: Any) -> None:
    """The checks of a checkpoint's entries that need no tensor: versions, names, counters, shapes of dictionaries."""
    if not isinstance(raw, Mapping):
        raise CheckpointError(path, None, f"expected a dictionary of checkpoint entries, got {type(raw).__name__}")
    if "format_version" not in raw:
        raise CheckpointError(path, "format_version", "missing: not a selfmon_ros agent checkpoint")
    version = raw["format_version"]
    if version != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            path, "format_version", f"is {version!r}, but this code reads format {CHECKPOINT_FORMAT_VERSION}"
        )
    missing = [key for key in REQUIRED_KEYS if key not in raw]
    if missing:
        raise CheckpointError(path, None, f"missing entries: {', '.join(missing)}")
    unknown = sorted(str(key) for key in raw if key not in REQUIRED_KEYS + OPTIONAL_KEYS)
    if unknown:
        raise CheckpointError(path, None, f"unknown entries: {listed_names(unknown)}")
    iteration = raw["iteration"]
    if not isinstance(iteration, int) or isinstance(iteration, bool) or iteration < 0:
        raise CheckpointError(path, "iteration", f"expected a non-negative integer, got {iteration!r}")
    optimizer = raw.get("optimizer")
    if optimizer is not None and not (isinstance(optimizer, Mapping) and {"state", "param_groups"} <= set(optimizer)):
        raise CheckpointError(path, "optimizer", "expected an optimizer state_dict with 'state' and 'param_groups'")
    for key in ("best", "train_state"):
        if not isinstance(raw.get(key, {}), Mapping):
            raise CheckpointError(path, key, f"expected a dictionary, got {type(raw[key]).__name__}")


class _Tensor:
    """What the restricted unpickler gives for a tensor (nothing of it is read)."""


_TENSOR = _Tensor()


def _tensor_placeholder(*_args: Any) -> _Tensor:
    return _TENSOR


class _EntriesUnpickler(pickle.Unpickler):
    """Unpickles torch's ``data.pkl`` building only an OrderedDict and the tensor stand-in."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_parameter"):
            return _tensor_placeholder
        if module == "torch" and name.endswith("Storage"):
            return None  # only ever inside a storage reference, which persistent_load drops
        raise pickle.UnpicklingError(f"global {module}.{name} refused")

    def persistent_load(self, pid: Any) -> None:
        return None


def _torch_free_config(path: Path) -> AgentConfig:
    """The config of a checkpoint that passes every check of ``read_checkpoint``; raises on anything else."""
    with zipfile.ZipFile(path) as archive:
        names = [n for n in archive.namelist() if n.endswith("/data.pkl")]
        if len(names) != 1:
            raise ValueError("not one data.pkl")
        with archive.open(names[0]) as pickled:
            raw = _EntriesUnpickler(pickled).load()
    check_entries(path, raw)
    config = rebuild_entry(path, "config", raw["config"], AgentConfig)
    rebuild_entry(path, "vocab", raw["vocab"], Vocabulary)
    model = raw["model"]
    if not isinstance(model, Mapping) or any(not isinstance(k, str) or v is not _TENSOR for k, v in model.items()):
        raise ValueError("a model entry that is not a tensor")
    return config


def read_config(path: PathLike) -> AgentConfig:
    """The checkpoint's :class:`AgentConfig`, without importing torch where the file allows it.

    Gives what ``read_checkpoint(path).config`` gives for every checkpoint it accepts; for any
    other file ``read_checkpoint`` (torch) runs, so the error is the same.
    """
    path = Path(path)
    try:
        return _torch_free_config(path)
    except Exception:  # noqa: BLE001  (any doubt: the reader that explains it)
        from selfmon_ros.agent.checkpoint import read_checkpoint

        return read_checkpoint(path).config
