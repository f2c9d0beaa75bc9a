"""What every node shares: its parameters, its topic endpoints, and ``main()``: init, build,
spin, stop cleanly on Ctrl-C, shut down.

Building the node is where bad parameters and data files are found; those end the
process with exit status 2 and a one-line message naming what was wrong, not a traceback.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import rclpy
import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription

from graph_sim.command import EXIT_USAGE, skip_collection_at_exit
from selfmon_ros.messages import UNSCORED_TOPICS
from selfmon_ros.ros_messages import qos_profile

INT64_MAX = 2**63 - 1
EXIT_CONFIG_ERROR = EXIT_USAGE  # graph_sim.command's: the same statuses everywhere

NodeT = TypeVar("NodeT", bound=Node)


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: its default (for a list, its type), what it means, its range.

    The description is the one place a parameter is explained: it is what
    ``ros2 param describe`` shows, and the YAML files in config/ and the README point here.
    Most parameters are read once, at start (read-only); the few a running node applies are
    declared writable and validated by the node.
    """

    default: Any
    description: str
    minimum: float | None = None  # the descriptor's range starts here (inclusive)
    read_only: bool = True


# Parameters of the sim and the agent alike: each waits for a recorder's readers of its topics.
RECORDERS = ParameterSpec(
    0,
    "readers of every topic the node publishes (a bag recorder, as evaluate runs one) to wait for, besides the "
    "agent's, before the first message of an episode goes out: the sim holds its first episode, the agent its "
    "/chosen_viewpoint (which a sim waits for), until each topic has matched that many subscribers, because "
    "volatile topics are not repeated for a late reader",
    minimum=0,
)
UNRECORDED_TOPICS = ParameterSpec(
    Parameter.Type.STRING_ARRAY,
    "topics the recorders counted in 'recorders' leave out (evaluate --exclude-topics): not waited for; "
    f"only {', '.join(UNSCORED_TOPICS)}",
)


def readers_matched(publishers: Iterable[Publisher], readers: int, unrecorded: Collection[str] = ()) -> bool:
    """Whether every publisher (but those of ``unrecorded`` topics) has matched ``readers`` subscriptions."""
    return all(p.get_subscription_count() >= readers for p in publishers if p.topic_name not in unrecorded)


def minimums(specs: Mapping[str, ParameterSpec]) -> dict[str, float]:
    """The minimum of every parameter that has one (for ``messages.check_minimums``)."""
    return {name: spec.minimum for name, spec in specs.items() if spec.minimum is not None}


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if isinstance(spec.default, bool) or spec.minimum is None:
        return descriptor
    if isinstance(spec.default, int):
        descriptor.integer_range = [IntegerRange(from_value=int(spec.minimum), to_value=INT64_MAX, step=1)]
    else:
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.minimum), to_value=math.inf)]
    return descriptor


def declare_parameters(node: Node, specs: Mapping[str, ParameterSpec]) -> dict[str, Any]:
    """Declare every parameter with its descriptor and return their values.

    An unset list parameter (or ``[]`` in a params file) reads as None: it becomes an empty tuple.
    A value outside its range is refused in the words ``messages.check_minimums`` uses.
    """
    values: dict[str, Any] = {}
    for name, spec in specs.items():
        try:
            value = node.declare_parameter(name, spec.default, _descriptor(spec)).value
        except InvalidParameterValueException as error:
            raise ValueError(f"parameter '{name}' must be >= {spec.minimum} ({error})") from None
        values[name] = _as_declared(spec, value)
    return values


def _as_declared(spec: ParameterSpec, value: Any) -> Any:
    """A parameter's value as the node reads it: an unset or empty list is an empty tuple."""
    return tuple(value or ()) if spec.default is Parameter.Type.STRING_ARRAY else value


# A publisher without rclpy's default event handlers (a warning when a reader of an
# incompatible QoS or type appears): a reader with rclpy's defaults warns on its own side
# (ros2 topic echo, RViz; evaluate's recorder has no executor and warns of nothing), while
# the publisher's two are walked, in Python, on every turn of the executor. Without them a
# 540-episode evaluate took 2.1-2.2 s (8-10% of its CPU) less. Subscriptions keep theirs.
QUIET_PUBLISHER_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)


def publisher(node: Node, kind: type, topic: str, qos: QoSProfile | None = None) -> Publisher:
    """A publisher of ``topic`` with the QoS of the topic contract (or ``qos``)."""
    return node.create_publisher(kind, topic, qos or qos_profile(topic), event_callbacks=QUIET_PUBLISHER_EVENTS)


def subscriber(node: Node, kind: type, topic: str, callback: Callable[[Any], None]) -> Subscription:
    """A subscription to ``topic`` with the QoS of the topic contract."""
    return node.create_subscription(kind, topic, callback, qos_profile(topic))


def log(logger: RcutilsLogger, severity: LoggingSeverity, text: str) -> None:
    """``text`` in ``logger``'s log at ``severity``, through rcutils as ``logger.info()`` & co. do.

    rclpy's methods look their caller up on every call (``inspect`` and ``realpath`` of each
    frame: 0.45 ms a line against 0.007 ms here; with 64 episodes at once 0.33 s of the agent's
    time per 540 episodes) and fix a call site's severity at its first call. Here the caller is the calling frame as
    it is; no logging filters (``once``, ``throttle``) are needed by these nodes.
    """
    if logger.is_enabled_for(severity):
        caller = sys._getframe(1)
        code = caller.f_code
        rclpy_implementation.rclpy_logging_rcutils_log(
            severity, logger.name, text, code.co_name, code.co_filename, caller.f_lineno
        )


# A node started with AWAIT_DOMAIN (evaluate's warm start, selfmon_ros.supervisor) imports its
# code, then reads lines on its standard input before it joins a domain: PREPARE_LINE once its
# params file is written (it loads its data from it: run_node's ``prepare``), then
# "ROS_DOMAIN_ID=<n>", the domain it joins. At the end of its input it exits, having joined none.
AWAIT_DOMAIN = "--await-domain"
PREPARE_LINE = "parameters written"
DOMAIN_LINE = "ROS_DOMAIN_ID="


def parameter_values(specs: Mapping[str, ParameterSpec], params_file: Path, node_name: str) -> dict[str, Any]:
    """The values :func:`declare_parameters` gives a node whose only parameters are ``params_file``'s,
    read before the node exists (what its ``prepare`` loads from; the node checks them once declared)."""
    document = yaml.safe_load(params_file.read_text()) or {}
    given = (document.get(node_name) or {}).get("ros__parameters") or {}
    listed = Parameter.Type.STRING_ARRAY
    return {
        name: _as_declared(spec, given.get(name, None if spec.default is listed else spec.default))
        for name, spec in specs.items()
    }


ConfigT = TypeVar("ConfigT")
LoadedT = TypeVar("LoadedT")
Prepared = tuple[ConfigT, LoadedT]  # what a node's prepare loaded, and the configuration it loaded it for


def preparing(
    specs: Mapping[str, ParameterSpec],
    node_name: str,
    configure: Callable[..., ConfigT],
    load: Callable[[ConfigT], LoadedT],
) -> Callable[[Path], Prepared]:
    """A node's ``prepare`` for :func:`run_node`: its configuration from its params file, and ``load`` of it."""

    def prepare(params_file: Path) -> Prepared:
        config = configure(**parameter_values(specs, params_file, node_name))
        return config, load(config)

    return prepare


def loaded_for(
    prepared: Prepared | None,
    config: ConfigT,
    load: Callable[[ConfigT], LoadedT],
    discard: Callable[[LoadedT], None] | None = None,
) -> LoadedT:
    """What ``prepare`` loaded, if it was for ``config`` (the declared one); else ``load(config)``.

    ``discard`` frees what was loaded for another configuration (open files).
    """
    if prepared is not None and prepared[0] == config:
        return prepared[1]
    if prepared is not None and discard is not None:
        discard(prepared[1])
    return load(config)


def _params_file(args: Sequence[str]) -> Path | None:
    """The ``--params-file`` of a node's ROS arguments, if it has one."""
    flag = "--params-file"
    return Path(args[args.index(flag) + 1]) if flag in args[:-1] else None


def _await_domain(args: Sequence[str], prepare: Callable[[Path], Any] | None) -> tuple[int | None, Any]:
    """The domain a waiting node is given, and what ``prepare`` loaded meanwhile; None if its input ends first.

    ``prepare`` failing is not an error here: the node then loads everything once built, and
    reports what is wrong in its own words.
    """
    prepared = None
    while True:
        try:
            line = sys.stdin.readline()
        except KeyboardInterrupt:
            return None, None
        text = line.strip()
        if not line:
            return None, None
        if text == PREPARE_LINE:
            params_file = _params_file(args)
            if prepare is not None and params_file is not None and prepared is None:  # once
                try:
                    prepared = prepare(params_file)
                except KeyboardInterrupt:
                    return None, None
                except Exception:  # noqa: BLE001  (found again, and said, by the node itself)
                    prepared = None
            continue
        if text.startswith(DOMAIN_LINE) and text[len(DOMAIN_LINE) :].isdigit():
            return int(text[len(DOMAIN_LINE) :]), prepared
        raise ValueError(
            f"{AWAIT_DOMAIN} expects '{PREPARE_LINE}' or '{DOMAIN_LINE}<n>' on standard input, got {line!r}"
        )


SHUTDOWN_GRACE_S = 2.0  # how long a RuntimeError may precede the Ctrl-C shutdown it comes from


def _context_goes_down(grace_s: float) -> bool:
    """Whether the default context is shut down now or within ``grace_s`` (a Ctrl-C on its way)."""
    deadline = time.monotonic() + grace_s
    try:
        while rclpy.ok():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
    except KeyboardInterrupt:  # the Ctrl-C itself reached Python meanwhile
        return True
    return True


def quiet_interrupts_in_finalizers() -> None:
    """Print no traceback for a Ctrl-C that lands in a finalizer (rclpy's ``Future.__del__``
    during a spin, say): Python drops it there anyway, and rclpy's own handler has shut the
    context down, so the node stops all the same. Any other unraisable error is reported as before.
    """
    previous = sys.unraisablehook
    if getattr(previous, "quiet_interrupts", False):
        return

    def hook(unraisable: Any) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous(unraisable)

    hook.quiet_interrupts = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def run_node(
    name: str,
    build: Callable[..., NodeT],
    spin: Callable[[NodeT], None],
    config_errors: tuple[type[BaseException], ...],
    args: Sequence[str] | None = None,
    prepare: Callable[[Path], Any] | None = None,
) -> int:
    """Run one node until ``spin`` returns or Ctrl-C; 0 on a clean stop, 2 on a config error.

    Started with :data:`AWAIT_DOMAIN`, the node may be given what ``prepare(params_file)``
    loaded before it joined its domain: ``build(prepared)``, which uses it only if its
    declared parameters are the ones it was loaded for.
    """
    skip_collection_at_exit()
    quiet_interrupts_in_finalizers()
    args = list(sys.argv if args is None else args)
    prepared = None
    if AWAIT_DOMAIN in args:
        args.remove(AWAIT_DOMAIN)
        try:
            domain_id, prepared = _await_domain(args, prepare)
        except ValueError as error:
            print(f"{name}: error: {error}", file=sys.stderr)
            return EXIT_CONFIG_ERROR
        if domain_id is None:
            return 0
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)  # what the node says of its domain, and rcl reads
    rclpy.init(args=args)
    node: NodeT | None = None
    try:
        try:
            node = build() if prepared is None else build(prepared)
            prepared = None  # what the node did not take is freed now, not at exit
        except config_errors as error:  # bad parameters or files: say which, no traceback
            print(f"{name}: error: {error}", file=sys.stderr)
            return EXIT_CONFIG_ERROR
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # Ctrl-C shuts the context down under a message the executor is taking, and rclpy
        # reports that as a RuntimeError: a clean stop. The error can come a moment before the
        # signal handler has finished shutting the context down, so give it that moment.
        # Anything else is a real error.
        if not _context_goes_down(SHUTDOWN_GRACE_S):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def exit_now(status: int) -> NoReturn:
    """End a node's process with ``status`` once :func:`run_node` has returned, skipping the interpreter's teardown.

    By then the node is destroyed and rclpy shut down (its log files closed); what is left is
    module teardown, torch's included: 0.2 s of each node's stop that ``evaluate`` waits for
    at the end of every run. Used by ``python -m`` (how ``evaluate`` starts its nodes); the
    console scripts exit the usual way.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    ctypes.CDLL(None).fflush(None)  # C streams too (rcutils logs to stdout with RCUTILS_LOGGING_USE_STDOUT=1)
    os._exit(status)
