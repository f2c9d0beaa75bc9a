"""node_main.run_node: how a node's process ends (clean stop, config error, real error)."""

from __future__ import annotations

import threading

import pytest
import rclpy
from rclpy.node import Node

from selfmon_ros import node_main

pytestmark = pytest.mark.ros


def _raise_take_error(node: Node) -> None:
    raise RuntimeError("Unable to convert call argument '0' to Python object")


def test_a_take_error_just_before_the_ctrl_c_shutdown_is_a_clean_stop() -> None:
    """rclpy can fail a take a moment before its signal handler has shut the context down."""

    def spin(node: Node) -> None:
        threading.Timer(0.2, rclpy.shutdown).start()  # the Ctrl-C shutdown, arriving late
        _raise_take_error(node)

    assert node_main.run_node("probe", lambda: Node("probe"), spin, (ValueError,), []) == 0


def test_a_runtime_error_with_the_context_up_is_a_real_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(node_main, "SHUTDOWN_GRACE_S", 0.1)
    with pytest.raises(RuntimeError, match="Unable to convert"):
        node_main.run_node("probe", lambda: Node("probe"), _raise_take_error, (ValueError,), [])
    assert not rclpy.ok()  # and the process's context is shut down all the same


def test_a_config_error_exits_2_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    def build() -> Node:
        raise ValueError("parameter 'beam_size' must be >= 1")

    assert node_main.run_node("probe", build, _raise_take_error, (ValueError,), []) == node_main.EXIT_CONFIG_ERROR
    assert "probe: error: parameter 'beam_size' must be >= 1" in capsys.readouterr().err
