"""Turning environment observations and instruction texts into padded model inputs.

Both collators pad with one vectorised scatter instead of a Python loop per row: the
variable-length rows are concatenated, and each element's (row, column) in the padded
tensor is computed from the lengths.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from graph_sim.env import Observation
from graph_sim.panorama import ORIENTATION_DIM
from selfmon_ros.agent.vocab import PAD_ID, Vocabulary


class StepInputs(NamedTuple):
    """One training step's tensors."""

    features: torch.Tensor  # (B, K+1, F)
    mask: torch.Tensor  # (B, K+1)
    real_rows: torch.Tensor | None  # flat indices of mask's True entries (counted on the host; None: not counted)
    teacher: torch.Tensor  # (B,) long
    progress: torch.Tensor  # (B,) float32 targets
    active: torch.Tensor  # (B,) bool


def pad_rows(rows: Sequence[np.ndarray], fill: float = 0.0, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stack arrays of shape (n_i, *tail) into (len(rows), max n_i or ``width``, *tail); also returns n_i."""
    if not rows:
        raise ValueError("cannot pad an empty batch")
    counts = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    flat = np.concatenate(rows, axis=0)
    width = int(counts.max()) if width is None else max(width, int(counts.max()))
    out = np.full((len(rows), width, *flat.shape[1:]), fill, dtype=flat.dtype)
    row_of = np.repeat(np.arange(len(rows)), counts)
    column_of = np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)
    out[row_of, column_of] = flat
    return out, counts


def collate_feature_arrays(
    features: Sequence[np.ndarray], feature_dim: int, use_vision: bool = True, width: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate feature arrays (1+K_b, F) -> padded (B, Kmax+1, F) float tensor and mask.

    ``use_vision=False`` zeroes the view part (everything but the trailing orientation code);
    ``width`` pads to that many columns instead of Kmax+1 (rows of a wider batch).
    """
    for b, array in enumerate(features):
        if array.ndim != 2 or array.shape[1] != feature_dim or array.shape[0] < 1:
            raise ValueError(
                f"candidate features of batch row {b} have shape {array.shape}; "
                f"expected (1 + K, {feature_dim}) with the STOP row first"
            )
    padded, counts = pad_rows([np.asarray(a, dtype=np.float32) for a in features], width=width)
    if not use_vision:
        padded[..., : feature_dim - ORIENTATION_DIM] = 0.0
    mask = np.arange(padded.shape[1])[None, :] < counts[:, None]
    return torch.from_numpy(padded), torch.from_numpy(mask)


def collate_candidates(
    observations: Sequence[Observation], feature_dim: int, use_vision: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's STOP + candidate features (B, Kmax+1, F) and action mask (B, Kmax+1)."""
    for obs in observations:
        if obs.features.ndim != 2 or obs.features.shape[1] != feature_dim:
            raise ValueError(
                f"episode {obs.instr_id} at viewpoint {obs.viewpoint}: candidate features have "
                f"shape {obs.features.shape}, expected (1 + K, {feature_dim})"
            )
    return collate_feature_arrays([obs.features for obs in observations], feature_dim, use_vision)


def encode_instructions(
    vocab: Vocabulary, texts: Sequence[str], max_words: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Padded token ids (B, Lmax) long, lengths (B,) long, and how many texts were truncated."""
    encoded = [vocab.encode(text, max_words) for text in texts]
    ids, lengths = pad_rows([np.asarray(e[0], dtype=np.int64) for e in encoded], fill=PAD_ID)
    truncated_count = sum(cut for _, cut in encoded)
    return torch.from_numpy(ids), torch.from_numpy(lengths), truncated_count
