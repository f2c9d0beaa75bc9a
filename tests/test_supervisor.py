"""evaluate's warm start: nodes started before the run has a domain, and what a run that never
begins leaves behind (nothing: no node process, no log, no params file, no directory it made)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from selfmon_ros import evaluate
from selfmon_ros.ros_env import loopback_env
from selfmon_ros.supervisor import StopRequest, Supervisor

pytestmark = pytest.mark.ros


def _processes_naming(text: str) -> list[int]:
    """Live processes whose command line contains ``text`` (a test's own temporary path)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in command and state != "Z":
            found.append(int(pid))
    return found


def test_waiting_nodes_are_given_their_params_files_and_an_abandoned_run_leaves_nothing(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    stop = StopRequest()
    try:
        supervisor = Supervisor(logs, stop)
        supervisor.prestart(loopback_env())
        assert set(supervisor.waiting) == {"agent", "sim"}
        assert all(child.alive() for child in supervisor.waiting.values())
        # Files that load nothing: each node's preparation fails, which is not an error before it is built.
        supervisor.prepare(lambda name, restarts: {"checkpoint" if name == "agent" else "dataset_dir": "/no/such"})
        assert sorted(p.name for p in logs.iterdir()) == [
            "agent.log",
            "agent.params.yaml",
            "sim.log",
            "sim.params.yaml",
        ]
        assert "/no/such" in (logs / "sim.params.yaml").read_text()
        children = list(supervisor.waiting.values())
        supervisor.abandon()
    finally:
        stop.restore()
    assert all(child.process.returncode is not None for child in children)
    assert list(logs.iterdir()) == [] and not _processes_naming(str(logs))


def test_an_earlier_runs_files_are_never_overwritten_by_a_run_that_may_not_begin(tmp_path: Path) -> None:
    for name in ("agent.log", "sim.params.yaml"):
        logs = tmp_path / name
        logs.mkdir()
        (logs / name).write_text("an earlier run's\n")
        supervisor = Supervisor(logs, stop=None)  # type: ignore[arg-type]  (not started: no signals)
        supervisor.prestart(loopback_env())
        assert supervisor.waiting == {}  # its nodes will start cold, once the run has begun
        supervisor.abandon()
        assert (logs / name).read_text() == "an earlier run's\n"


def test_an_unexpected_error_before_the_run_begins_leaves_no_node_and_no_directory(
    tiny, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Any error, not only bad data: the waiting nodes are gone and the directories evaluate made removed."""

    def broken(args):
        raise RuntimeError("an error nobody expected")

    monkeypatch.setattr(evaluate, "_run_inputs", broken)
    bag = tmp_path / "runs" / "bag"
    argv = ["--dataset", str(tiny.root), "--checkpoint", str(tiny.checkpoint), "--bag", str(bag)]
    with pytest.raises(RuntimeError, match="nobody expected"):
        evaluate.run_live(evaluate._checked(evaluate.build_parser().parse_args(argv)))
    assert not (tmp_path / "runs").exists() and not _processes_naming(str(tmp_path))
