"""Small helpers shared by the fidel_ros executables."""

from __future__ import annotations

import sys
from typing import Sequence

from rclpy.executors import Executor, ExternalShutdownException


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split a command line into (own arguments, ROS arguments).

    ROS arguments are everything between ``--ros-args`` and ``--`` (or the end); the
    returned ROS list keeps the ``--ros-args`` markers so it can go to ``rclpy.init``.
    """
    own: list[str] = []
    ros: list[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            ros.append(arg)
        elif inside and arg == '--':
            inside = False
            ros.append(arg)
        elif inside:
            ros.append(arg)
        else:
            own.append(arg)
    return own, ros


def program_args(argv: Sequence[str] | None) -> list[str]:
    """The command line without the program name (``sys.argv[1:]`` when ``argv`` is None)."""
    return list(sys.argv[1:] if argv is None else argv)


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
