"""evaluate's domain probe: another process's endpoints mark a domain busy before its node names arrive,
and the recorder's own endpoints never do."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from selfmon_ros.bag import TOPIC_TYPES, BagWriter
from selfmon_ros.recorder import DOMAIN_PROBE_S, DomainInUse, Recording, free_domain_recording
from selfmon_ros.ros_env import loopback_env
from selfmon_ros.supervisor import StopRequest

pytestmark = pytest.mark.ros

SQUATTER = """
import rclpy, sys, time
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("squatter")
node.create_publisher(String, "/squatters_topic", 10)
print("up", flush=True)
time.sleep(120)
"""


def _probe_domain(offset: int) -> int:
    """A domain of this test run's own, beside the one the other tests use."""
    return 180 + (int(os.environ["ROS_DOMAIN_ID"]) + offset) % 50


def test_the_recorders_own_endpoints_are_not_foreign_and_a_free_domain_is_taken(tmp_path: Path) -> None:
    domain = _probe_domain(0)
    stop = StopRequest()
    try:
        recording = free_domain_recording(domain, stop)
    finally:
        stop.restore()
    try:
        writer = BagWriter(tmp_path / "bag", dict(TOPIC_TYPES)).open()
        recording.record(writer, set(), lambda result: None)
        deadline = time.monotonic() + DOMAIN_PROBE_S
        while time.monotonic() < deadline:
            recording.spin()
        assert recording.foreign_topics() == [] and recording.other_nodes() == []
        writer.close()
    finally:
        recording.close()


def test_a_domain_with_another_process_is_busy_by_its_endpoints_and_named_by_its_node() -> None:
    domain = _probe_domain(1)
    squatter = subprocess.Popen(
        [sys.executable, "-c", SQUATTER], env=loopback_env(domain_id=domain), stdout=subprocess.PIPE, text=True
    )
    stop = StopRequest()
    try:
        assert squatter.stdout.readline().strip() == "up"
        recording = Recording(domain)
        try:
            deadline = time.monotonic() + 10.0
            while not recording.foreign_topics() and time.monotonic() < deadline:
                recording.spin()
            assert "/squatters_topic" in recording.foreign_topics()
        finally:
            recording.close()
        with pytest.raises(DomainInUse, match=rf"ROS_DOMAIN_ID {domain} .*/squatter"):
            free_domain_recording(domain, stop)
    finally:
        stop.restore()
        squatter.kill()
        squatter.wait()


def test_the_recorder_leaves_after_the_processes_it_still_hears(monkeypatch: pytest.MonkeyPatch) -> None:
    recording = Recording(_probe_domain(2))
    endpoints = [["/chosen_batch", "/navigable_batch"], ["/navigable_batch"], [], []]  # two peers leave...
    nodes = [["/sim"], []]  # ...and a leaving participant's node goes after its endpoints
    spins: list[float] = []
    monkeypatch.setattr(recording, "foreign_topics", lambda: endpoints.pop(0) if endpoints else [])
    monkeypatch.setattr(recording, "other_nodes", lambda: nodes.pop(0) if nodes else [])
    monkeypatch.setattr(recording, "spin", lambda seconds: spins.append(seconds))
    recording.close(peers_gone_s=60.0)
    # What came meanwhile is taken at once, then once per round while anything of the peers is heard.
    assert len(spins) == 4 and spins[0] == 0.0 and endpoints == [] and nodes == []
    assert not recording.context.ok()


def test_a_peer_that_never_leaves_holds_the_recorder_up_to_its_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    recording = Recording(_probe_domain(3))
    monkeypatch.setattr(recording, "foreign_topics", lambda: ["/navigable_batch"])  # a killed node's, until its lease
    recording.close(peers_gone_s=0.3)
    assert not recording.context.ok()  # it left all the same


def test_the_sim_is_stopped_first_and_each_node_is_gone_before_the_next_is_told(tmp_path: Path) -> None:
    from selfmon_ros.supervisor import Supervisor

    events: list[str] = []

    class Child:
        def __init__(self, name: str) -> None:
            self.name = name

        def stop(self) -> int:
            events.append(f"{self.name} stopped")
            return 0

    stop = StopRequest()
    try:
        supervisor = Supervisor(tmp_path, stop)
        supervisor.children = {"agent": Child("agent"), "sim": Child("sim")}  # the order they are started in
        assert supervisor.stop_all() == {"sim": 0, "agent": 0}
    finally:
        stop.restore()
    assert events == ["sim stopped", "agent stopped"]


def test_another_runs_recorder_alone_on_a_domain_makes_it_busy() -> None:
    """Two runs from one shell try the same domains in the same order: a recorder must see the other's."""
    domain = _probe_domain(4)
    other = "import sys, time; from selfmon_ros.recorder import Recording; r = Recording(int(sys.argv[1])); "
    other += "print('up', flush=True); time.sleep(120)"
    recorder = subprocess.Popen(
        [sys.executable, "-c", other, str(domain)],
        env=loopback_env(domain_id=domain),
        stdout=subprocess.PIPE,
        text=True,
    )
    stop = StopRequest()
    try:
        assert recorder.stdout.readline().strip() == "up"
        with pytest.raises(DomainInUse, match=rf"/evaluate_recorder_{recorder.pid}"):
            free_domain_recording(domain, stop)
    finally:
        stop.restore()
        recorder.kill()
        recorder.wait()
