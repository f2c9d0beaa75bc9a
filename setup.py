"""Packaging for selfmon_ros (ROS 2 ament_python; also installable with plain pip).

Installs the ament index marker and package.xml where ``ros2 pkg`` / ``ament_index_python``
look for them, the shipped configuration under ``share/selfmon_ros``, and the console
scripts into ``lib/selfmon_ros`` (see setup.cfg) where ``ros2 run`` looks.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE_NAME = "selfmon_ros"
HERE = Path(__file__).resolve().parent


def _version_from_package_xml() -> str:
    """package.xml is the single source of the version (colcon and rosdep read it there)."""
    version = ElementTree.parse(HERE / "package.xml").getroot().findtext("version")
    if not version:
        raise ValueError(f"{HERE / 'package.xml'}: <version> is missing or empty")
    return version.strip()


def _files_in(directory: str, pattern: str = "*") -> list[str]:
    """Repo-relative paths of the files matching ``pattern`` directly in ``directory``."""
    return sorted(str(path.relative_to(HERE)) for path in (HERE / directory).glob(pattern) if path.is_file())


CONSOLE_SCRIPTS = [
    "graph_sim = graph_sim.cli:main",
    "loopback_env = selfmon_ros.ros_env:main",
    "sim = selfmon_ros.sim_node:main",
    "agent = selfmon_ros.agent_node:main",
    "features = selfmon_ros.features_node:main",
    "evaluate = selfmon_ros.evaluate:main",
    # ROS 2 node executables (sim, agent, features, evaluate) are registered here as they land.
]

setup(
    name=PACKAGE_NAME,
    version=_version_from_package_xml(),
    description="Self-Monitoring Navigation Agent for vision-and-language navigation, as ROS 2 nodes",
    license="Apache-2.0",
    maintainer="selfmon_ros maintainers",
    maintainer_email="maintainer@selfmon-ros.org",
    python_requires=">=3.11",
    packages=find_packages(
        include=[PACKAGE_NAME, f"{PACKAGE_NAME}.*", "graph_sim", "graph_sim.*"], exclude=["tests", "tests.*"]
    ),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE_NAME}"]),
        (f"share/{PACKAGE_NAME}", ["package.xml"]),
        (f"share/{PACKAGE_NAME}/config", _files_in("config")),
        (f"share/{PACKAGE_NAME}/msg_docs", _files_in("msg_docs", "*.md")),
    ],
    # The shipped compact checkpoint (selfmon_ros/data/), so the agent navigates right after install.
    package_data={PACKAGE_NAME: ["data/*.pt"]},
    zip_safe=False,
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
