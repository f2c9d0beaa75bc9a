"""Test-suite setup shared by every test module.

At import (before any test module can import rclpy) the loopback DDS environment is put
into ``os.environ``, so this process and every child it starts keep ROS 2 traffic on
127.0.0.1 with one ROS_DOMAIN_ID per test run. The graph cache goes to a temporary
directory of the run unless ``SELFMON_CACHE_DIR`` is set, so tests never write into the
user's ``~/.cache``.

torch gets one intra-op thread, in this process and in every node it starts (unless
``OMP_NUM_THREADS`` is set): the suite runs several processes at once, and where another
process holds a core, a second thread makes torch's parallel regions wait for it (a tiny
training step's backward took 3-4 s at two threads beside two trainings, 0.03 s at one).
"""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from selfmon_ros.ros_env import apply_loopback_env, loopback_env  # noqa: E402  (needs REPO_ROOT on sys.path)

LOOPBACK_SETTINGS = apply_loopback_env()
os.environ.setdefault("OMP_NUM_THREADS", "1")  # before any test module imports torch

if "SELFMON_CACHE_DIR" not in os.environ:
    _graph_cache = tempfile.mkdtemp(prefix="selfmon-test-graphs-")
    os.environ["SELFMON_CACHE_DIR"] = _graph_cache
    atexit.register(shutil.rmtree, _graph_cache, ignore_errors=True)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The checkout's root (which is also the ROS package's root)."""
    return REPO_ROOT


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for a ROS 2 child process: this process's, with this run's loopback settings."""
    return loopback_env(domain_id=int(LOOPBACK_SETTINGS["ROS_DOMAIN_ID"]))


@pytest.fixture
def node_env(ros_env: dict[str, str], tmp_path: Path) -> dict[str, str]:
    """``ros_env`` with a graph cache of the test's own, for node processes."""
    return dict(ros_env, SELFMON_CACHE_DIR=str(tmp_path / "graph_cache"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    """The tiny dataset and untrained checkpoint of ``agent_processes``, one per test module."""
    from agent_processes import make_tiny_agent

    agent = make_tiny_agent(tmp_path_factory.mktemp("tiny_agent"))
    yield agent
    agent.store.close()


@pytest.fixture
def isolated_dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Graph cache and default dataset inside tmp_path (the default dataset does not exist)."""
    monkeypatch.setenv("SELFMON_CACHE_DIR", str(tmp_path / "graph-cache"))
    monkeypatch.setenv("SELFMON_DATA_DIR", str(tmp_path / "no-default-dataset"))


@pytest.fixture
def decodes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The lengths of the base64 fields the TSV reader decodes, in order, while the test runs."""
    import base64

    from graph_sim.features import tsv

    seen: list[int] = []
    real_decode = base64.b64decode

    def counting_decode(data: bytes, validate: bool = False) -> bytes:
        seen.append(len(data))
        return real_decode(data, validate=validate)

    monkeypatch.setattr(tsv.base64, "b64decode", counting_decode)
    return seen
