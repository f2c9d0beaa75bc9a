"""ROS message objects for the topic contract of :mod:`selfmon_ros.messages`.

The thin ROS half of the contract: QoS profiles, building ``std_msgs`` / ``sensor_msgs``
messages from the validated field values, reading them back (validated again, so a node
never acts on a malformed message), and printing a message the way ``ros2 topic echo``
does (for logs and the samples in ``msg_docs/``).
"""

from __future__ import annotations

import array
import dataclasses
import sys
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension, MultiArrayLayout, String

from selfmon_ros import batch_messages, messages, monitor_messages

DEFAULT_LIMITS = messages.Limits()

ECHO_TRUNCATE_LENGTH = 128  # ros2 topic echo's default --truncate-length
ECHO_SEPARATOR = "---\n"


def qos_profile(topic: str | messages.TopicQoS) -> QoSProfile:
    """The QoS of ``topic`` (see ``messages.TOPIC_QOS``), or of an explicit ``messages.TopicQoS``."""
    spec = topic if isinstance(topic, messages.TopicQoS) else messages.TOPIC_QOS[topic]
    reliable = spec.reliability == messages.RELIABLE
    transient = spec.durability == messages.TRANSIENT_LOCAL
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def string_msg(text: str) -> String:
    return String(data=text)


def _packed(typecode: str, values: Any) -> array.array:
    """``values`` as an ``array.array``: one copy from bytes, instead of a per-element check of a sequence."""
    return array.array(typecode, np.ascontiguousarray(values, dtype=np.dtype(typecode)).tobytes())


def navigable_msg(fields: messages.NavigableFields, stamp: Time) -> JointState:
    """``/navigable``: header (stamp, frame_id = key) and the parallel arrays, STOP first."""
    actions = fields.actions
    return JointState(
        header=Header(stamp=stamp, frame_id=fields.key),
        name=list(actions.names),
        position=_packed("d", actions.rel_headings),
        velocity=_packed("d", actions.rel_elevations),
        effort=_packed("d", actions.distances),
    )


def array_msg(fields: messages.ArrayFields) -> Float32MultiArray:
    """``/observation`` (layout ``[(key, K+1, (K+1)*F), ("feature", F, F)]``) or ``/text_attention``."""
    dims = [MultiArrayDimension(label=d.label, size=d.size, stride=d.stride) for d in fields.dims]
    return Float32MultiArray(layout=MultiArrayLayout(dim=dims, data_offset=0), data=_packed("f", fields.data))


def key_value_msg(key: str, value: str) -> KeyValue:
    """``/chosen_viewpoint`` and ``/episode_instruction``: a key and what it maps to."""
    return KeyValue(key=key, value=value)


def choice_from_msg(message: KeyValue) -> messages.Choice:
    """The validated key and viewpoint of a received ``/chosen_viewpoint``."""
    return messages.parse_choice(message.key, message.value)


def navigable_from_msg(message: JointState, limits: messages.Limits = DEFAULT_LIMITS) -> messages.NavigableFields:
    """Validated field values of a received ``/navigable`` message; an oversized one is refused first."""
    key = message.header.frame_id
    limits.check_navigable_size(key, len(message.name))
    fields = messages.check_navigable(key, list(message.name), message.position, message.velocity, message.effort)
    return dataclasses.replace(fields, stamp=(message.header.stamp.sec, message.header.stamp.nanosec))


def _dims(message: Float32MultiArray) -> list[messages.ArrayDimension]:
    return [messages.ArrayDimension(d.label, d.size, d.stride) for d in message.layout.dim]


def _data(message: Float32MultiArray) -> Any:
    """The values without a copy (``array.array`` as rclpy delivers them, or any sequence)."""
    return np.frombuffer(message.data, dtype=np.float32) if isinstance(message.data, array.array) else message.data


def features_from_msg(message: Float32MultiArray, limits: messages.Limits = DEFAULT_LIMITS) -> tuple[str, np.ndarray]:
    """``(key, (K + 1) x F matrix)`` of a received ``/observation`` message, validated.

    The sizes are checked against ``limits`` before the values are read, so an oversized
    message costs no more than its delivery.
    """
    dims = _dims(message)
    if len(dims) == 2:  # any other layout is refused below before its values are read
        limits.check_observation_size(dims[0].label, int(dims[0].size), int(dims[1].size), len(message.data))
    return messages.unflatten_features(dims, _data(message), message.layout.data_offset)


_Read = TypeVar("_Read")


def read_or_reject(
    read: Callable[[Any, messages.Limits], _Read],
    message: Any,
    limits: messages.Limits,
    reject: Callable[[str], object],
) -> _Read | None:
    """``read(message, limits)``, or None with why handed to ``reject``: a node drops a malformed message."""
    try:
        return read(message, limits)
    except messages.MessageError as error:
        reject(f"dropped: {error}")
        return None


def progress_keyed_from_msg(message: Float32MultiArray) -> tuple[str, float]:
    """``(key, progress in [0, 1])`` of a received ``/progress_keyed`` message, validated."""
    return monitor_messages.check_progress_keyed(_dims(message), list(message.data))


def text_attention_from_msg(message: Float32MultiArray) -> tuple[str, np.ndarray]:
    """``(key, weights)`` of a received ``/text_attention`` message, validated."""
    dims, data, offset = _dims(message), _data(message), message.layout.data_offset
    if offset != 0:
        raise messages.MessageError(messages.TOPIC_TEXT_ATTENTION, "layout.data_offset", f"expected 0, got {offset}")
    return monitor_messages.check_text_attention(dims, data)


# -- ros2 topic echo ------------------------------------------------------------------


class _EchoDumper(yaml.SafeDumper):
    """YAML dumper that keeps message field order (as rosidl_runtime_py registers it)."""


def _represent_ordered(dumper: yaml.SafeDumper, data: OrderedDict) -> yaml.MappingNode:
    return dumper.represent_mapping("tag:yaml.org,2002:map", data.items(), flow_style=None)


_EchoDumper.add_representer(OrderedDict, _represent_ordered)


def _echo_value(value: Any, truncate_length: int | None) -> Any:
    """rosidl_runtime_py's ``_convert_value``: strings and sequences cut to ``truncate_length``."""
    if isinstance(value, (bytes, str)):
        text = "".join(chr(c) for c in value) if isinstance(value, bytes) else value
        return text[:truncate_length] + "..." if truncate_length is not None and len(text) > truncate_length else text
    if isinstance(value, (array.array, list, tuple, np.ndarray)):
        container = tuple if isinstance(value, tuple) else list
        items = list(value)
        head = [item.item() if isinstance(item, np.generic) else item for item in items[:truncate_length]]
        converted = [_echo_value(item, truncate_length) for item in head]
        return container(converted + ["..."] if len(head) < len(items) else converted)
    if isinstance(value, (bool, float, int)):
        return value
    return _echo_dict(value, truncate_length)


def _echo_dict(message: Any, truncate_length: int | None) -> OrderedDict:
    return OrderedDict(
        (name, _echo_value(getattr(message, name), truncate_length)) for name in message.get_fields_and_field_types()
    )


def message_to_yaml(message: Any, truncate_length: int | None = ECHO_TRUNCATE_LENGTH) -> str:
    """The text ``ros2 topic echo`` prints for ``message`` (``truncate_length=None``: ``--full-length``).

    Uses ``rosidl_runtime_py`` when it is installed, else the same conversion done here.
    """
    try:
        from rosidl_runtime_py import message_to_yaml as ros_message_to_yaml
    except ImportError:
        fields = _echo_dict(message, truncate_length)
        body = yaml.dump(fields, Dumper=_EchoDumper, allow_unicode=True, width=sys.maxsize, default_flow_style=False)
    else:
        body = ros_message_to_yaml(message, truncate_length=truncate_length)
    return body + ECHO_SEPARATOR


# -- step batches (selfmon_ros.batch_messages) -------------------------------------------


def batch_msgs(batch: batch_messages.StepBatch, stamp: Time) -> tuple[DiagnosticStatus, PointCloud2]:
    """``/navigable_batch`` and ``/observation_batch`` of one batch."""
    labels, table = batch.rows()
    names = DiagnosticStatus(name=batch.key, values=[KeyValue(key=key, value=name) for key, name in labels])
    feature_dim = table.dtype[batch_messages.FEATURES_FIELD].shape[0]
    fields = [
        PointField(name=name, offset=table.dtype.fields[name][1], datatype=PointField.FLOAT64, count=1)
        for name in batch_messages.GEOMETRY_FIELDS
    ]
    offset = table.dtype.fields[batch_messages.FEATURES_FIELD][1]
    fields.append(
        PointField(name=batch_messages.FEATURES_FIELD, offset=offset, datatype=PointField.FLOAT32, count=feature_dim)
    )
    cloud = PointCloud2(
        header=Header(stamp=stamp, frame_id=batch.key),
        height=1,
        width=len(table),
        fields=fields,
        is_bigendian=False,
        point_step=table.dtype.itemsize,
        row_step=table.dtype.itemsize * len(table),
        data=table.tobytes(),
        is_dense=True,
    )
    return names, cloud


def batch_from_msgs(
    names: DiagnosticStatus, cloud: PointCloud2, limits: messages.Limits = DEFAULT_LIMITS
) -> list[tuple[str, Any]]:
    """The steps of a received batch pair (``batch_messages.split_batch``); the layout is checked first."""
    key = batch_messages.check_batch_key(names.name, messages.TOPIC_NAVIGABLE_BATCH, "name")
    if cloud.header.frame_id != key:
        problem = f"batch key differs from {messages.TOPIC_NAVIGABLE_BATCH}'s {messages.quote(key)}"
        raise messages.MessageError(messages.TOPIC_OBSERVATION_BATCH, "header.frame_id", problem, cloud.header.frame_id)
    if cloud.height != 1 or cloud.is_bigendian:
        problem = f"expected height 1, little-endian, got height {cloud.height}, big-endian {cloud.is_bigendian}"
        raise messages.MessageError(messages.TOPIC_OBSERVATION_BATCH, "height", problem, key)
    layout = [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields]
    feature_dim = batch_messages.check_cloud_layout(key, layout, cloud.point_step, cloud.width, len(cloud.data), limits)
    table = np.frombuffer(cloud.data, dtype=batch_messages.row_dtype(feature_dim))
    labels = [(value.key, value.value) for value in names.values]
    return batch_messages.split_batch(key, labels, table, limits)


def answers_msg(batch_key: str, choices: list[tuple[str, str]]) -> DiagnosticStatus:
    """``/chosen_batch``: the answer to every step of batch ``batch_key`` that was decided."""
    return DiagnosticStatus(name=batch_key, values=[KeyValue(key=key, value=value) for key, value in choices])


def answers_from_msg(message: DiagnosticStatus) -> tuple[str, list[Any]]:
    return batch_messages.parse_answers(message.name, [(value.key, value.value) for value in message.values])


def progress_batch_msg(batch_key: str, progress: list[tuple[str, float]], stamp: Time) -> JointState:
    """``/progress_batch``: each answered step's ``/progress`` value, under its step key."""
    return JointState(
        header=Header(stamp=stamp, frame_id=batch_key),
        name=[key for key, _ in progress],
        position=_packed("d", [value for _, value in progress]),
    )
