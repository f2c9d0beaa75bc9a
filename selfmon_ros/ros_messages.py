"""ROS message objects for the topic contract of :mod:`selfmon_ros.messages`.

The thin ROS half of the contract: QoS profiles, building ``std_msgs`` / ``sensor_msgs``
messages from the validated field values, reading them back (validated again, so a node
never acts on a malformed message), and printing a message the way ``ros2 topic echo``
does (for logs and the samples in ``msg_docs/``).
"""

from __future__ import annotations

import array
import sys
from collections import OrderedDict
from typing import Any

import numpy as np
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, String

from selfmon_ros.messages import (
    RELIABLE,
    TOPIC_QOS,
    TOPIC_TEXT_ATTENTION,
    TRANSIENT_LOCAL,
    ArrayDimension,
    ArrayFields,
    Choice,
    Limits,
    MessageError,
    NavigableFields,
    TopicQoS,
    check_navigable,
    check_progress_keyed,
    check_text_attention,
    parse_choice,
    unflatten_features,
)

DEFAULT_LIMITS = Limits()

ECHO_TRUNCATE_LENGTH = 128  # ros2 topic echo's default --truncate-length
ECHO_SEPARATOR = "---\n"


def qos_profile(topic: str | TopicQoS) -> QoSProfile:
    """The QoS of ``topic`` (see ``TOPIC_QOS``), or of an explicit :class:`TopicQoS`."""
    spec = topic if isinstance(topic, TopicQoS) else TOPIC_QOS[topic]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliability == RELIABLE else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if spec.durability == TRANSIENT_LOCAL
        else DurabilityPolicy.VOLATILE,
    )


def string_msg(text: str) -> String:
    return String(data=text)


def navigable_msg(fields: NavigableFields, stamp: Time) -> JointState:
    """``/navigable``: header (stamp, frame_id = key) and the parallel arrays, STOP first."""
    message = JointState()
    message.header.stamp = stamp
    message.header.frame_id = fields.key
    message.name = list(fields.names)
    message.position = array.array("d", np.ascontiguousarray(fields.headings, dtype=np.float64).tobytes())
    message.velocity = array.array("d", np.ascontiguousarray(fields.elevations, dtype=np.float64).tobytes())
    message.effort = array.array("d", np.ascontiguousarray(fields.distances, dtype=np.float64).tobytes())
    return message


def array_msg(fields: ArrayFields) -> Float32MultiArray:
    """``/observation`` (layout ``[(key, K+1, (K+1)*F), ("feature", F, F)]``) or ``/text_attention``."""
    message = Float32MultiArray()
    message.layout.dim = [MultiArrayDimension(label=d.label, size=d.size, stride=d.stride) for d in fields.dims]
    message.layout.data_offset = 0
    # array.array from bytes: one copy, instead of a per-element check of a Python sequence.
    message.data = array.array("f", np.ascontiguousarray(fields.data, dtype=np.float32).tobytes())
    return message


def key_value_msg(key: str, value: str) -> KeyValue:
    """``/chosen_viewpoint`` and ``/episode_instruction``: a key and what it maps to."""
    return KeyValue(key=key, value=value)


def choice_from_msg(message: KeyValue) -> Choice:
    """The validated key and viewpoint of a received ``/chosen_viewpoint``."""
    return parse_choice(message.key, message.value)


def navigable_from_msg(message: JointState, limits: Limits = DEFAULT_LIMITS) -> NavigableFields:
    """Validated field values of a received ``/navigable`` message; an oversized one is refused first."""
    key = message.header.frame_id
    limits.check_navigable_size(key, len(message.name))
    return check_navigable(key, list(message.name), message.position, message.velocity, message.effort)


def features_from_msg(message: Float32MultiArray, limits: Limits = DEFAULT_LIMITS) -> tuple[str, np.ndarray]:
    """``(key, (K + 1) x F matrix)`` of a received ``/observation`` message, validated.

    The sizes are checked against ``limits`` before the values are read, so an oversized
    message costs no more than its delivery.
    """
    dims = [ArrayDimension(d.label, d.size, d.stride) for d in message.layout.dim]
    if len(dims) == 2:  # any other layout is refused below before its values are read
        limits.check_observation_size(dims[0].label, int(dims[0].size), int(dims[1].size), len(message.data))
    data = np.frombuffer(message.data, dtype=np.float32) if isinstance(message.data, array.array) else message.data
    return unflatten_features(dims, data, message.layout.data_offset)


def progress_keyed_from_msg(message: Float32MultiArray) -> tuple[str, float]:
    """``(key, progress in [0, 1])`` of a received ``/progress_keyed`` message, validated."""
    dims = [ArrayDimension(d.label, d.size, d.stride) for d in message.layout.dim]
    return check_progress_keyed(dims, list(message.data))


def text_attention_from_msg(message: Float32MultiArray) -> tuple[str, np.ndarray]:
    """``(key, weights)`` of a received ``/text_attention`` message, validated."""
    dims = [ArrayDimension(d.label, d.size, d.stride) for d in message.layout.dim]
    data = np.frombuffer(message.data, dtype=np.float32) if isinstance(message.data, array.array) else message.data
    if message.layout.data_offset != 0:
        raise MessageError(TOPIC_TEXT_ATTENTION, "layout.data_offset", f"expected 0, got {message.layout.data_offset}")
    return check_text_attention(dims, data)


# -- ros2 topic echo ------------------------------------------------------------------


class _EchoDumper(yaml.SafeDumper):
    """YAML dumper that keeps message field order (as rosidl_runtime_py registers it)."""


def _represent_ordered(dumper: yaml.SafeDumper, data: OrderedDict) -> yaml.MappingNode:
    return dumper.represent_mapping("tag:yaml.org,2002:map", data.items(), flow_style=None)


_EchoDumper.add_representer(OrderedDict, _represent_ordered)


def _echo_value(value: Any, truncate_length: int | None) -> Any:
    """rosidl_runtime_py's ``_convert_value``: strings and sequences cut to ``truncate_length``."""
    if isinstance(value, bytes):
        text = "".join(chr(c) for c in value)
        return text[:truncate_length] + "..." if truncate_length is not None and len(text) > truncate_length else text
    if isinstance(value, str):
        return (
            value[:truncate_length] + "..." if truncate_length is not None and len(value) > truncate_length else value
        )
    if isinstance(value, (array.array, list, tuple, np.ndarray)):
        container = tuple if isinstance(value, tuple) else list
        items = list(value)
        truncated = truncate_length is not None and len(items) > truncate_length
        if truncated:
            items = items[:truncate_length]
        converted = [
            _echo_value(item.item() if isinstance(item, np.generic) else item, truncate_length) for item in items
        ]
        return container(converted + ["..."] if truncated else converted)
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
        body = yaml.dump(
            _echo_dict(message, truncate_length),
            Dumper=_EchoDumper,
            allow_unicode=True,
            width=sys.maxsize,
            default_flow_style=False,
        )
    else:
        body = ros_message_to_yaml(message, truncate_length=truncate_length)
    return body + ECHO_SEPARATOR
