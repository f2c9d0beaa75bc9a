"""selfmon_ros: the Self-Monitoring Navigation Agent (Ma et al., ICLR 2019) as ROS 2 nodes.

The ROS-free world model lives in :mod:`graph_sim`; this package holds the ROS 2 side
(nodes, message conversion) and :mod:`selfmon_ros.ros_env`, which keeps DDS traffic on the
loopback interface unless a multi-host setup is asked for explicitly.
"""

from graph_sim import __version__  # noqa: F401  (package.xml's, one package)
