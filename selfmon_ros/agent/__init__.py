"""The self-monitoring agent's ROS-free core: config, vocabulary, model and batching.

Imports torch and :mod:`graph_sim`, never rclpy, so training and tests run without ROS.
"""

from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.vocab import Vocabulary

__all__ = ["AgentConfig", "Vocabulary"]
