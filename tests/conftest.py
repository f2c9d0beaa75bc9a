"""Test-suite setup shared by every test module.

At import (before any test module can import rclpy) the loopback DDS environment is put
into ``os.environ``, so this process and every child it starts keep ROS 2 traffic on
127.0.0.1 with one ROS_DOMAIN_ID per test run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from selfmon_ros.ros_env import apply_loopback_env, loopback_env  # noqa: E402  (needs REPO_ROOT on sys.path)

LOOPBACK_SETTINGS = apply_loopback_env()


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The checkout's root (which is also the ROS package's root)."""
    return REPO_ROOT


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for a ROS 2 child process: this process's, with this run's loopback settings."""
    return loopback_env(domain_id=int(LOOPBACK_SETTINGS["ROS_DOMAIN_ID"]))
