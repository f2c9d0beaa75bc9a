"""Data-parallel training without DistributedDataParallel: shards, gradient sums, RNG states.

Every rank draws the same global batch and rolls out its own strided shard; gradients are
summed across ranks and BatchNorm statistics averaged after each update, so replicas stay
identical (DDP's hooks cover only ``forward``, while the agent is driven through
``encode``/``step``). gloo on CPU, NCCL on CUDA; one process is the degenerate case.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


def shard(items: Sequence[Any], rank: int, world_size: int) -> list[Any]:
    """This rank's strided share of a global batch (every item on exactly one rank)."""
    return list(items[rank::world_size])


@dataclass(frozen=True)
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_kind: str) -> Distributed:
    """Join the process group torchrun describes in the environment, if any."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Distributed()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo", init_method="env://")
    return Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, ddp: Distributed) -> torch.device:
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but torch finds no CUDA device")
        return torch.device("cuda", ddp.local_rank) if ddp.enabled else torch.device(name)
    if name != "cpu":
        raise ValueError(f"unknown device {name!r}; use 'cpu' or 'cuda'")
    return torch.device("cpu")


def _all_reduce_flat(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """The sums over ranks of ``tensors``, all-reduced in one flat buffer, shaped like them."""
    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat)
    return [part.view_as(t) for part, t in zip(flat.split([t.numel() for t in tensors]), tensors, strict=True)]


def sum_gradients(model: torch.nn.Module, ddp: Distributed) -> None:
    """All-reduce (sum) every gradient; missing gradients count as zeros."""
    if not ddp.enabled:
        return
    params = list(model.parameters())
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    for p, total in zip(params, _all_reduce_flat(grads), strict=True):
        p.grad = total.clone()


def average_buffers(model: torch.nn.Module, ddp: Distributed) -> None:
    """Average floating-point buffers (BatchNorm running statistics) across ranks."""
    if not ddp.enabled:
        return
    buffers = [b for b in model.buffers() if b.is_floating_point()]
    for b, total in zip(buffers, _all_reduce_flat(buffers), strict=True):
        b.copy_(total / ddp.world_size)


def broadcast_model(model: torch.nn.Module, ddp: Distributed) -> None:
    """Start every replica from rank 0's parameters and buffers."""
    if not ddp.enabled:
        return
    for tensor in list(model.parameters()) + list(model.buffers()):
        dist.broadcast(tensor.data, src=0)


def gather_dicts(part: dict, ddp: Distributed) -> dict | None:
    """Merge every rank's dictionary on rank 0 (other ranks get None)."""
    if not ddp.enabled:
        return part
    parts: list[dict] = [{} for _ in range(ddp.world_size)]
    dist.all_gather_object(parts, part)
    if not ddp.is_main:
        return None
    return {key: value for p in parts for key, value in p.items()}


def rng_states(device: torch.device) -> dict[str, torch.Tensor]:
    states = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        states["cuda"] = torch.cuda.get_rng_state(device)
    return states


def set_rng_states(states: Mapping[str, torch.Tensor], device: torch.device) -> None:
    torch.set_rng_state(states["torch"])
    if device.type == "cuda" and "cuda" in states:
        torch.cuda.set_rng_state(states["cuda"], device)


def all_rng_states(device: torch.device, ddp: Distributed) -> list[dict[str, torch.Tensor]]:
    mine = {k: v.cpu() for k, v in rng_states(device).items()}
    if not ddp.enabled:
        return [mine]
    everyone: list[dict[str, torch.Tensor]] = [{} for _ in range(ddp.world_size)]
    dist.all_gather_object(everyone, mine)
    return everyone
