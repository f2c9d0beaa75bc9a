"""Which checkpoint a command loads, and its configuration read without torch.

``evaluate`` sizes the sim's ``max_steps`` and checks the features' width from the
checkpoint's configuration before any node starts; importing torch for that cost the
evaluator about two seconds of CPU beside the nodes' own start-up. A checkpoint is torch's
zip format, a pickle of plain values whose tensors are references to other zip entries, so
its ``config`` entry can be read with a restricted unpickler that calls nothing and stands
every tensor in for ``None``. Anything this reader does not recognise is handed to
:func:`selfmon_ros.agent.checkpoint.read_checkpoint`, whose errors name the file and what is
wrong with it (the format: :mod:`selfmon_ros.agent.checkpoint`).
"""

from __future__ import annotations

import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

from graph_sim.formats import FormatError, PathLike
from selfmon_ros.agent.config import AgentConfig

CHECKPOINT_FORMAT_VERSION = 1
REQUIRED_KEYS = ("format_version", "config", "vocab", "model", "iteration")
OPTIONAL_KEYS = ("optimizer", "best", "train_state")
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
        raise FileNotFoundError(
            f"{option} is not set and the shipped default checkpoint is missing: {DEFAULT_CHECKPOINT} "
            f"(set -p checkpoint:=<file.pt>)"
        )
    return DEFAULT_CHECKPOINT


class _NotTorch(Exception):
    """The file is not what this reader knows; the torch reader says why."""


def _tensor_placeholder(*_args: Any) -> None:
    return None


class _ConfigUnpickler(pickle.Unpickler):
    """Unpickles torch's ``data.pkl`` calling nothing but an OrderedDict and a tensor placeholder."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_parameter"):
            return _tensor_placeholder
        if module == "torch" and name.endswith("Storage"):
            return None  # only ever inside a storage reference, which persistent_load drops
        raise _NotTorch(f"global {module}.{name}")

    def persistent_load(self, pid: Any) -> None:
        return None


def _torch_free_config(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith("/data.pkl")]
            if len(names) != 1:
                raise _NotTorch("no single data.pkl")
            with archive.open(names[0]) as pickled:
                raw = _ConfigUnpickler(pickled).load()
    except (OSError, zipfile.BadZipFile, pickle.UnpicklingError, EOFError, ValueError, TypeError) as error:
        raise _NotTorch(str(error)) from error
    # What read_checkpoint refuses is left to it (tensors read here as None, anything else as itself).
    if not isinstance(raw, dict) or set(raw) - set(REQUIRED_KEYS + OPTIONAL_KEYS) or not set(REQUIRED_KEYS) <= set(raw):
        raise _NotTorch("not the checkpoint entries")
    model = raw["model"]
    if raw["format_version"] != CHECKPOINT_FORMAT_VERSION or not isinstance(raw["config"], dict):
        raise _NotTorch("another format")
    if not isinstance(model, dict) or any(not isinstance(k, str) or v is not None for k, v in model.items()):
        raise _NotTorch("a model entry that is not a tensor")
    return raw["config"]


def read_config(path: PathLike) -> AgentConfig:
    """The checkpoint's :class:`AgentConfig`, without importing torch where the file allows it.

    Gives what ``read_checkpoint(path).config`` gives for every readable checkpoint; any file
    it cannot read plainly goes through ``read_checkpoint`` (torch), so errors are the same.
    """
    path = Path(path)
    try:
        return AgentConfig.from_dict(_torch_free_config(path), source=f"{path} (config)")
    except (_NotTorch, FormatError, KeyError, TypeError, ValueError):
        from selfmon_ros.agent.checkpoint import read_checkpoint

        return read_checkpoint(path).config
