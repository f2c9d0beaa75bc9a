"""The ``main()`` every node shares: init, build, spin, stop cleanly on Ctrl-C, shut down.

Building the node is where bad parameters and data files are found; those end the
process with exit status 2 and a one-line message naming what was wrong, not a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

EXIT_CONFIG_ERROR = 2

NodeT = TypeVar("NodeT", bound=Node)


def run_node(
    name: str,
    build: Callable[[], NodeT],
    spin: Callable[[NodeT], None],
    config_errors: tuple[type[BaseException], ...],
    args: Sequence[str] | None = None,
) -> int:
    """Run one node until ``spin`` returns or Ctrl-C; 0 on a clean stop, 2 on a config error."""
    rclpy.init(args=args)
    node: NodeT | None = None
    try:
        try:
            node = build()
        except config_errors as error:  # bad parameters or files: say which, no traceback
            print(f"{name}: error: {error}", file=sys.stderr)
            return EXIT_CONFIG_ERROR
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # Ctrl-C shuts the context down under a message the executor is taking, and rclpy
        # reports that as a RuntimeError: a clean stop. Anything else is a real error.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
