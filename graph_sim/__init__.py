"""graph_sim: navigation-graph worlds for vision-and-language navigation.

Pure Python (numpy + networkx + scipy): no ROS and no torch, so the world, its file
formats and its metrics can be used and tested anywhere. Positions, headings, elevations
and the 36 views follow the Matterport3D simulator: msg_docs/conventions.md.
"""

from importlib import metadata as _metadata
from pathlib import Path as _Path
from xml.etree import ElementTree as _ElementTree


def package_version() -> str:
    """The version in package.xml (its only home): installed metadata, else the checkout's file."""
    try:
        return _metadata.version("selfmon_ros")
    except _metadata.PackageNotFoundError:
        package_xml = _Path(__file__).resolve().parent.parent / "package.xml"
        return (_ElementTree.parse(package_xml).getroot().findtext("version") or "unknown").strip()


__version__ = package_version()
