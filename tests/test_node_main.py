"""node_main.run_node: how a node's process ends (clean stop, config error, real error)."""

from __future__ import annotations

import sys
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


def test_a_ctrl_c_inside_a_finalizer_prints_no_traceback_and_other_errors_still_do(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A Ctrl-C can land in rclpy's Future.__del__ mid-spin; Python drops it there, so its traceback is noise."""
    seen: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: seen.append(unraisable.exc_value))
    node_main.quiet_interrupts_in_finalizers()
    node_main.quiet_interrupts_in_finalizers()  # idempotent: one wrapper

    class Finalizes:
        def __init__(self, error: BaseException) -> None:
            self.error = error

        def __del__(self) -> None:
            raise self.error

    Finalizes(KeyboardInterrupt())
    Finalizes(ValueError("a real bug"))
    assert [type(e) for e in seen] == [ValueError]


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


def test_a_node_awaiting_its_domain_joins_the_one_it_is_given(monkeypatch: pytest.MonkeyPatch) -> None:
    """evaluate's warm start: the domain comes on standard input, after the node's imports."""
    import io
    import os

    monkeypatch.setattr("sys.stdin", io.StringIO(f"{node_main.DOMAIN_LINE}57\n"))
    monkeypatch.setenv("ROS_DOMAIN_ID", "3")  # run_node sets it: restored for the tests after this one
    joined = []

    def spin(node: Node) -> None:
        joined.append((node.context.get_domain_id(), os.environ["ROS_DOMAIN_ID"]))

    assert node_main.run_node("probe", lambda: Node("probe"), spin, (ValueError,), [node_main.AWAIT_DOMAIN]) == 0
    assert joined == [(57, "57")]


def test_a_node_whose_input_ends_before_a_domain_exits_0_without_joining_one(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    built = []
    code = node_main.run_node(
        "probe", lambda: built.append(1), lambda node: None, (ValueError,), [node_main.AWAIT_DOMAIN]
    )
    assert code == 0 and built == [] and not rclpy.ok()


def test_a_malformed_domain_line_exits_2_naming_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO("domain 57\n"))
    code = node_main.run_node(
        "probe", lambda: Node("probe"), lambda node: None, (ValueError,), [node_main.AWAIT_DOMAIN]
    )
    assert code == node_main.EXIT_CONFIG_ERROR and not rclpy.ok()
    assert "probe: error: --await-domain expects 'parameters written' or 'ROS_DOMAIN_ID=<n>'" in capsys.readouterr().err


@pytest.mark.parametrize("module", ["selfmon_ros.sim_node", "selfmon_ros.agent_node"])
def test_a_node_process_ends_with_mains_status_and_its_error_line(module: str, tmp_path) -> None:
    """``python -m`` ends a node with ``exit_now``: the status is main's, and what it said is in its output."""
    import subprocess
    import sys

    from selfmon_ros.ros_env import loopback_env

    command = [sys.executable, "-m", module, node_main.AWAIT_DOMAIN, "--ros-args", "--params-file", "none.yaml"]
    ended = subprocess.run(command, input="", env=loopback_env(), capture_output=True, text=True, timeout=60)
    assert ended.returncode == 0 and ended.stderr == ""
    malformed = subprocess.run(
        command, input="domain 57\n", env=loopback_env(), capture_output=True, text=True, timeout=60
    )
    assert malformed.returncode == node_main.EXIT_CONFIG_ERROR
    assert malformed.stderr.endswith("on standard input, got 'domain 57\\n'\n"), malformed.stderr


def test_log_writes_rclpys_line_at_its_severity_and_skips_what_the_level_hides(
    capfd: pytest.CaptureFixture[str],
) -> None:
    from rclpy.logging import LoggingSeverity

    rclpy.init(args=[])
    try:
        node = Node("logging_probe")
        node.get_logger().info("through rclpy")
        node_main.log(node.get_logger(), LoggingSeverity.WARN, "a warning")
        node_main.log(node.get_logger(), LoggingSeverity.INFO, "an info")
        node_main.log(node.get_logger(), LoggingSeverity.DEBUG, "hidden")  # the default level is INFO
        node.destroy_node()
    finally:
        rclpy.shutdown()
    lines = [line.split("] ", 2) for line in capfd.readouterr().err.splitlines() if "logging_probe" in line]
    assert [(line[0], line[2]) for line in lines] == [
        ("[INFO", "[logging_probe]: through rclpy"),
        ("[WARN", "[logging_probe]: a warning"),
        ("[INFO", "[logging_probe]: an info"),
    ]


SPECS = {
    "max_steps": node_main.ParameterSpec(10, "steps"),
    "split": node_main.ParameterSpec("val_unseen", "split"),
    "episodes": node_main.ParameterSpec(node_main.Parameter.Type.STRING_ARRAY, "ids"),
    "features": node_main.ParameterSpec(node_main.Parameter.Type.STRING_ARRAY, "files"),
}


def _params_file(tmp_path) -> str:
    path = tmp_path / "probe.params.yaml"
    path.write_text("probe:\n  ros__parameters:\n    max_steps: 7\n    episodes: [a, b]\n")
    return str(path)


def test_parameter_values_read_from_a_params_file_are_what_the_node_declares(tmp_path) -> None:
    """What a waiting node prepares from: the values it then declares (defaults, empty lists included)."""
    from pathlib import Path

    params_file = _params_file(tmp_path)
    rclpy.init(args=["--ros-args", "--params-file", params_file])
    try:
        node = Node("probe")
        declared = node_main.declare_parameters(node, SPECS)
        node.destroy_node()
    finally:
        rclpy.shutdown()
    read = node_main.parameter_values(SPECS, Path(params_file), "probe")
    assert read == declared == {"max_steps": 7, "split": "val_unseen", "episodes": ("a", "b"), "features": ()}


def test_a_waiting_node_is_built_with_what_it_prepared_from_its_params_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    import io
    from pathlib import Path

    params_file = _params_file(tmp_path)
    lines = f"{node_main.PREPARE_LINE}\n{node_main.DOMAIN_LINE}58\n"
    monkeypatch.setenv("ROS_DOMAIN_ID", "3")  # run_node sets it: restored for the tests after this one
    built = []

    def build(prepared=None) -> Node:
        built.append(prepared)
        return Node("probe")

    args = [node_main.AWAIT_DOMAIN, "--ros-args", "--params-file", params_file]
    for prepare, expected in (
        (lambda path: ("loaded", path), ("loaded", Path(params_file))),
        (lambda path: 1 / 0, None),  # a failed preparation: the node loads everything once built
    ):
        monkeypatch.setattr("sys.stdin", io.StringIO(lines))
        assert node_main.run_node("probe", build, lambda node: None, (ValueError,), args, prepare=prepare) == 0
        assert built.pop() == expected


def test_what_was_prepared_is_used_only_for_the_configuration_it_was_loaded_for() -> None:
    loads, discarded = [], []

    def load(config: str) -> str:
        loads.append(config)
        return f"loaded {config}"

    assert node_main.loaded_for(("a", "ready a"), "a", load, discarded.append) == "ready a" and loads == []
    assert node_main.loaded_for(("a", "ready a"), "b", load, discarded.append) == "loaded b"
    assert loads == ["b"] and discarded == ["ready a"]  # what was loaded for another configuration is freed
    assert node_main.loaded_for(None, "c", load) == "loaded c"
