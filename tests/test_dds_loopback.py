"""The loopback DDS environment: its variables, the shipped profile, and a real exchange.

The exchange starts a publisher and a subscriber as separate processes with the
``ros_env`` environment and checks, while both run, that every socket they hold is bound
to the loopback address -- the observable proof that the Fast DDS profile was loaded
(a profile that fails to load is reported on stderr but otherwise ignored).
"""

from __future__ import annotations

import ipaddress
import os
import shlex
import socket
import struct
import subprocess
import sys
import time
import uuid
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from selfmon_ros.ros_env import (
    DOMAIN_ID_MAX,
    DOMAIN_ID_MIN,
    LOOPBACK_ADDRESS,
    REMOVED_ENV_VARS,
    apply_loopback_env,
    derived_domain_id,
    loopback_env,
    loopback_settings,
    profile_path,
)
from selfmon_ros.ros_env import main as loopback_env_main

FASTDDS_NAMESPACE = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
EXPECTED_SETTINGS = {
    "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
    "FASTDDS_BUILTIN_TRANSPORTS": "SHM",
}
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")

# Bounds for the two-process exchange: generous for a loaded 2-core machine, yet the test
# fails within a minute if discovery never happens.
EXCHANGE_TIMEOUT_S = 45.0
CHILD_LIFETIME_S = 60.0
SHUTDOWN_GRACE_S = 5.0
LOG_POLL_PERIOD_S = 0.05
PUBLISH_PERIOD_S = 0.1
FASTDDS_XML_ERROR_TAG = "XMLPARSER"

PUBLISHER_CODE = """
import sys, time
import rclpy
from std_msgs.msg import String
topic, payload, lifetime, period = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
rclpy.init()
node = rclpy.create_node("selfmon_loopback_test_publisher")
publisher = node.create_publisher(String, topic, 10)
deadline = time.monotonic() + lifetime
try:
    while time.monotonic() < deadline:
        publisher.publish(String(data=payload))
        rclpy.spin_once(node, timeout_sec=period)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""

SUBSCRIBER_CODE = """
import sys, time
import rclpy
from std_msgs.msg import String
topic, payload, lifetime = sys.argv[1], sys.argv[2], float(sys.argv[3])
rclpy.init()
node = rclpy.create_node("selfmon_loopback_test_subscriber")
received = []
node.create_subscription(String, topic, lambda message: received.append(message.data), 10)
deadline = time.monotonic() + lifetime
reported = False
try:
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
        if not reported and payload in received:
            domain_id = rclpy.get_default_context().get_domain_id()
            print(f"RECEIVED {domain_id} {payload}", flush=True)
            reported = True  # keep running so the test can inspect this process's sockets
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


# ----------------------------------------------------------------------------- settings


def test_loopback_env_sets_the_loopback_variables_and_keeps_the_rest() -> None:
    base = {
        "PATH": "/usr/bin",
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_LOCALHOST_ONLY": "1",
        "ROS_STATIC_PEERS": "192.0.2.7",
        "ROS_DISCOVERY_SERVER": "192.0.2.8:11811",
    }
    original = dict(base)

    environment = loopback_env(domain_id=42, base=base)

    assert base == original, "loopback_env must not modify its base mapping"
    assert environment["PATH"] == "/usr/bin"
    assert environment["ROS_DOMAIN_ID"] == "42"
    for name, value in EXPECTED_SETTINGS.items():
        assert environment[name] == value, name
    for name in PROFILE_VARIABLES:
        assert environment[name] == str(profile_path())
    for name in REMOVED_ENV_VARS:
        assert name not in environment


def test_domain_id_comes_from_argument_then_environment_then_pid() -> None:
    assert loopback_env(domain_id=7, base={"ROS_DOMAIN_ID": "55"})["ROS_DOMAIN_ID"] == "7"
    assert loopback_env(base={"ROS_DOMAIN_ID": "55"})["ROS_DOMAIN_ID"] == "55"
    derived = int(loopback_env(base={})["ROS_DOMAIN_ID"])
    assert derived == derived_domain_id(os.getpid())
    assert DOMAIN_ID_MIN <= derived <= DOMAIN_ID_MAX


def test_derived_domain_ids_cover_the_safe_range_and_avoid_zero() -> None:
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    values = {derived_domain_id(pid) for pid in range(1, 3 * span)}
    assert values == set(range(DOMAIN_ID_MIN, DOMAIN_ID_MAX + 1))
    assert 0 not in values


@pytest.mark.parametrize("bad_value", [-1, 233, True, 1.5, "abc", "-3", "300", "4 2", "\u00b2"])
def test_invalid_domain_id_argument_is_rejected(bad_value: object) -> None:
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        loopback_env(domain_id=bad_value, base={})  # type: ignore[arg-type]


def test_invalid_domain_id_in_environment_is_rejected_naming_its_source() -> None:
    with pytest.raises(ValueError, match="environment: ROS_DOMAIN_ID"):
        loopback_env(base={"ROS_DOMAIN_ID": "not-a-number"})


def test_apply_loopback_env_updates_os_environ(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_LOCALHOST_ONLY", "1")
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    for name in PROFILE_VARIABLES:
        monkeypatch.delenv(name, raising=False)

    applied = apply_loopback_env(domain_id=61)

    assert applied == loopback_settings(domain_id=61)
    assert os.environ["ROS_DOMAIN_ID"] == "61"
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(profile_path())
    assert "ROS_LOCALHOST_ONLY" not in os.environ


@pytest.mark.ros
def test_cli_prints_shell_exports_that_bash_can_eval(ros_env: dict[str, str], repo_root: Path) -> None:
    command = (
        f'eval "$({shlex.quote(sys.executable)} -m selfmon_ros.ros_env --domain-id 33)"; '
        'echo "$ROS_DOMAIN_ID|$ROS_AUTOMATIC_DISCOVERY_RANGE|'
        '$FASTRTPS_DEFAULT_PROFILES_FILE|${ROS_LOCALHOST_ONLY-unset}"'
    )
    environment = dict(ros_env, ROS_LOCALHOST_ONLY="1")
    result = subprocess.run(
        ["bash", "-c", command], cwd=repo_root, env=environment, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"33|SYSTEM_DEFAULT|{profile_path()}|unset"


def test_cli_reports_an_invalid_domain_id_without_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert loopback_env_main(["--domain-id", "500"]) == 2  # a usage error, like every command's
    error_output = capsys.readouterr().err
    assert "ROS_DOMAIN_ID" in error_output and "Traceback" not in error_output


# --------------------------------------------------------------- shell twin (ros_env.sh)


def _source_ros_env_sh(repo_root: Path, environment: dict[str, str], then: str) -> subprocess.CompletedProcess[str]:
    script = repo_root / "scripts" / "ros_env.sh"
    return subprocess.run(
        ["bash", "-c", f'set -u; source "{script}" && {then}'],
        env=environment,
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.ros
def test_ros_env_sh_sets_the_same_variables_as_the_python_side(repo_root: Path) -> None:
    names = sorted(loopback_settings(domain_id=17)) + list(REMOVED_ENV_VARS)
    printer = "; ".join(f'echo "{name}=${{{name}-<unset>}}"' for name in names)
    environment = {"PATH": os.environ["PATH"], "ROS_DOMAIN_ID": "17", "ROS_LOCALHOST_ONLY": "1"}

    result = _source_ros_env_sh(repo_root, environment, printer)

    assert result.returncode == 0, result.stderr
    shell_values = dict(line.split("=", 1) for line in result.stdout.splitlines())
    expected = dict(loopback_settings(domain_id=17))
    expected.update({name: "<unset>" for name in REMOVED_ENV_VARS})
    assert shell_values == expected


@pytest.mark.ros
def test_ros_env_sh_derives_the_domain_from_the_shell_pid_like_python(repo_root: Path) -> None:
    result = _source_ros_env_sh(repo_root, {"PATH": os.environ["PATH"]}, 'echo "$$ $ROS_DOMAIN_ID"')
    assert result.returncode == 0, result.stderr
    shell_pid, domain_id = (int(field) for field in result.stdout.split())
    assert domain_id == derived_domain_id(shell_pid)


@pytest.mark.ros
@pytest.mark.parametrize("bad_value", ["abc", "233", "-1"])
def test_ros_env_sh_rejects_an_invalid_domain_id(repo_root: Path, bad_value: str) -> None:
    result = _source_ros_env_sh(repo_root, {"PATH": os.environ["PATH"], "ROS_DOMAIN_ID": bad_value}, "echo sourced")
    assert result.returncode != 0
    assert "sourced" not in result.stdout
    assert "ROS_DOMAIN_ID" in result.stderr


# ------------------------------------------------------------------------------ profile


def _profile_root() -> ElementTree.Element:
    return ElementTree.parse(profile_path()).getroot()


def test_profile_whitelists_exactly_the_loopback_address() -> None:
    root = _profile_root()
    descriptors = root.findall("dds:profiles/dds:transport_descriptors/dds:transport_descriptor", FASTDDS_NAMESPACE)
    kinds = sorted(descriptor.findtext("dds:type", namespaces=FASTDDS_NAMESPACE) for descriptor in descriptors)
    assert kinds == ["SHM", "UDPv4"]
    udp = next(d for d in descriptors if d.findtext("dds:type", namespaces=FASTDDS_NAMESPACE) == "UDPv4")
    whitelist = [a.text.strip() for a in udp.findall("dds:interfaceWhiteList/dds:address", FASTDDS_NAMESPACE)]
    assert whitelist == [LOOPBACK_ADDRESS]
    assert udp.findall("dds:interfaceWhiteList/dds:interface", FASTDDS_NAMESPACE) == []


def test_profile_default_participant_uses_only_the_declared_transports_and_unicast_loopback() -> None:
    root = _profile_root()
    defaults = [
        participant
        for participant in root.findall("dds:profiles/dds:participant", FASTDDS_NAMESPACE)
        if participant.get("is_default_profile") == "true"
    ]
    assert len(defaults) == 1
    rtps = defaults[0].find("dds:rtps", FASTDDS_NAMESPACE)
    assert rtps is not None
    assert rtps.findtext("dds:useBuiltinTransports", namespaces=FASTDDS_NAMESPACE) == "false"

    declared = {
        d.findtext("dds:transport_id", namespaces=FASTDDS_NAMESPACE)
        for d in root.findall("dds:profiles/dds:transport_descriptors/dds:transport_descriptor", FASTDDS_NAMESPACE)
    }
    used = [t.text for t in rtps.findall("dds:userTransports/dds:transport_id", FASTDDS_NAMESPACE)]
    assert sorted(used) == sorted(declared)

    builtin = rtps.find("dds:builtin", FASTDDS_NAMESPACE)
    assert builtin is not None
    for list_name in ("metatrafficUnicastLocatorList", "initialPeersList"):
        addresses = [
            a.text for a in builtin.findall(f"dds:{list_name}/dds:locator/dds:udpv4/dds:address", FASTDDS_NAMESPACE)
        ]
        assert addresses == [LOOPBACK_ADDRESS], list_name
    assert builtin.find("dds:metatrafficMulticastLocatorList", FASTDDS_NAMESPACE) is None


# ------------------------------------------------------------- sockets of a process (/proc)

PROC_SOCKET_TABLES = {"udp": socket.AF_INET, "udp6": socket.AF_INET6, "tcp": socket.AF_INET, "tcp6": socket.AF_INET6}


def _decode_proc_address(hex_address: str, family: int) -> str:
    """Decode /proc/net/{udp,tcp}[6] addresses: 32-bit words printed in host byte order."""
    words = [int(hex_address[i : i + 8], 16) for i in range(0, len(hex_address), 8)]
    return socket.inet_ntop(family, b"".join(struct.pack("=I", word) for word in words))


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for descriptor in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(descriptor)
        except OSError:  # closed between listing and reading
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    return inodes


def _bound_ip_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of every IP socket the process holds."""
    inodes = _socket_inodes(pid)
    bound = []
    for protocol, family in PROC_SOCKET_TABLES.items():
        table = Path(f"/proc/{pid}/net/{protocol}")
        if not table.exists():
            continue
        for row in table.read_text().splitlines()[1:]:
            fields = row.split()
            local, inode = fields[1], fields[9]
            if inode in inodes:
                address, port = local.split(":")
                bound.append((protocol, _decode_proc_address(address, family), int(port, 16)))
    return bound


# ----------------------------------------------------------------------------- exchange


@contextmanager
def _running(command: list[str], environment: dict[str, str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Start a child process, its stdout and stderr into ``log_path`` (Fast DDS 2.x logs
    its errors to stdout), and make sure it is gone afterwards, whatever happens."""
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(command, env=environment, stdout=log_file, stderr=subprocess.STDOUT)
        try:
            yield process
        finally:
            if process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=SHUTDOWN_GRACE_S)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(timeout=SHUTDOWN_GRACE_S)


def _wait_for_line(process: subprocess.Popen[bytes], log_path: Path, prefix: str, timeout_s: float) -> str | None:
    """The first line of ``log_path`` starting with ``prefix``; None at timeout or process exit."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        exited = process.poll() is not None
        for line in log_path.read_text(errors="replace").splitlines():
            if line.startswith(prefix):
                return line
        if exited:
            return None
        time.sleep(LOG_POLL_PERIOD_S)
    return None


@pytest.mark.ros
def test_two_processes_exchange_a_message_over_loopback_only(ros_env: dict[str, str], tmp_path: Path) -> None:
    unique = f"{os.getpid()}_{uuid.uuid4().hex[:12]}"
    topic = f"/selfmon_loopback_test_{unique}"
    payload = f"hello-{unique}"
    lifetime = str(CHILD_LIFETIME_S)
    publisher_command = [sys.executable, "-c", PUBLISHER_CODE, topic, payload, lifetime, str(PUBLISH_PERIOD_S)]
    subscriber_command = [sys.executable, "-c", SUBSCRIBER_CODE, topic, payload, lifetime]

    subscriber_log, publisher_log = tmp_path / "subscriber.log", tmp_path / "publisher.log"
    with (
        _running(subscriber_command, ros_env, subscriber_log) as subscriber,
        _running(publisher_command, ros_env, publisher_log) as publisher,
    ):
        line = _wait_for_line(subscriber, subscriber_log, "RECEIVED", EXCHANGE_TIMEOUT_S)
        sockets = {"publisher": _bound_ip_sockets(publisher.pid), "subscriber": _bound_ip_sockets(subscriber.pid)}

    logs = {
        "publisher": publisher_log.read_text(errors="replace"),
        "subscriber": subscriber_log.read_text(errors="replace"),
    }
    for name, text in logs.items():
        assert FASTDDS_XML_ERROR_TAG not in text, f"{name}: Fast DDS rejected the profile:\n{text}"
    assert line is not None, f"no message within {EXCHANGE_TIMEOUT_S} s; output: {logs}"
    _, domain_id, received_payload = line.split(" ", 2)
    assert received_payload == payload
    assert domain_id == ros_env["ROS_DOMAIN_ID"]

    for name, bound in sockets.items():
        assert any(protocol == "udp" for protocol, _, _ in bound), f"{name}: no UDP socket, profile not in use? {bound}"
        not_loopback = [entry for entry in bound if not ipaddress.ip_address(entry[1]).is_loopback]
        assert not_loopback == [], f"{name}: sockets bound outside loopback: {not_loopback}"
