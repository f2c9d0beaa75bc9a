"""rosbag2 bags of the project's topics (MCAP storage), written and read without ROS.

A bag is what Jazzy's ``ros2 bag record -s mcap`` leaves (``<name>/<name>_0.mcap`` with CDR
messages, ``ros2msg`` schemas and each channel's offered QoS, plus a version 9
``metadata.yaml``), so ``ros2 bag info`` / ``play`` and any MCAP or rosbags reader open it.

Surviving a kill: :meth:`BagWriter.open` writes ``metadata.yaml`` at once, marked
``custom_data[BAG_STATE_KEY] == "recording"`` (only :meth:`BagWriter.close` says "closed"), and
:meth:`BagWriter.flush` syncs the chunk being filled and the counts so far. :func:`read_bag`
reads a closed bag through ``rosbags``; any other (writer died, no ``metadata.yaml``, file cut
short) with the ``mcap`` stream reader, keeping every message of every complete chunk.
:func:`repair_bag` (``python -m selfmon_ros.bag repair BAG``) writes those to a new, complete bag.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from graph_sim.command import EXIT_FAILED, EXIT_OK, run_command
from graph_sim.formats import atomic_output
from selfmon_ros import messages
from selfmon_ros.messages import TopicQoS

ROS_DISTRO = "jazzy"
BAG_FORMAT_VERSION = 9  # rosbag2's metadata version in Jazzy
METADATA_FILE = "metadata.yaml"
# libyaml's safe dumper and loader where PyYAML has them: the same text as the pure-Python
# ones, about 6x faster (a bag's metadata took ~60 ms to dump, once per finished episode).
_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
METADATA_ROOT = "rosbag2_bagfile_information"
MCAP_SUFFIX = ".mcap"
FIRST_FILE_INDEX = 0  # ros2 bag record names the first storage file <name>_0.mcap
# custom_data key of the bags written here: "recording" in the metadata.yaml that open() and
# flush() write, "closed" in the one close() writes. A bag still "recording" lost its writer.
BAG_STATE_KEY = "selfmon_ros.bag.state"
STATE_RECORDING, STATE_CLOSED = "recording", "closed"
REPAIRED_SUFFIX = "_repaired"  # `repair BAG` writes BAG_repaired beside BAG unless told --out

STRING = "std_msgs/msg/String"
KEY_VALUE = "diagnostic_msgs/msg/KeyValue"
FLOAT32_ARRAY = "std_msgs/msg/Float32MultiArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
DIAGNOSTIC_STATUS = "diagnostic_msgs/msg/DiagnosticStatus"
TOPIC_TYPES: dict[str, str] = {
    messages.TOPIC_INSTRUCTION: STRING,
    messages.TOPIC_EPISODE_INSTRUCTION: KEY_VALUE,
    messages.TOPIC_NAVIGABLE: "sensor_msgs/msg/JointState",
    messages.TOPIC_OBSERVATION: FLOAT32_ARRAY,
    messages.TOPIC_CHOSEN_VIEWPOINT: KEY_VALUE,
    messages.TOPIC_PROGRESS: "std_msgs/msg/Float32",
    messages.TOPIC_PROGRESS_KEYED: FLOAT32_ARRAY,
    messages.TOPIC_TEXT_ATTENTION: FLOAT32_ARRAY,
    messages.TOPIC_EPISODE_RESULT: STRING,
    messages.TOPIC_SIM_STATUS: STRING,
    messages.TOPIC_SIM_IDENTITY: STRING,
    messages.TOPIC_HOUSE_MARKERS: MARKER_ARRAY,
    messages.TOPIC_AGENT_POSE: POSE_STAMPED,
    messages.TOPIC_AGENT_PATH: "nav_msgs/msg/Path",
    messages.TOPIC_CANDIDATE_MARKERS: MARKER_ARRAY,
    messages.TOPIC_GOAL_POSE: POSE_STAMPED,
    messages.TOPIC_DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    messages.TOPIC_ODOM: "nav_msgs/msg/Odometry",
    messages.TOPIC_NAVIGABLE_BATCH: DIAGNOSTIC_STATUS,
    messages.TOPIC_OBSERVATION_BATCH: "sensor_msgs/msg/PointCloud2",
    messages.TOPIC_CHOSEN_BATCH: DIAGNOSTIC_STATUS,
    messages.TOPIC_PROGRESS_BATCH: "sensor_msgs/msg/JointState",
}

# rmw's "infinite" duration, as ros2 bag record writes unset deadlines and lifespans.
INFINITE_DURATION = QosTime(sec=9223372036, nsec=854775807)


class BagError(ValueError):
    """A bag cannot be read or written; the message names the path."""


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The message definitions of ROS 2 Jazzy (what the nodes publish)."""
    return get_typestore(Stores.ROS2_JAZZY)


def offered_qos(spec: TopicQoS) -> Qos:
    """A topic's QoS (``messages.TOPIC_QOS``) as rosbag2 stores a publisher's offered profile."""
    transient = spec.durability == messages.TRANSIENT_LOCAL
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=spec.depth,
        reliability=QosReliability.RELIABLE if spec.reliability == messages.RELIABLE else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient else QosDurability.VOLATILE,
        deadline=INFINITE_DURATION,
        lifespan=INFINITE_DURATION,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=INFINITE_DURATION,
        avoid_ros_namespace_conventions=False,
    )


def storage_file(bag: Path) -> Path:
    """The MCAP file of a closed bag written here (``<name>_0.mcap``)."""
    return bag / f"{bag.name}_{FIRST_FILE_INDEX}{MCAP_SUFFIX}"


# -- writing -------------------------------------------------------------------------------


class BagWriter:
    """Writes serialised (CDR) messages of known topics into a new bag directory (a context manager, or open/close).

    ``topics`` maps topic names to ROS type names (default: every topic of the project); ``custom_data`` goes into
    ``metadata.yaml`` from :meth:`open` on, so that a bag whose writer is killed still names its run.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        topics: Mapping[str, str] | None = None,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.topics = dict(TOPIC_TYPES if topics is None else topics)
        self.custom_data = dict(custom_data or {})
        if BAG_STATE_KEY in self.custom_data:
            raise BagError(f"{self.path}: custom_data key {BAG_STATE_KEY!r} is the bag writer's own")
        self._writer: Writer | None = None
        self._written = self.path / f"{self.path.name}{MCAP_SUFFIX}"  # rosbags' file while open, renamed at close
        self._connections: dict[str, Any] = {}
        self.counts: dict[str, int] = dict.fromkeys(self.topics, 0)

    def open(self) -> BagWriter:
        if self.path.exists():
            raise BagError(f"{self.path}: exists already; a bag is written into a new directory")
        writer = Writer(self.path, version=BAG_FORMAT_VERSION, storage_plugin=StoragePlugin.MCAP)
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        writer.open()
        store = typestore()
        for topic, msgtype in self.topics.items():
            # A topic outside the project's contract is recorded without an offered QoS profile.
            qos = [offered_qos(messages.TOPIC_QOS[topic])] if topic in messages.TOPIC_QOS else []
            self._connections[topic] = writer.add_connection(topic, msgtype, typestore=store, offered_qos_profiles=qos)
        self._writer = writer
        self._write_metadata(writer, self._written.name, STATE_RECORDING)
        return self

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Append one serialised message received at ``timestamp_ns`` (ns since the epoch)."""
        if self._writer is None:
            raise BagError(f"{self.path}: the bag is not open")
        if topic not in self._connections:
            raise BagError(f"{self.path}: topic {topic!r} is not one of the bag's topics {sorted(self._connections)}")
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def flush(self, metadata: bool = True) -> None:
        """Write the chunk being filled to the file and sync it: it survives a kill from now on.

        ``metadata.yaml`` is rewritten too, with the counts so far (still marked "recording"),
        unless ``metadata`` is False: a recovered bag is read from its chunks, so the counts of
        a bag still recording only inform, and a recorder that syncs many times a second
        rewrites them less often.
        """
        if self._writer is None or self._writer.storage is None:
            raise BagError(f"{self.path}: the bag is not open")
        storage = self._writer.storage  # rosbags' McapWriter: closing a chunk writes it out
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        os.fsync(storage.bio.fileno())
        if metadata:
            self._write_metadata(self._writer, self._written.name, STATE_RECORDING)

    def _write_metadata(self, writer: Writer, file_name: str, state: str) -> None:
        """Replace ``metadata.yaml`` (rosbag2's layout and key order) atomically and synced: never half a file."""
        count = sum(writer.counts.values())
        start, duration = writer.min_timestamp, max(0, writer.max_timestamp - writer.min_timestamp)
        topics = [
            {
                "topic_metadata": {
                    "name": c.topic,
                    "type": c.msgtype,
                    "serialization_format": c.ext.serialization_format,
                    "offered_qos_profiles": dump_qos_v9(c.ext.offered_qos_profiles),
                    "type_description_hash": c.digest,
                },
                "message_count": writer.counts[c.id],
            }
            for c in writer.connections
        ]
        info = {
            "version": writer.version,
            "storage_identifier": writer.storage_plugin.name.lower(),
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [file_name],
            "files": [
                {
                    "path": file_name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": {**self.custom_data, BAG_STATE_KEY: state},
            "ros_distro": ROS_DISTRO,
        }
        with atomic_output(self.path / METADATA_FILE, fsync=True) as stream:
            stream.write(yaml.dump({METADATA_ROOT: info}, Dumper=_YAML_DUMPER, sort_keys=False))

    def close(self) -> None:
        """Finish the MCAP file (summary, footer), give it rosbag2's name and write the final ``metadata.yaml``.

        Its custom_data says "closed": what tells a finished bag from one whose writer died.
        """
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()  # rosbags' own metadata.yaml is replaced below
        target = storage_file(self.path)
        self._written.replace(target)
        self._write_metadata(writer, target.name, STATE_CLOSED)

    def abort(self) -> None:
        """Close the file as it is (no summary; metadata.yaml as of the last flush): what a crash leaves."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.abort()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: Any, exc: Any, traceback: Any) -> None:
        self.close()


def serialize(message: Any, msgtype: str) -> bytes:
    """CDR bytes of a rosbags message object (``typestore().types[msgtype](...)``)."""
    return bytes(typestore().serialize_cdr(message, msgtype))


# -- reading -------------------------------------------------------------------------------


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type name, receive time (ns) and its CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    data: bytes

    def decode(self) -> Any:
        """The message as a rosbags object (fields as in the .msg definition)."""
        return typestore().deserialize_cdr(self.data, self.msgtype)


@dataclass
class BagContents:
    """Every message read from a bag, in recording order."""

    path: Path
    messages: list[BagMessage]
    complete: bool  # closed by its writer; read through metadata.yaml and a finished MCAP file
    custom_data: dict[str, str] = field(default_factory=dict)  # the writer's (BAG_STATE_KEY left out)
    problem: str | None = None  # why the bag is not complete (writer died, missing metadata, where the file is cut)

    def on(self, topic: str) -> list[BagMessage]:
        return [m for m in self.messages if m.topic == topic]


def read_bag(path: str | os.PathLike[str]) -> BagContents:
    """Every message of a bag directory (or of a bare ``.mcap`` file), complete or cut short."""
    bag = Path(path)
    if not bag.exists():
        raise FileNotFoundError(f"bag not found: {bag}")
    metadata_path = bag / METADATA_FILE
    if not (bag.is_dir() and metadata_path.is_file()):
        mcap_file, where = (_mcap_file(bag), metadata_path) if bag.is_dir() else (bag, bag)
        return _recover(bag, mcap_file, f"{where}: no metadata.yaml; recovered the complete chunks of {mcap_file.name}")
    try:
        info = _bag_info(metadata_path)
    except (OSError, ValueError, yaml.YAMLError) as error:
        return _recover_unreadable(bag, error)
    custom = _custom_data(info)
    if (info.get("custom_data") or {}).get(BAG_STATE_KEY) == STATE_RECORDING:
        mcap_file = _recorded_file(bag, info)
        never_closed = f"{metadata_path}: the writer never closed the bag (killed, or still recording)"
        return _recover(bag, mcap_file, f"{never_closed}; recovered the complete chunks of {mcap_file.name}", custom)
    try:
        with Reader(bag) as reader:
            found = [BagMessage(c.topic, c.msgtype, time, bytes(data)) for c, time, data in reader.messages()]
    except (ReaderError, OSError, KeyError, ValueError) as error:
        return _recover_unreadable(bag, error, custom)
    return BagContents(bag, found, complete=True, custom_data=custom)


def _recover_unreadable(bag: Path, error: Exception, custom_data: dict[str, str] | None = None) -> BagContents:
    problem = f"{bag}: not readable as a complete bag ({error}); recovered what the MCAP file holds"
    return _recover(bag, _mcap_file(bag), problem, custom_data)


def _bag_info(metadata_path: Path) -> dict[str, Any]:
    """``metadata.yaml``'s ``rosbag2_bagfile_information``."""
    metadata = yaml.load(metadata_path.read_text(), Loader=_YAML_LOADER) or {}
    info = metadata.get(METADATA_ROOT) if isinstance(metadata, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{metadata_path}: no {METADATA_ROOT} mapping")
    return info


def _custom_data(info: Mapping[str, Any]) -> dict[str, str]:
    """The writer's custom_data, without the bag's own state key (a repaired bag gets its own)."""
    custom = info.get("custom_data") or {}
    if not isinstance(custom, dict):
        return {}
    return {str(k): str(v) for k, v in custom.items() if k != BAG_STATE_KEY}


def _recorded_file(bag: Path, info: Mapping[str, Any]) -> Path:
    """The MCAP file the early metadata names (``<name>.mcap`` while recording), else the bag's one."""
    names = info.get("relative_file_paths") or []
    named = bag / Path(str(names[0])).name if len(names) == 1 else None
    return named if named is not None and named.is_file() else _mcap_file(bag)


def _mcap_file(bag: Path) -> Path:
    files = sorted(bag.glob(f"*{MCAP_SUFFIX}"))
    if not files:
        raise BagError(f"{bag}: no {MCAP_SUFFIX} file in the bag directory")
    if len(files) > 1:
        raise BagError(f"{bag}: {len(files)} {MCAP_SUFFIX} files; a bag split over files is not supported here")
    return files[0]


def _recover(bag: Path, mcap_file: Path, problem: str, custom_data: dict[str, str] | None = None) -> BagContents:
    """Read an MCAP file's records in order with the mcap library's stream reader, up to the first incomplete one.

    Every message of every complete chunk is kept; a chunk the file ends inside is lost.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    size = mcap_file.stat().st_size
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}  # id -> (topic, msgtype)
    found: list[BagMessage] = []
    footer_seen, end, cut = False, 0, None
    with mcap_file.open("rb") as stream:
        # A record longer than the file is one the file is cut inside.
        reader = StreamReader(stream, record_size_limit=size)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        raise BagError(f"{mcap_file}: a message of channel {record.channel_id} before that channel")
                    topic, msgtype = channels[record.channel_id]
                    found.append(BagMessage(topic, msgtype, record.log_time, bytes(record.data)))
                elif isinstance(record, Footer):
                    footer_seen = True
                end = stream.tell()
        except McapError as error:
            if end == 0:
                raise BagError(f"{mcap_file}: not an MCAP file ({error})") from None
            cut = error
        except (EOFError, struct.error) as error:  # a length or field the file ends inside
            cut = error
    if footer_seen:
        problem += " (the MCAP file itself is complete)"
    elif cut is not None and end < size:
        lost = "messages after the last complete chunk are lost"
        problem += f"; the file is cut inside a record at byte {end} of {size}: {lost}"
    else:
        problem += "; the file has no summary or footer"
    return BagContents(bag, found, complete=False, custom_data=dict(custom_data or {}), problem=problem)


def repaired_path(source: str | os.PathLike[str]) -> Path:
    """Where ``repair`` writes by default: ``<BAG>_repaired`` beside the bag (or beside a bare ``.mcap``)."""
    bag = Path(source)
    if bag.name in ("", ".."):  # `repair .`: name the directory itself
        bag = bag.resolve()
    name = bag.stem if bag.suffix == MCAP_SUFFIX and not bag.is_dir() else bag.name
    return bag.with_name(name + REPAIRED_SUFFIX)


def repair_bag(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> BagContents:
    """Write the messages recovered from ``source`` into a new, complete bag at ``target``.

    The new bag keeps ``source``'s custom_data (the run it records) and has a summary, so
    indexed readers open it; ``source`` is left as it is. Returns what was read from ``source``.
    """
    if Path(target).exists():  # refused before reading a (possibly large) source
        raise BagError(f"{target}: exists already; a repaired bag is written into a new directory")
    contents = read_bag(source)
    topics = {**TOPIC_TYPES, **{m.topic: m.msgtype for m in contents.messages}}
    with BagWriter(target, topics=topics, custom_data=contents.custom_data) as writer:
        for message in contents.messages:
            writer.write(message.topic, message.timestamp, message.data)
    return contents


__all__: Sequence[str] = (
    "BAG_FORMAT_VERSION",
    "BAG_STATE_KEY",
    "BagContents",
    "BagError",
    "BagMessage",
    "BagWriter",
    "ROS_DISTRO",
    "TOPIC_TYPES",
    "offered_qos",
    "read_bag",
    "repair_bag",
    "repaired_path",
    "serialize",
    "storage_file",
    "typestore",
)


def _yaml_lines(value: Any, indent: str = "") -> list[str]:
    """A recorded message as ``ros2 topic echo`` prints it (nested fields, one per line)."""
    lines = []
    for name, field_value in vars(value).items():
        if name.startswith("__"):
            continue
        if hasattr(field_value, "__dict__") and not isinstance(field_value, (str, bytes)):
            lines.append(f"{indent}{name}:")
            lines.extend(_yaml_lines(field_value, indent + "  "))
        else:
            if hasattr(field_value, "tolist"):
                field_value = field_value.tolist()
            lines.append(f"{indent}{name}: {field_value}")
    return lines


PROG = "python -m selfmon_ros.bag"
REPAIR_COMMAND = "repair"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m selfmon_ros.bag BAG --topic T`` echoes a topic; ``... repair BAG [--out NEW]`` repairs a bag."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == [REPAIR_COMMAND]:  # a bag directory named "repair" is echoed as ./repair
        return run_command("selfmon_ros.bag", lambda: _repair_main(args[1:]))
    return run_command("selfmon_ros.bag", lambda: _echo_main(args))


def _repair_main(argv: Sequence[str]) -> int:
    """Rewrite a bag whose writer was killed (no summary, no footer, maybe cut) as a new, complete, indexed bag.

    The new bag holds every message of the old one's complete chunks and its custom_data; the old bag is left as is.
    """
    parser = argparse.ArgumentParser(prog=f"{PROG} {REPAIR_COMMAND}", description=_repair_main.__doc__)
    parser.add_argument("bag", type=Path, help="the bag directory (or a bare .mcap file) to repair")
    out_help = f"the new bag directory (default: BAG{REPAIRED_SUFFIX} beside BAG); must not exist"
    parser.add_argument("--out", type=Path, default=None, help=out_help)
    args = parser.parse_args(argv)
    target = args.out if args.out is not None else repaired_path(args.bag)
    try:
        contents = repair_bag(args.bag, target)
    except BagError:
        raise
    except (OSError, WriterError) as error:  # their messages name the path
        raise BagError(str(error)) from error
    except ValueError as error:  # what the recovery meets in a garbled file
        raise BagError(f"{args.bag}: not readable as a bag ({error})") from error
    per_topic = Counter(m.topic for m in contents.messages)  # in order of first appearance
    listed = f" ({', '.join(f'{t} {n}' for t, n in per_topic.items())})" if per_topic else ""
    print(f"selfmon_ros.bag: wrote {target}: {len(contents.messages)} messages recovered from {args.bag}{listed}")
    if contents.complete:
        print(f"selfmon_ros.bag: {args.bag} was complete already; nothing was lost")
    else:
        print(f"selfmon_ros.bag: {args.bag} was incomplete: {contents.problem}")
    return EXIT_OK


def _echo_main(argv: Sequence[str]) -> int:
    """``python -m selfmon_ros.bag BAG --topic /progress``: echo a recorded topic."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=_echo_main.__doc__,
        epilog=f"{PROG} {REPAIR_COMMAND} BAG [--out NEW]: rewrite a bag whose "
        "writer was killed as a complete one (see its --help)",
    )
    parser.add_argument("bag", type=Path)
    parser.add_argument("--topic", required=True)
    parser.add_argument("--count", type=int, default=0, help="at most this many messages (0 = all)")
    args = parser.parse_args(argv)
    messages = read_bag(args.bag).on(args.topic)
    for message in messages[: args.count or None]:
        print("\n".join(_yaml_lines(message.decode())))
        print("---")
    if not messages:
        print(f"selfmon_ros.bag: no messages on {args.topic} in {args.bag}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
