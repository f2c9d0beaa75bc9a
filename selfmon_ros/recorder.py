"""The in-process recorder of a run: every topic of the project written to a bag as it arrives.

It listens before it records: a domain with other nodes on it is not the run's (two runs
from one shell would take each other's messages), so :func:`free_domain_recording` picks one
where nothing else is heard, and the recorder's own node then occupies it for the next run.
"""

from __future__ import annotations

import importlib
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Any

from selfmon_ros import episode_messages, messages
from selfmon_ros.bag import STRING, BagWriter
from selfmon_ros.messages import MessageError
from selfmon_ros.ros_env import DOMAIN_ID_MAX, DOMAIN_ID_MIN, derived_domain_id

DOMAIN_PROBE_S = 1.0  # how long a domain is listened to for other processes (participants announce every 0.2 s)
DOMAIN_NAMING_S = 1.0  # how long a busy domain is listened to further, for the names of its nodes
DOMAIN_PROBE_CANDIDATES = 12  # domains tried before giving up on finding a free one
SPIN_PERIOD_S = 0.05
RECORD_DEPTH = 1000  # the recorder's history per topic: never the bottleneck of a fast pair
PROG = "evaluate"  # the command these serve, in what they print


class NoFreeDomain(RuntimeError):
    """No domain without other nodes was found."""


class BagWriterThread:
    """Writes and syncs the bag in a thread of its own, so the recorder acknowledges every message at once.

    A sim waits for its readers' acknowledgement of each announcement; a recorder that
    synced the bag in its callbacks (tens of ms per finished episode) held every episode
    up by that much. Messages are written in arrival order; the bag is synced after each
    batch that holds an ``/episode_result``, so a finished episode survives a kill within
    milliseconds. Its ``metadata.yaml`` counts are rewritten at most every ``metadata_every_s``
    (a recovered bag is read from its chunks; the counts of a running one only inform). A
    write error stops writing and is raised at the next :meth:`put` and at :meth:`close`.
    """

    def __init__(self, writer: BagWriter, metadata_every_s: float = 1.0) -> None:
        self.writer = writer
        self.metadata_every_s = metadata_every_s  # how often a sync also rewrites metadata.yaml's counts
        self._metadata_at = -math.inf
        self.error: BaseException | None = None
        self._queue: queue.SimpleQueue[tuple[str, int, bytes, bool] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="bag-writer", daemon=True)
        self._thread.start()

    def put(self, topic: str, timestamp_ns: int, data: bytes, sync: bool = False) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put((topic, timestamp_ns, data, sync))

    def close(self) -> None:
        """Write what is queued, then stop the thread (the bag itself stays open)."""
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        while True:
            batch = [self._queue.get()]
            while not self._queue.empty():
                batch.append(self._queue.get_nowait())
            sync = False
            for item in batch:
                if item is None:
                    self._write_out(sync)
                    return
                if self.error is None:
                    topic, timestamp_ns, data, sync_after = item
                    try:
                        self.writer.write(topic, timestamp_ns, data)
                    except BaseException as error:  # noqa: BLE001  (raised in the recorder's thread)
                        self.error = error
                    sync = sync or sync_after
            self._write_out(sync)

    def _write_out(self, sync: bool) -> None:
        if sync and self.error is None:
            now = time.monotonic()
            metadata = now - self._metadata_at >= self.metadata_every_s
            if metadata:
                self._metadata_at = now
            try:
                self.writer.flush(metadata=metadata)
            except BaseException as error:  # noqa: BLE001  (raised in the recorder's thread)
                self.error = error


class Recording:
    """The in-process recorder: one raw subscription per topic, written to the bag as it arrives."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.serialization import deserialize_message
        from rclpy.signals import SignalHandlerOptions

        self._deserialize = partial(deserialize_message, message_type=_message_class(STRING))
        self.writer: BagWriter | None = None  # these three are given to record()
        self.expected_ids: set[str] = set()
        self.on_episode: Callable[[dict[str, Any]], None] | None = None
        self._writing: BagWriterThread | None = None
        self.results: list[dict[str, Any]] = []
        self.received = 0  # messages taken on every topic
        self.clashes: list[str] = []  # /sim_status lines of a sim that heard another on the domain
        self.domain_id = domain_id
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        # Subscriptions only: no parameter services to answer, so no executor is needed (see spin()).
        # A name of its own: another run's recorder, alone on a domain before its nodes start, is foreign.
        name = f"evaluate_recorder_{os.getpid()}"
        self.node = rclpy.create_node(name, context=self.context, start_parameter_services=False)
        self._taking: list[tuple[Any, type, Callable[[bytes], None]]] = []  # (handle, class, callback)
        self._wait_set: Any = None

    def record(self, writer: BagWriter, expected_ids: set[str], on_episode: Callable[[dict[str, Any]], None]) -> None:
        """Subscribe to every topic of ``writer``'s bag (after the domain has been found free: nothing
        foreign is recorded); ``on_episode`` gets each result of an ``expected_ids`` episode."""
        from selfmon_ros.ros_messages import qos_profile

        self.writer, self.expected_ids, self.on_episode = writer, expected_ids, on_episode
        self._writing = BagWriterThread(writer)
        for topic, msgtype in writer.topics.items():
            spec = messages.TOPIC_QOS[topic]  # the topic's own QoS, reliable, with the recorder's deeper history
            qos = qos_profile(replace(spec, reliability=messages.RELIABLE, depth=max(spec.depth, RECORD_DEPTH)))
            kind = _message_class(msgtype)
            on_message = partial(self._on_message, topic)
            subscription = self.node.create_subscription(kind, topic, on_message, qos, raw=True)
            self._taking.append((subscription.handle, kind, on_message))
        from rclpy.impl.implementation_singleton import rclpy_implementation

        self._wait_set = rclpy_implementation.WaitSet(len(self._taking), 0, 0, 0, 0, 0, self.context.handle)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.received += 1
        finished = topic == messages.TOPIC_EPISODE_RESULT  # synced once written: it survives a kill
        self._writing.put(topic, self.node.get_clock().now().nanoseconds, data, sync=finished)
        if topic == messages.TOPIC_SIM_STATUS:
            line = self._deserialize(data).data
            if line.startswith(episode_messages.EVENT_CLASH + " "):
                self.clashes.append(line)
            return
        if not finished:
            return
        text = self._deserialize(data).data
        try:
            result = episode_messages.parse_episode_result(text)
        except MessageError as error:
            print(f"{PROG}: warning: ignored a malformed {messages.TOPIC_EPISODE_RESULT}: {error}", file=sys.stderr)
            return
        self.results.append(result)
        if result["instr_id"] in self.expected_ids:
            self.on_episode(result)

    def foreign_topics(self) -> list[str]:
        """Topics with a publisher or subscriber of another process on this domain.

        Endpoints are heard before node names (those come in a message of their own,
        0.04-0.3 s later here), so a busy domain is known sooner by them.
        """
        own = (self.node.get_name(), self.node.get_namespace())
        return sorted(
            topic
            for topic, _ in self.node.get_topic_names_and_types()
            if any(
                (endpoint.node_name, endpoint.node_namespace) != own
                for endpoint in self.node.get_publishers_info_by_topic(topic)
                + self.node.get_subscriptions_info_by_topic(topic)
            )
        )

    def publishers_of(self, *topics: str) -> bool:
        return all(self.node.count_publishers(topic) > 0 for topic in topics)

    def other_nodes(self) -> list[str]:
        """Nodes of other processes heard on this domain (the recorder's own left out)."""
        own = (self.node.get_name(), self.node.get_namespace())
        return sorted(
            f"{namespace.rstrip('/')}/{name}"
            for name, namespace in self.node.get_node_names_and_namespaces()
            if (name, namespace) != own
        )

    def spin(self, seconds: float = SPIN_PERIOD_S) -> None:
        """Wait up to ``seconds`` for messages, then take every message waiting on every topic.

        An executor's spin takes one message and rebuilds its wait set, in Python, from every
        entity of the node for each: most of the recorder's time when it went through one. Here
        one wait set of the subscriptions is reused and every ready subscription is drained,
        each message handed on as the bytes it arrived as. Before :meth:`record` there is
        nothing to take (the probe of a free domain reads the graph, which DDS keeps current).
        The subscriptions' QoS event handlers are not waited on, so an incompatible publisher
        is not reported here; on the run's own domain only the run's nodes publish, with the
        QoS of the topic contract the recorder subscribes with.
        """
        if self._wait_set is None:
            time.sleep(seconds)
            return
        wait_set = self._wait_set
        wait_set.clear_entities()
        for handle, _, _ in self._taking:
            wait_set.add_subscription(handle)
        wait_set.wait(int(seconds * 1e9))
        ready = wait_set.get_ready_entities("subscription")
        for handle, kind, on_message in self._taking:
            if handle.pointer not in ready:
                continue
            with handle:
                while (taken := handle.take_message(kind, True)) is not None:
                    on_message(taken[0])

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.spin()

    def spin_until_quiet(self, quiet_s: float, most_s: float) -> None:
        """Take messages until none came for ``quiet_s``, or for ``most_s`` at most."""
        now = time.monotonic()
        deadline, heard, last_heard = now + most_s, self.received, now
        while now < deadline and now - last_heard < quiet_s:
            self.spin()
            now = time.monotonic()
            if self.received != heard:
                heard, last_heard = self.received, now

    def close(self, peers_gone_s: float = 0.0) -> None:
        """Stop listening, then write out what is queued (the caller closes the bag).

        Messages that came meanwhile are taken first. With ``peers_gone_s``, so are those that
        come while another process's endpoints or node are still heard, for that long at most:
        the recorder leaves the domain after the nodes (Fast DDS 2.14 can deadlock in a
        participant's destruction while it is removing a leaving one; a leaving participant's
        endpoints go before its node, which goes with the participant).
        """
        import rclpy

        try:
            self.spin(0.0)
            deadline = time.monotonic() + peers_gone_s
            while time.monotonic() < deadline and (self.foreign_topics() or self.other_nodes()):
                self.spin(SPIN_PERIOD_S / 5)
        finally:
            self._wait_set, self._taking = None, []
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
            if self._writing is not None:
                writing, self._writing = self._writing, None
                writing.close()


def _message_class(msgtype: str) -> Any:
    """The rclpy class of a ROS type name: ``std_msgs/msg/String`` is ``std_msgs.msg.String``."""
    module, _, name = msgtype.rpartition("/")
    return getattr(importlib.import_module(module.replace("/", ".")), name)


class DomainInUse(NoFreeDomain):
    """The ``--domain-id`` named has nodes of another run on it."""


def free_domain_recording(domain_id: int | None, stop: Any) -> Recording:
    """A recorder on ``domain_id``, or on the first domain where no other node is heard (see the module docstring)."""
    if domain_id is not None:
        candidates = [domain_id]
    else:
        span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
        first = derived_domain_id() - DOMAIN_ID_MIN
        candidates = [DOMAIN_ID_MIN + (first + 37 * i) % span for i in range(DOMAIN_PROBE_CANDIDATES)]
    busy: list[str] = []
    for candidate in candidates:
        recording = Recording(candidate)
        deadline = time.monotonic() + DOMAIN_PROBE_S
        endpoints_heard = False
        while time.monotonic() < deadline and not recording.other_nodes():
            stop.check()
            recording.spin()
            if not endpoints_heard and recording.foreign_topics():  # busy: wait a little for its nodes' names
                endpoints_heard = True
                deadline = time.monotonic() + DOMAIN_NAMING_S
        others = recording.other_nodes() or [f"endpoints on {topic}" for topic in recording.foreign_topics()]
        if not others:
            return recording
        recording.close()
        busy.append(f"{candidate} ({', '.join(others[:4])}{', ...' if len(others) > 4 else ''})")
    if domain_id is not None:
        raise DomainInUse(
            f"ROS_DOMAIN_ID {domain_id} (--domain-id) is in use by another run: nodes {busy[0]}; "
            f"leave --domain-id out to get a free domain"
        )
    raise NoFreeDomain(f"no free ROS_DOMAIN_ID among {len(candidates)} tried: {'; '.join(busy)}")
