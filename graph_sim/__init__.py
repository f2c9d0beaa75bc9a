"""graph_sim: navigation-graph worlds for vision-and-language navigation.

Pure Python (numpy + networkx + scipy): no ROS and no torch, so the world, its file
formats and its metrics can be used and tested anywhere.

Conventions (identical to the Matterport3D simulator):

* positions are metres in the scan's world frame, z up;
* heading is the rotation about z, 0 pointing along +y and positive **clockwise**
  (seen from above), in radians, usually wrapped to [0, 2*pi);
* elevation is the rotation about the camera's x axis, 0 level and positive **up**;
* the panorama is discretised into 36 views: index = 12 * elevation_level + heading_bin,
  elevation levels -30, 0, +30 degrees (0, 1, 2), heading bins 0, 30, ..., 330 degrees.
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
