"""What the fidel_ros executables share: their command line and their main loop."""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

import rclpy
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

from fidel_ros.errors import RosError


class BadRosArguments(RosError, ValueError):
    """The ROS arguments (``--ros-args ...``) cannot be parsed; the message says which."""


def command_line(program: str, argv: Sequence[str] | None) -> list[str]:
    """The whole command line as rclpy takes it: the program, then ``argv`` (default:
    ``sys.argv[1:]``)."""
    return [program, *(sys.argv[1:] if argv is None else argv)]


def parse_own_args(parser: argparse.ArgumentParser, line: Sequence[str]) -> argparse.Namespace:
    """The program's own arguments of ``line``, parsed (rclpy strips the ROS ones, from
    ``--ros-args`` to ``--``); BadRosArguments when rclpy cannot parse those."""
    try:
        own = remove_ros_args(list(line))
    except _rclpy.RCLError as exc:
        raise BadRosArguments(f'bad ROS arguments: {exc}') from None
    return parser.parse_args(own[1:])


def init(line: Sequence[str]) -> None:
    """rclpy.init with the command line's ROS arguments (BadRosArguments if they fail)."""
    try:
        rclpy.init(args=list(line))
    except _rclpy.RCLError as exc:
        raise BadRosArguments(f'bad ROS arguments: {exc}') from None


def run_node(program: str, parser: argparse.ArgumentParser, make_node: Callable[..., Node],
             setup_errors: tuple[type[BaseException], ...], argv: Sequence[str] | None = None,
             on_stop: Callable[[Node], None] | None = None) -> int:
    """The main of an executable that spins one node: parse its own arguments, start rclpy
    with the ROS ones, make the node (``make_node`` takes the parsed arguments as keywords)
    and spin it until Ctrl-C or shutdown, then destroy it. ``on_stop(node)`` is called on a
    deliberate stop (Ctrl-C, SIGTERM, shutdown), not when spinning raised.

    A setup error (one of ``setup_errors`` from ``make_node``, or unparseable ROS arguments)
    is one line on stderr, ``PROGRAM: cannot start: MESSAGE``, and exit status 2.
    """
    line = command_line(program, argv)
    node: Node | None = None
    try:
        args = parse_own_args(parser, line)
        init(line)
        try:
            node = make_node(**vars(args))
        except setup_errors as exc:
            print(f'{program}: cannot start: {exc}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spin_until_shutdown(executor)
        if on_stop is not None:
            on_stop(node)
    except BadRosArguments as exc:
        print(f'{program}: cannot start: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # while the node was being made
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def spin_until_shutdown(executor: Executor) -> None:
    """Spin ``executor`` until Ctrl-C or shutdown.

    SIGINT shuts the context down at once (rclpy's signal handler), also under a callback
    that is publishing at that instant: the error that publish raises then ("context is
    invalid") is the shutdown, not a failure of the node. An error while the context is
    valid is raised.
    """
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if executor.context.ok():
            raise
