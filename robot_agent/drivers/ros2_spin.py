"""A throw-away rclpy node in a context of its own, spun on a thread: what the ROS 2 tests
and the ROS 2 latency benchmark play the robot's side with."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


@contextmanager
def spinning_node(name: str, before_spin: Callable[[Node], object] | None = None) -> Iterator[Node]:
    """A node spun on a thread until the block ends; its context is shut down after.

    `before_spin(node)` runs before the thread spins: rclpy's ActionClient registers with its
    node before it is complete, and a node already spinning can fail on it."""
    context = Context()
    rclpy.init(args=[name], context=context)
    node = Node(name, context=context)
    if before_spin is not None:
        before_spin(node)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        executor.shutdown()
        spinner.join()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
