"""A tiny dataset with an agent checkpoint, and ROS node processes, for the agent / evaluate tests.

The checkpoint is a compact-preset model with small overrides, untrained and seeded, saved
with ``save_checkpoint``: the tests compare the ROS pipeline with the in-process decoder,
which does not need a good agent. With this seed the episodes of the tiny dataset stop at
once, walk, and (in progress inference) backtrack, also to their start.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from graph_sim import formats
from graph_sim.features import FeatureStore
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World
from selfmon_ros.agent.checkpoint import save_checkpoint
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.inference import InferenceResult, run_inference
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.vocab import Vocabulary
from selfmon_ros.supervisor import Child

if TYPE_CHECKING:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

TINY_CONFIG = SyntheticConfig(
    scale=0.05, dim=16, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=3
)
SPLIT = "val_unseen"
MAX_STEPS = 5
SEED = 1
START_TIMEOUT_S = 45.0  # process start + discovery on a loaded 2-core machine
EXIT_TIMEOUT_S = 15.0
POLL_PERIOD_S = 0.02


@dataclass
class TinyAgent:
    """The dataset, its episodes (in the order the sim runs them) and the agent's checkpoint."""

    root: Path
    checkpoint: Path
    world: World
    store: FeatureStore
    episodes: list[formats.InstructionEpisode]
    vocab: Vocabulary
    cfg: AgentConfig
    model: SelfMonitoringAgent

    @property
    def by_id(self) -> dict[str, formats.InstructionEpisode]:
        return {e.instr_id: e for e in self.episodes}

    def reference(self, mode: str, episodes: list[formats.InstructionEpisode] | None = None) -> InferenceResult:
        """run_inference in-process, one instruction per batch (what one agent node does)."""
        return run_inference(
            self.model, self.vocab, self.world, self.store.get, episodes or self.episodes, mode, self.cfg, batch_size=1
        )


def make_tiny_agent(root: Path) -> TinyAgent:
    generate(root / "dataset", TINY_CONFIG, progress=False)
    dataset = root / "dataset"
    train = formats.expand_instructions(formats.load_episodes(dataset / "R2R_train.json"))
    vocab = Vocabulary.build([e.instruction for e in train])
    cfg = AgentConfig.preset("compact", feature_dim=TINY_CONFIG.dim + ORIENTATION_DIM, max_steps=MAX_STEPS)
    torch.manual_seed(SEED)
    model = SelfMonitoringAgent(cfg, len(vocab)).eval()
    checkpoint = save_checkpoint(root / "agent.pt", cfg, vocab, model, iteration=0)
    episodes = formats.expand_instructions(formats.load_episodes(dataset / f"R2R_{SPLIT}.json"))
    episodes.sort(key=lambda e: e.scan)  # run_inference's order (stable), so both see the same history
    world = World.from_connectivity_dir(dataset / "connectivity", cache_dir=None)
    return TinyAgent(dataset, checkpoint, world, FeatureStore(dataset / "features.tsv"), episodes, vocab, cfg, model)


class NodeProcess(Child):
    """A node (or the evaluator) as a child process, its stdout and stderr in one log file.

    The evaluator's own :class:`~selfmon_ros.supervisor.Child`, with what the tests read and wait for.
    """

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def interrupt(self) -> int:
        """SIGINT (Ctrl-C) and the exit code; SIGKILL if it does not exit in time: no hung process outlives a test."""
        self.process.send_signal(signal.SIGINT)
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()

    def wait_log(self, text: str, timeout_s: float = START_TIMEOUT_S, spin: Callable[[], None] | None = None) -> None:
        """Until ``text`` is in the log (spinning ``spin`` meanwhile); fail with the log if it never is."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log():
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"{self.name}: no {text!r} in its log (exit code {self.process.poll()}):\n{self.log()}"
                )
            if spin is not None:
                spin()
            else:
                time.sleep(POLL_PERIOD_S)


@contextmanager
def node_process(
    name: str,
    command: list[str],
    environment: Mapping[str, str],
    log_dir: Path,
    new_session: bool = False,
    cwd: Path | None = None,
) -> Iterator[NodeProcess]:
    """Start ``command``; whatever happens, it (and, with ``new_session``, its children) is gone afterwards."""
    log_path = log_dir / f"{name}.log"
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            command, env=dict(environment), stdout=log, stderr=subprocess.STDOUT, start_new_session=new_session, cwd=cwd
        )
    node = NodeProcess(name, process, log_path)
    try:
        yield node
    finally:
        node.stop()


@contextmanager
def ros_node(name: str) -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    """A node on an rclpy context of its own, spun by a single-threaded executor; all shut down afterwards."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def received(node: Node, kind: type, topic: str, read: Callable[[Any], Any] | None = None) -> list[Any]:
    """What ``node`` receives on ``topic`` from now on, in order (each message passed through ``read``)."""
    from selfmon_ros.node_main import subscriber

    kept: list[Any] = []
    subscriber(node, kind, topic, kept.append if read is None else lambda message: kept.append(read(message)))
    return kept


def spin_until(
    executor: SingleThreadedExecutor, condition: Callable[[], bool], timeout: float = START_TIMEOUT_S
) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout`` seconds pass; the condition's last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=POLL_PERIOD_S)
        if condition():
            return True
    return condition()


def agent_command(checkpoint: Path, mode: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "selfmon_ros.agent_node",
        "--ros-args",
        "-p",
        f"checkpoint:={checkpoint}",
        "-p",
        f"mode:={mode}",
        "-p",
        "threads:=1",
        *extra,
    ]


def sim_command(dataset: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "selfmon_ros.sim_node",
        "--ros-args",
        "-p",
        f"dataset_dir:={dataset}",
        "-p",
        f"split:={SPLIT}",
        *extra,
    ]


def evaluate_command(dataset: Path, checkpoint: Path, bag: Path, *extra: str) -> list[str]:
    """``python -m selfmon_ros.evaluate`` on the dataset's val_unseen, recording to ``bag``, no progress bar."""
    return [
        sys.executable,
        "-m",
        "selfmon_ros.evaluate",
        "--dataset",
        str(dataset),
        "--split",
        SPLIT,
        "--checkpoint",
        str(checkpoint),
        "--bag",
        str(bag),
        "--quiet",
        *extra,
    ]


def assert_clean_exit(node: NodeProcess, returncode: int) -> None:
    log = node.log()
    assert returncode == 0, f"{node.name} exited with {returncode}:\n{log}"
    assert "Traceback" not in log, log
