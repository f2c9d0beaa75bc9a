"""Data-parallel training on CPU (gloo): two processes on 127.0.0.1 keep identical replicas.

The processes rendezvous on a free loopback port; ``GLOO_SOCKET_IFNAME=lo`` keeps gloo's
own connections on the loopback interface too.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from agent_data import TINY_TRAINING, dataset, graph_cache, tiny_config  # noqa: F401  (fixtures)
from selfmon_ros.agent.checkpoint import read_checkpoint
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.runlog import LOG_JSONL
from selfmon_ros.agent.train import LAST_CHECKPOINT, train

pytestmark = pytest.mark.ros  # torch.distributed ranks as processes, and torchrun

WORLD_SIZE = 2
LOOPBACK = "127.0.0.1"
REPO_ROOT = Path(__file__).resolve().parent.parent
VAL_UNSEEN_INSTRUCTIONS = 4 * 3  # one house x 4 paths x 3 instructions


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOOPBACK, 0))
        return probe.getsockname()[1]


def _worker(rank: int, port: int, config: dict, dataset: Path, out: Path) -> None:
    """One rank: join the group through the environment, as torchrun would set it up."""
    os.environ.update(
        MASTER_ADDR=LOOPBACK,
        MASTER_PORT=str(port),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(WORLD_SIZE),
        LOCAL_WORLD_SIZE=str(WORLD_SIZE),
        GLOO_SOCKET_IFNAME="lo",
    )
    try:
        result = train(AgentConfig.from_dict(config), dataset, out, progress=False)
        torch.save({"state": result.model.state_dict(), "losses": result.losses}, out / f"rank{rank}.pt")
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    # Skip interpreter finalisation: after torch.optim has imported torch._dynamo it takes
    # seconds, and everything this process produces is already in its file.
    os._exit(0)


def test_two_cpu_ranks_keep_identical_replicas(dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_config(iterations=4, eval_every=2)
    out = tmp_path / "ddp"
    out.mkdir()
    mp.spawn(_worker, args=(free_port(), cfg.to_dict(), dataset, out), nprocs=WORLD_SIZE, join=True)

    ranks = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(WORLD_SIZE)]
    assert len(ranks[0]["losses"]) == cfg.iterations
    assert ranks[0]["losses"] == ranks[1]["losses"]  # the loss is the global batch's, reduced across ranks
    for name, tensor in ranks[0]["state"].items():
        assert torch.equal(ranks[1]["state"][name], tensor), f"replicas differ in {name}"

    saved = read_checkpoint(out / LAST_CHECKPOINT)  # written by rank 0 only
    assert saved.iteration == cfg.iterations and len(saved.train_state["rng"]) == WORLD_SIZE
    torch.manual_seed(cfg.seed)
    initial = SelfMonitoringAgent(cfg, len(saved.vocab)).state_dict()
    changed = [n for n, t in saved.model_state.items() if t.is_floating_point() and not torch.equal(t, initial[n])]
    assert changed, "training did not change any weight"
    for name, tensor in saved.model_state.items():
        assert torch.equal(ranks[0]["state"][name], tensor), name

    rows = [json.loads(line) for line in (out / LOG_JSONL).read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [2, 4]
    assert all(r["val_unseen"]["episodes"] == VAL_UNSEEN_INSTRUCTIONS for r in rows)  # shards gathered


def test_torchrun_cli(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "torchrun"
    overrides = [f"{name}={value}" for name, value in {**TINY_TRAINING, "iterations": 2, "eval_every": 2}.items()]
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc_per_node",
        str(WORLD_SIZE),
        "--master_addr",
        LOOPBACK,
        "--master_port",
        str(free_port()),
        "-m",
        "selfmon_ros.agent",
        "train",
        "--preset",
        "compact",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
        "--quiet",
        "--on-device",  # each rank rolls out in a DeviceEnv (the mp.spawn test above covers the host env)
        *[arg for pair in overrides for arg in ("--set", pair)],
    ]
    env = {
        **os.environ,
        "GLOO_SOCKET_IFNAME": "lo",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    done = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained 2 iterations") == 1  # only rank 0 reports
    assert read_checkpoint(out / LAST_CHECKPOINT).iteration == 2
