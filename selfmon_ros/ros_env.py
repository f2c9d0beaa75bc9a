"""DDS environment that keeps every ROS 2 process of this project on the loopback interface.

It imports no ROS module (it only computes environment variables), so it serves before
``rclpy`` is imported and for child processes. What it sets and why, and how to opt in to
several hosts: README, "DDS stays on this machine by default".
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from graph_sim.command import run_command

PACKAGE_NAME = "selfmon_ros"
PROFILE_FILE_NAME = "fastdds_localhost.xml"
PROFILE_SUBDIR = "config"
LOOPBACK_ADDRESS = "127.0.0.1"

RMW_IMPLEMENTATION = "rmw_fastrtps_cpp"
DISCOVERY_RANGE = "SYSTEM_DEFAULT"
FALLBACK_BUILTIN_TRANSPORTS = "SHM"

# Fast DDS accepts domains 0..232 (port = 7400 + 250 * domain + offsets must fit in 16 bits).
DOMAIN_ID_LIMIT = 232
# Derived domains avoid 0 (everybody's default) and stay at or below 101, the largest domain
# whose ports lie below Linux's ephemeral port range.
DOMAIN_ID_MIN = 10
DOMAIN_ID_MAX = 101

PROFILE_ENV_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
REMOVED_ENV_VARS = ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER")

__all__ = [
    "DOMAIN_ID_MAX",
    "DOMAIN_ID_MIN",
    "LOOPBACK_ADDRESS",
    "REMOVED_ENV_VARS",
    "apply_loopback_env",
    "derived_domain_id",
    "loopback_env",
    "loopback_settings",
    "main",
    "profile_path",
]


def profile_path() -> Path:
    """The shipped Fast DDS loopback profile.

    Looked up in the source tree first (running from a checkout or an editable install),
    then in the installed ``share/selfmon_ros/config`` of an ament prefix (colcon install,
    found through ``ament_index_python`` when it is importable), then under
    ``sys.prefix/share`` (a plain ``pip install``).
    """
    source_tree_copy = Path(__file__).resolve().parent.parent / PROFILE_SUBDIR / PROFILE_FILE_NAME
    candidates = [source_tree_copy]
    share_dir = _ament_share_directory()
    if share_dir is not None:
        candidates.append(share_dir / PROFILE_SUBDIR / PROFILE_FILE_NAME)
    candidates.append(Path(sys.prefix) / "share" / PACKAGE_NAME / PROFILE_SUBDIR / PROFILE_FILE_NAME)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"Fast DDS profile {PROFILE_FILE_NAME} not found; searched: {searched}")


def _ament_share_directory() -> Path | None:
    """``share/selfmon_ros`` of the ament prefix that holds the package, if any."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(PACKAGE_NAME, print_warning=False))
    except (PackageNotFoundError, ValueError, OSError):  # OSError: AMENT_PREFIX_PATH unset
        return None


def derived_domain_id(pid: int | None = None) -> int:
    """A domain id in [DOMAIN_ID_MIN, DOMAIN_ID_MAX] chosen from a process id.

    Same formula as ``scripts/ros_env.sh`` (``$$ % span + min``), so a shell and the
    Python side agree for the same pid.
    """
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    return (os.getpid() if pid is None else pid) % span + DOMAIN_ID_MIN


def _validated_domain_id(value: int | str, source: str) -> int:
    """An integer domain id in 0..DOMAIN_ID_LIMIT, else ValueError naming where it came from."""
    is_integer = (isinstance(value, int) and not isinstance(value, bool)) or (
        isinstance(value, str) and value.isascii() and value.isdigit()
    )
    if not is_integer or not 0 <= int(value) <= DOMAIN_ID_LIMIT:
        raise ValueError(f"{source}: ROS_DOMAIN_ID must be an integer in 0..{DOMAIN_ID_LIMIT}, got {value!r}")
    return int(value)


def loopback_settings(domain_id: int | None = None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Only the variables :func:`loopback_env` sets (not the removed ones), as a dict."""
    environment = os.environ if base is None else base
    if domain_id is not None:
        chosen = _validated_domain_id(domain_id, "domain_id argument")
    elif environment.get("ROS_DOMAIN_ID", "").strip():
        chosen = _validated_domain_id(environment["ROS_DOMAIN_ID"].strip(), "environment")
    else:
        chosen = derived_domain_id()
    return {
        **dict.fromkeys(PROFILE_ENV_VARS, str(profile_path())),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": DISCOVERY_RANGE,
        "FASTDDS_BUILTIN_TRANSPORTS": FALLBACK_BUILTIN_TRANSPORTS,
        "RMW_IMPLEMENTATION": RMW_IMPLEMENTATION,
        "ROS_DOMAIN_ID": str(chosen),
    }


def loopback_env(domain_id: int | None = None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """A full environment (``base``, default ``os.environ``) with the loopback DDS settings.

    Suitable as ``env=`` for a subprocess. ``domain_id`` overrides any ``ROS_DOMAIN_ID`` of
    ``base``; without either, one is derived from this process's id.
    """
    environment = dict(os.environ if base is None else base)
    for name in REMOVED_ENV_VARS:
        environment.pop(name, None)
    environment.update(loopback_settings(domain_id, base=environment))
    return environment


def apply_loopback_env(domain_id: int | None = None) -> dict[str, str]:
    """Put the loopback settings into ``os.environ`` (before rclpy is initialised).

    Returns the settings applied.
    """
    settings = loopback_settings(domain_id)
    for name in REMOVED_ENV_VARS:
        os.environ.pop(name, None)
    os.environ.update(settings)
    return settings


def main(argv: Sequence[str] | None = None) -> int:
    """Print the loopback settings as shell ``export`` lines, for ``eval "$(...)"``."""
    parser = argparse.ArgumentParser(
        prog="loopback_env",
        description="Print shell commands that keep ROS 2 / Fast DDS traffic on 127.0.0.1 "
        '(use: eval "$(ros2 run selfmon_ros loopback_env)").',
    )
    parser.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID to use (default: $ROS_DOMAIN_ID, else derived from the process id)",
    )
    args = parser.parse_args(argv)
    return run_command("loopback_env", lambda: _print_exports(args.domain_id))


def _print_exports(domain_id: int | None) -> None:
    settings = loopback_settings(domain_id)
    for name in REMOVED_ENV_VARS:
        print(f"unset {name}")
    for name, value in settings.items():
        print(f"export {name}={shlex.quote(value)}")


if __name__ == "__main__":
    sys.exit(main())
