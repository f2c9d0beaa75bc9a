"""Node processes of a run, supervised the way a launch file would: start, watch, restart, stop.

Each node runs as a child process with its parameters in a params file and its output in
a log. A child dies with its parent even on ``kill -9`` of the parent (Linux
``PR_SET_PDEATHSIG``, set in the child before it runs the node); a child that dies is
restarted (up to ``MAX_RESPAWNS`` times) unless it refused its configuration (exit 2); the
run has a deadline past which it stops naming what is missing.

The first children start before the run has a domain (:meth:`Supervisor.prestart`): they
import their code (torch alone takes seconds) while the evaluator looks for a free domain,
then wait, before ``rclpy.init``, for the domain on their standard input
(:data:`selfmon_ros.node_main.AWAIT_DOMAIN`), loading their data once their params files
are written. A run that ends before it begins kills them: they never joined a domain, and
their logs and params files are removed.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from graph_sim.command import EXIT_USAGE
from selfmon_ros import messages
from selfmon_ros.node_main import AWAIT_DOMAIN, DOMAIN_LINE, PREPARE_LINE
from selfmon_ros.recorder import PROG, Recording

START_TIMEOUT_S = 60.0  # process start + discovery on a loaded machine
MAX_RESPAWNS = 5  # restarts of each child per run
DEADLINE_GRACE_S = 10.0  # beyond the run's steps: delivery, the last episode's result
PR_SET_PDEATHSIG = 1  # linux/prctl.h
EXIT_TIMEOUT_S = 15.0
LAST_MESSAGES_GRACE_S = 0.5  # after the last result: the agent's /progress and /text_attention of it
QUIET_S = 0.1  # ... taken until the nodes have been quiet this long (within that grace)
LOG_TAIL_LINES = 20
CHILD_CHECK_PERIOD_S = 0.1  # how often the run loop asks whether a child has exited (a waitpid each)
NODE_MODULES = {"sim": "selfmon_ros.sim_node", "agent": "selfmon_ros.agent_node"}


class RunError(RuntimeError):
    """The run could not finish (a child died, discovery timed out); the message says why."""


class StopRequest:
    """Ctrl-C (SIGINT) and ``kill`` (SIGTERM) as a flag the run loop polls.

    A KeyboardInterrupt raised by the default handler may surface inside an rclpy call
    (as a RuntimeError from its bindings); polling a flag stops the loop between calls.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous = {number: signal.signal(number, self._handle) for number in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)


@dataclass
class Child:
    """A node running as a child process, its output in a log file."""

    name: str
    process: subprocess.Popen[bytes]
    log_path: Path
    interrupted: bool = False

    def alive(self) -> bool:
        return self.process.poll() is None

    def log_tail(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-LOG_TAIL_LINES:])

    def tell(self, line: str, last: bool = False) -> None:
        """One line to a child of :meth:`Supervisor.prestart` (``last``: then its input ends)."""
        stdin = self.process.stdin
        if stdin is None:
            return
        try:
            stdin.write(f"{line}\n".encode())
            stdin.flush()
            if last:
                self.process.stdin = None
                stdin.close()
        except BrokenPipeError:  # it died waiting: the run loop finds it dead and restarts it
            self.process.stdin = None

    def interrupt(self) -> None:
        """SIGINT, what Ctrl-C sends (once: a second one would cut a node's clean stop short)."""
        if self.alive() and not self.interrupted:
            self.process.send_signal(signal.SIGINT)
            self.interrupted = True

    def stop(self) -> int:
        """SIGINT (unless sent already), then SIGKILL if it does not exit in time; the exit code."""
        self.interrupt()
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(timeout=EXIT_TIMEOUT_S)


def node_command(name: str, params_file: Path, await_domain: bool = False) -> list[str]:
    """The node's command line, its parameters in the ROS 2 params file ``params_file``.

    Without ``/rosout``: nobody else is on the run's domain to read it, the node's log file
    has every line, and a publication per line is work on the path of every step.
    """
    waits = [AWAIT_DOMAIN] if await_domain else []
    ros_args = ["--ros-args", "--disable-rosout-logs", "--params-file", str(params_file)]
    return [sys.executable, "-m", NODE_MODULES[name], *waits, *ros_args]


def write_params(name: str, parameters: Mapping[str, Any], params_file: Path) -> None:
    """The params file of node ``name`` (kept with the logs: what the node was given)."""
    params_file.write_text(yaml.safe_dump({name: {"ros__parameters": dict(parameters)}}, sort_keys=False))


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the evaluator dies, even by SIGKILL (Linux)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() == 1:  # the evaluator died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def start_child(
    name: str,
    command: list[str],
    log_dir: Path,
    environment: Mapping[str, str],
    attempt: int = 0,
    await_domain: bool = False,
) -> Child:
    log_path = log_dir / (f"{name}.log" if attempt == 0 else f"{name}.{attempt}.log")
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            command,
            env=dict(environment),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if await_domain else subprocess.DEVNULL,
            preexec_fn=_die_with_parent if sys.platform == "linux" else None,
            process_group=0,  # a terminal's Ctrl-C reaches evaluate alone, which stops them one at a time
        )
    return Child(name, process, log_path)


class ChildConfigError(RunError):
    """A node refused its parameters or data (exit status 2) -- not worth a restart."""


class Supervisor:
    """Starts the agent and the sim, restarts a child that dies, watches the deadline and clashes."""

    def __init__(self, log_dir: Path, stop: StopRequest) -> None:
        self.log_dir, self.stop = log_dir, stop
        self.children: dict[str, Child] = {}
        self.restarts = {"agent": 0, "sim": 0}
        self.waiting: dict[str, Child] = {}  # started by prestart(), not yet given a domain
        self.prepared: set[str] = set()  # waiting nodes whose params files are written (prepare())
        self.parameters: Callable[[str, int], Mapping[str, Any]] = lambda name, restarts: {}  # given by prepare()
        # Given by start():
        self.environment: Mapping[str, str] = {}
        self.recording: Recording | None = None
        self.expected: Sequence[str] = ()
        self.seen: set[str] = set()

    def _params_file(self, name: str, restarts: int) -> Path:
        return self.log_dir / f"{name}{f'.{restarts}' if restarts else ''}.params.yaml"

    def prestart(self, environment: Mapping[str, str]) -> None:
        """Start both nodes waiting for their domain (see the module docstring).

        Only where none of their logs and params files exists yet: an earlier run's files in
        ``log_dir`` are never overwritten by a run that may not begin (that run then starts its
        nodes in :meth:`start`).
        """
        files = [path for name in self.restarts for path in (self.log_dir / f"{name}.log", self._params_file(name, 0))]
        if any(path.exists() for path in files):
            return
        for name in self.restarts:
            command = node_command(name, self._params_file(name, 0), await_domain=True)
            self.waiting[name] = start_child(name, command, self.log_dir, environment, await_domain=True)

    def prepare(self, parameters: Callable[[str, int], Mapping[str, Any]]) -> None:
        """The nodes' parameters: ``parameters(name, restarts)`` are node ``name``'s on its ``restarts``-th
        restart. The waiting nodes' params files are written, and they load their data while the domain is found."""
        self.parameters = parameters
        for name, child in self.waiting.items():
            write_params(name, parameters(name, 0), self._params_file(name, 0))
            child.tell(PREPARE_LINE)
        self.prepared = set(self.waiting)

    def abandon(self) -> None:
        """The run ends before it begins: the waiting children are killed unjoined, their files removed."""
        waiting, self.waiting = self.waiting, {}
        for name, child in waiting.items():
            child.process.kill()  # it joined no domain and holds nothing but its imports and data
            child.process.communicate(timeout=EXIT_TIMEOUT_S)  # and closes our end of its input
            child.log_path.unlink(missing_ok=True)
            self._params_file(name, 0).unlink(missing_ok=True)

    def _start(self, name: str) -> None:
        restarts = self.restarts[name]
        params_file = self._params_file(name, restarts)
        waiting = self.waiting.pop(name, None)
        if waiting is None or name not in self.prepared:
            write_params(name, self.parameters(name, restarts), params_file)
        if waiting is not None:
            waiting.tell(f"{DOMAIN_LINE}{self.recording.domain_id}", last=True)
            self.children[name] = waiting
            return
        command = node_command(name, params_file)
        self.children[name] = start_child(name, command, self.log_dir, self.environment, restarts)

    def start(
        self, environment: Mapping[str, str], recording: Recording, expected: Sequence[str], seen: set[str]
    ) -> None:
        """Start both nodes at once (or release the waiting ones), with the parameters given to
        :meth:`prepare`, and spin until the recorder sees the publishers of each.

        No episode starts before the recorder reads every topic: each node is told of one
        recorder (its ``recorders`` parameter), the sim waits for it before its first episode
        and the agent before it advertises the answers the sim waits for.
        """
        self.environment, self.recording = environment, recording
        self.expected, self.seen = expected, seen
        waiting = {
            "agent": (messages.TOPIC_PROGRESS, messages.TOPIC_TEXT_ATTENTION),
            "sim": (messages.TOPIC_NAVIGABLE, messages.TOPIC_EPISODE_RESULT),
        }
        for name in waiting:
            self._start(name)
        deadline = time.monotonic() + START_TIMEOUT_S
        while waiting:
            self.stop.check()
            for name, topics in list(waiting.items()):
                if self.recording.publishers_of(*topics):
                    del waiting[name]
                elif not self.children[name].alive():
                    self._restart(name, f"before the {name}'s publishers appeared")
                    deadline = time.monotonic() + START_TIMEOUT_S
            if waiting and time.monotonic() > deadline:
                raise RunError(f"no publishers of the {' or the '.join(waiting)} within {START_TIMEOUT_S:g} s")
            self.recording.spin()

    def _restart(self, name: str, when: str) -> None:
        """Start ``name`` again, unless it refused its configuration or was restarted too often."""
        child = self.children[name]
        code = child.process.returncode
        if code == EXIT_USAGE or self.restarts[name] >= MAX_RESPAWNS:
            message = f"the {name} exited with code {code} {when}; last lines of {child.log_path}:\n{child.log_tail()}"
            raise (ChildConfigError if code == EXIT_USAGE else RunError)(message)
        self.restarts[name] += 1
        print(
            f"{PROG}: warning: the {name} exited with code {code} {when}; "
            f"restarting it ({self.restarts[name]} of at most {MAX_RESPAWNS})",
            file=sys.stderr,
        )
        self._start(name)

    def run_until_done(self, deadline: float, deadline_s: float) -> None:
        checked_at = -CHILD_CHECK_PERIOD_S
        while len(self.seen) < len(self.expected):
            self.stop.check()
            self.recording.spin()
            if self.recording.clashes:
                raise RunError(
                    f"another sim shares ROS_DOMAIN_ID {self.recording.domain_id}: "
                    f"{messages.quote(self.recording.clashes[0], 400)}"
                )
            now = time.monotonic()
            if now > deadline:
                missing = [i for i in self.expected if i not in self.seen]
                raise RunError(
                    f"the run's deadline ({deadline_s:.0f} s = episodes x (max_steps + 1) x "
                    f"step_timeout + {DEADLINE_GRACE_S:g} s, plus restarts) passed with "
                    f"{len(missing)} of {len(self.expected)} episodes without a result: "
                    f"{missing[:10]}{' ...' if len(missing) > 10 else ''}"
                )
            if now - checked_at < CHILD_CHECK_PERIOD_S:  # the loop turns once per batch of messages: not a waitpid each
                continue
            checked_at = now
            for name, child in list(self.children.items()):
                if child.alive():
                    continue
                self.recording.spin_for(LAST_MESSAGES_GRACE_S)  # what it sent before exiting
                if len(self.seen) >= len(self.expected):
                    return
                self._restart(name, f"after {len(self.seen)} of {len(self.expected)} episodes")
                deadline += START_TIMEOUT_S
        self.recording.spin_until_quiet(QUIET_S, LAST_MESSAGES_GRACE_S)

    def stop_all(self) -> dict[str, int]:
        """Stop every child, the sim first, each gone before the next is told; their exit codes.

        One at a time: Fast DDS 2.14 can deadlock in a participant's destruction while it is
        removing another participant that is leaving too (a node then hangs until killed).
        """
        self.abandon()  # any still waiting (an interrupt during start)
        order = sorted(self.children, key=lambda name: name != "sim")
        return {name: self.children[name].stop() for name in order}
