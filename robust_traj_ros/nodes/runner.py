"""The one ``main()`` every node shares (in the style of ros2/demos ``demo_nodes_py``)."""

from __future__ import annotations

from typing import Callable

import rclpy
import rclpy.exceptions
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node


def run_node(make_node: Callable[[], Node], name: str, config_errors: tuple = (),
             args=None) -> int:
    """Init rclpy, build the node, spin it on a SingleThreadedExecutor until Ctrl-C or an
    external shutdown, then clean up. Returns the process exit status: 1 when the node
    refuses its parameters or config (the reason is logged as fatal), else 0."""
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = make_node()
        except (*config_errors, rclpy.exceptions.InvalidParameterValueException,
                rclpy.exceptions.ParameterException) as e:
            get_logger(name).fatal(f"invalid parameters: {e}")
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
