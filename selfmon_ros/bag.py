"""rosbag2 bags of the project's topics (MCAP storage), written and read without ROS.

A bag is what Jazzy's ``ros2 bag record -s mcap`` leaves: a directory ``<name>/`` with
``<name>_0.mcap`` (ROS 2 profile, CDR messages, ``ros2msg`` schemas, each channel's
offered QoS) and ``metadata.yaml`` (rosbag2 format version 9, ``ros_distro: jazzy``), so
``ros2 bag info`` / ``ros2 bag play`` and any MCAP or rosbags reader open it. Messages are
serialised and deserialised with the ``rosbags`` typestore of ROS 2 Jazzy; writing uses
``rosbags.rosbag2.Writer``.

Surviving a crash: the writer keeps the messages of the chunk being filled in memory.
:meth:`BagWriter.flush` writes that chunk to the file and syncs it (the evaluator flushes
after every episode result), so a process killed mid-run leaves an MCAP file without
summary or footer, and no ``metadata.yaml`` -- but with every flushed chunk intact.
:func:`read_bag` reads a complete bag through ``rosbags``; when ``metadata.yaml`` is
missing or the MCAP file is cut short it scans the file record by record and returns every
message of every complete chunk (``complete`` is then False and ``problem`` says what was
missing). :func:`repair_bag` writes such a bag's recovered messages to a new, complete bag.
"""

from __future__ import annotations

import os
import sys
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from selfmon_ros import messages
from selfmon_ros.messages import TopicQoS

try:  # the compressor rosbags itself uses for zstd chunks
    from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
except ImportError:
    from backports import zstd

ROS_DISTRO = "jazzy"
BAG_FORMAT_VERSION = 9  # rosbag2's metadata version in Jazzy
METADATA_FILE = "metadata.yaml"
METADATA_ROOT = "rosbag2_bagfile_information"
MCAP_SUFFIX = ".mcap"
FIRST_FILE_INDEX = 0  # ros2 bag record names the first storage file <name>_0.mcap

STRING = "std_msgs/msg/String"
TOPIC_TYPES: dict[str, str] = {
    messages.TOPIC_INSTRUCTION: STRING,
    messages.TOPIC_NAVIGABLE: "sensor_msgs/msg/JointState",
    messages.TOPIC_OBSERVATION: "std_msgs/msg/Float32MultiArray",
    messages.TOPIC_CHOSEN_VIEWPOINT: STRING,
    messages.TOPIC_PROGRESS: "std_msgs/msg/Float32",
    messages.TOPIC_TEXT_ATTENTION: "std_msgs/msg/Float32MultiArray",
    messages.TOPIC_EPISODE_RESULT: STRING,
    messages.TOPIC_SIM_STATUS: STRING,
}

# rmw's "infinite" duration, as ros2 bag record writes unset deadlines and lifespans.
INFINITE_DURATION = QosTime(sec=9223372036, nsec=854775807)

# -- MCAP records (https://mcap.dev/spec), what the recovery scan needs ---------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
UINT16, UINT32, UINT64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


class BagError(ValueError):
    """A bag cannot be read or written; the message names the path."""


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The message definitions of ROS 2 Jazzy (what the nodes publish)."""
    return get_typestore(Stores.ROS2_JAZZY)


def offered_qos(spec: TopicQoS) -> Qos:
    """A topic's QoS (``messages.TOPIC_QOS``) as rosbag2 stores a publisher's offered profile."""
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=spec.depth,
        reliability=QosReliability.RELIABLE if spec.reliability == messages.RELIABLE else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if spec.durability == messages.TRANSIENT_LOCAL
        else QosDurability.VOLATILE,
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
    """Writes serialised (CDR) messages of known topics into a new bag directory.

    Use as a context manager, or :meth:`open` and :meth:`close`. ``topics`` maps topic
    names to ROS type names (default: every topic of the project); ``custom_data`` goes
    into ``metadata.yaml``'s ``custom_data``.
    """

    def __init__(self, path: str | os.PathLike[str], topics: Mapping[str, str] | None = None,
                 custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        self.topics = dict(TOPIC_TYPES if topics is None else topics)
        self.custom_data = dict(custom_data or {})
        self._writer: Writer | None = None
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
        return self

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Append one serialised message received at ``timestamp_ns`` (ns since the epoch)."""
        if self._writer is None:
            raise BagError(f"{self.path}: the bag is not open")
        if topic not in self._connections:
            raise BagError(f"{self.path}: topic {topic!r} is not one of the bag's topics {sorted(self._connections)}")
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def flush(self) -> None:
        """Write the chunk being filled to the file and sync it: it survives a kill from now on."""
        if self._writer is None or self._writer.storage is None:
            raise BagError(f"{self.path}: the bag is not open")
        storage = self._writer.storage  # rosbags' McapWriter: closing a chunk writes it out
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        os.fsync(storage.bio.fileno())

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) and write ``metadata.yaml`` as ros2 bag record does."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()
        written = self.path / f"{self.path.name}{MCAP_SUFFIX}"
        target = storage_file(self.path)
        written.replace(target)
        metadata_path = self.path / METADATA_FILE
        metadata = yaml.safe_load(metadata_path.read_text())
        info = metadata[METADATA_ROOT]
        info["relative_file_paths"] = [target.name]
        for entry in info.get("files", []):
            entry["path"] = target.name
        info["ros_distro"] = ROS_DISTRO
        partial = metadata_path.with_name(METADATA_FILE + ".tmp")
        partial.write_text(yaml.safe_dump({METADATA_ROOT: _in_rosbag2_order(info)}, sort_keys=False))
        partial.replace(metadata_path)

    def abort(self) -> None:
        """Close the file as it is (no summary, no metadata.yaml): what a crash leaves."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.abort()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: Any, exc: Any, traceback: Any) -> None:
        self.close()


# Key order of rosbag2's own metadata.yaml (rosbag2_storage's YAML emitter), for readers that diff it.
_INFO_KEYS = ("version", "storage_identifier", "duration", "starting_time", "message_count",
              "topics_with_message_count", "compression_format", "compression_mode", "relative_file_paths",
              "files", "custom_data", "ros_distro")
_TOPIC_KEYS = ("name", "type", "serialization_format", "offered_qos_profiles", "type_description_hash")
_QOS_KEYS = ("history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
             "liveliness_lease_duration", "avoid_ros_namespace_conventions")
_FILE_KEYS = ("path", "starting_time", "duration", "message_count")


def _ordered(mapping: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """``mapping`` with ``keys`` first, in that order, then any others."""
    return {**{k: mapping[k] for k in keys if k in mapping}, **{k: v for k, v in mapping.items() if k not in keys}}


def _in_rosbag2_order(info: Mapping[str, Any]) -> dict[str, Any]:
    topics = [
        {"topic_metadata": {**_ordered(entry["topic_metadata"], _TOPIC_KEYS),
                            "offered_qos_profiles": [_ordered(q, _QOS_KEYS)
                                                     for q in entry["topic_metadata"].get("offered_qos_profiles", [])]},
         "message_count": entry["message_count"]}
        for entry in info.get("topics_with_message_count", [])
    ]
    files = [_ordered(entry, _FILE_KEYS) for entry in info.get("files", [])]
    return _ordered({**info, "topics_with_message_count": topics, "files": files}, _INFO_KEYS)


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
    complete: bool  # read through metadata.yaml and a finished MCAP file
    custom_data: dict[str, str] = field(default_factory=dict)
    problem: str | None = None  # why the bag is not complete (missing metadata, where the file is cut)

    def on(self, topic: str) -> list[BagMessage]:
        return [m for m in self.messages if m.topic == topic]


def read_bag(path: str | os.PathLike[str]) -> BagContents:
    """Every message of a bag directory (or of a bare ``.mcap`` file), complete or cut short."""
    bag = Path(path)
    if not bag.exists():
        raise FileNotFoundError(f"bag not found: {bag}")
    metadata_path = bag / METADATA_FILE
    if bag.is_dir() and metadata_path.is_file():
        try:
            return _read_complete(bag, metadata_path)
        except (ReaderError, OSError, KeyError, ValueError) as error:
            problem = f"{bag}: not readable as a complete bag ({error}); recovered what the MCAP file holds"
            return _recover(bag, _mcap_file(bag), problem)
    mcap_file = _mcap_file(bag) if bag.is_dir() else bag
    return _recover(bag, mcap_file, f"{metadata_path if bag.is_dir() else bag}: no metadata.yaml; "
                                    f"recovered the complete chunks of {mcap_file.name}")


def _read_complete(bag: Path, metadata_path: Path) -> BagContents:
    metadata = yaml.safe_load(metadata_path.read_text()) or {}
    custom = (metadata.get(METADATA_ROOT) or {}).get("custom_data") or {}
    with Reader(bag) as reader:
        found = [BagMessage(c.topic, c.msgtype, timestamp, bytes(data)) for c, timestamp, data in reader.messages()]
    return BagContents(bag, found, complete=True, custom_data={str(k): str(v) for k, v in custom.items()})


def _mcap_file(bag: Path) -> Path:
    files = sorted(bag.glob(f"*{MCAP_SUFFIX}"))
    if not files:
        raise BagError(f"{bag}: no {MCAP_SUFFIX} file in the bag directory")
    if len(files) > 1:
        raise BagError(f"{bag}: {len(files)} {MCAP_SUFFIX} files; a bag split over files is not supported here")
    return files[0]


def _recover(bag: Path, mcap_file: Path, problem: str) -> BagContents:
    """Scan an MCAP file record by record; stop at the first incomplete record.

    The whole file is read into memory: recovery is for the (rare) bag of a killed run.
    """
    data = mcap_file.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        raise BagError(f"{mcap_file}: not an MCAP file (no MCAP magic at its start)")
    scan = _Scan(mcap_file)
    end = len(MCAP_MAGIC) + scan.records(memoryview(data)[len(MCAP_MAGIC):], top_level=True)
    if scan.footer_seen:
        problem += " (the MCAP file itself is complete)"
    elif end < len(data):
        problem += (f"; the file is cut inside a record at byte {end} of {len(data)}: messages after the "
                    f"last complete chunk are lost")
    else:
        problem += "; the file has no summary or footer"
    return BagContents(bag, scan.messages, complete=False, problem=problem)


class _Scan:
    """MCAP records in file order: schemas and channels remembered, messages collected."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}  # id -> (topic, msgtype)
        self.messages: list[BagMessage] = []
        self.footer_seen = False

    def records(self, data: memoryview, top_level: bool) -> int:
        """Read the complete records of ``data``; the byte offset where reading stopped."""
        offset = 0
        while offset + RECORD_HEAD.size <= len(data):
            opcode, length = RECORD_HEAD.unpack_from(data, offset)
            body_start = offset + RECORD_HEAD.size
            if body_start + length > len(data):
                if not top_level:
                    raise BagError(f"{self.path}: a record inside a chunk overruns the chunk")
                break
            body = data[body_start : body_start + length]
            if opcode == OP_FOOTER:
                self.footer_seen = True
                return body_start + length
            self._record(opcode, body)
            offset = body_start + length
        return offset

    def _record(self, opcode: int, body: memoryview) -> None:
        if opcode == OP_SCHEMA:
            (schema_id,) = UINT16.unpack_from(body, 0)
            name, _ = _string(body, UINT16.size)
            self.schemas[schema_id] = name
        elif opcode == OP_CHANNEL:
            channel_id, schema_id = struct.unpack_from("<HH", body, 0)
            topic, _ = _string(body, 4)
            self.channels[channel_id] = (topic, self.schemas.get(schema_id, ""))
        elif opcode == OP_MESSAGE:
            channel_id, _, log_time, _ = MESSAGE_HEAD.unpack_from(body, 0)
            if channel_id not in self.channels:
                raise BagError(f"{self.path}: a message of channel {channel_id} before that channel's record")
            topic, msgtype = self.channels[channel_id]
            self.messages.append(BagMessage(topic, msgtype, log_time, bytes(body[MESSAGE_HEAD.size :])))
        elif opcode == OP_CHUNK:
            self.records(self._chunk_records(body), top_level=False)

    def _chunk_records(self, body: memoryview) -> memoryview:
        _, _, uncompressed_size, crc = CHUNK_HEAD.unpack_from(body, 0)
        compression, offset = _string(body, CHUNK_HEAD.size)
        (compressed_size,) = UINT64.unpack_from(body, offset)
        payload = body[offset + UINT64.size : offset + UINT64.size + compressed_size]
        if compression == "":
            records = bytes(payload)
        elif compression == "zstd":
            records = zstd.decompress(payload)
        else:
            raise BagError(f"{self.path}: chunk compression {compression!r} is not supported")
        if len(records) != uncompressed_size or (crc and zlib.crc32(records) != crc):
            raise BagError(f"{self.path}: a chunk's size or CRC does not match its header")
        return memoryview(records)


def _string(data: memoryview, offset: int) -> tuple[str, int]:
    (length,) = UINT32.unpack_from(data, offset)
    start = offset + UINT32.size
    return bytes(data[start : start + length]).decode("utf-8"), start + length


def repair_bag(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> BagContents:
    """Write the messages recovered from ``source`` into a new, complete bag at ``target``."""
    contents = read_bag(source)
    topics = {**TOPIC_TYPES, **{m.topic: m.msgtype for m in contents.messages}}
    with BagWriter(target, topics=topics, custom_data=contents.custom_data) as writer:
        for message in contents.messages:
            writer.write(message.topic, message.timestamp, message.data)
    return contents


__all__: Sequence[str] = (
    "BAG_FORMAT_VERSION", "BagContents", "BagError", "BagMessage", "BagWriter", "ROS_DISTRO", "TOPIC_TYPES",
    "offered_qos", "read_bag", "repair_bag", "serialize", "storage_file", "typestore",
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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m selfmon_ros.bag BAG --topic /progress``: echo a recorded topic."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m selfmon_ros.bag", description=main.__doc__)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--topic", required=True)
    parser.add_argument("--count", type=int, default=0, help="at most this many messages (0 = all)")
    args = parser.parse_args(argv)
    try:
        contents = read_bag(args.bag)
    except (FileNotFoundError, BagError) as error:
        print(f"selfmon_ros.bag: error: {error}", file=sys.stderr)
        return 2
    messages = contents.on(args.topic)
    for message in messages[: args.count or None]:
        print("\n".join(_yaml_lines(message.decode())))
        print("---")
    if not messages:
        print(f"selfmon_ros.bag: no messages on {args.topic} in {args.bag}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
