"""Node ``fidel`` (executable ``monitor``): scores camera frames against a memory of demos.

One managed node, ``MonitorNode`` (fidel_ros.ros.monitor_node), modelled on ros2/demos
``lifecycle_py``: on_configure checks the settings, loads the memory and creates the
publishers, subscriptions, timer and service it holds by handle; on_activate starts
scoring; on_deactivate stops it; on_cleanup and on_shutdown destroy what on_configure
created. ``monitor --lifecycle`` runs it for a lifecycle manager. ``Monitor``, what plain
``monitor`` runs, is that node configuring and activating itself once it spins (a bad
setting: the process exits with status 2 and one line, before it publishes anything).

``~/failure`` (std_msgs/Bool, reliable, transient local) is a plain publisher that exists
in every state: the e-stop signal and the heartbeat. It is true while the robot must be
stopped: a confirmed failure (latched until ``~/reset``), no frame for ``input_timeout_s``
while active (latched too), or a monitor that cannot score (its configure failed). Its
first message comes when the first configure ends, so a monitor that cannot score says
true from its first message; from then on it is re-published every ``heartbeat_period_s``
on the steady clock. Nothing else is published while the node is not active, but for the
plain node's /diagnostics.

Threads: the camera and joint-state callbacks only store the newest message (the camera's
frame accounting, fidel_ros.runtime.frames); a scoring thread runs the decision path
(fidel_ros.ros.monitor_threads); the VLM runs in the semantic filter's ``VlmWorker`` thread;
services, parameters and diagnostics run on a SingleThreadedExecutor (its callbacks are
short but for configure, which loads the memory), and the heartbeat has a thread of its own,
so it beats on while a memory loads. (rclpy's MultiThreadedExecutor received only a third
of a 60 Hz camera's frames here: docs/benchmarks.md, "Live".)
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Sequence

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.exceptions import NameValidationException, ParameterException

from fidel_ros.ros.common import run_node
from fidel_ros.ros.monitor_node import MonitorNode, SUCCESS
from fidel_ros.ros.monitor_settings import check_settings, MonitorSetupError


class Monitor(MonitorNode):
    """The plain monitor: the managed node, configured and activated as soon as it spins,
    and reporting on /diagnostics in every state (its cannot-score state included).

    Bad settings raise MonitorSetupError from the constructor, before anything is published.
    """

    def __init__(self) -> None:
        super().__init__()
        try:
            check_settings(self.settings)
        except MonitorSetupError:
            self.destroy_node()
            raise
        self._start = self.create_timer(0.0, self._start_once, clock=self.steady)

    def _diagnostics_publisher(self) -> Any:
        return self.create_publisher(DiagnosticArray, '/diagnostics', 10)

    def _start_once(self) -> None:
        self.destroy_timer(self._start)
        if self.trigger_configure() == SUCCESS:
            self.trigger_activate()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='monitor',
        description='Node fidel: scores camera frames against a FIDeL memory and publishes '
                    '~/score, ~/heatmap, ~/anomaly, ~/failure (latched, the heartbeat), '
                    '~/events and /diagnostics; service ~/reset. Settings are ROS parameters '
                    '(memory is required), e.g. monitor --ros-args -p memory:=memory.fidel '
                    '-r image:=/camera/image_raw, or --params-file config/monitor.yaml.')
    parser.add_argument('--lifecycle', action='store_true',
                        help='run as a managed (lifecycle) node: configure loads the memory, '
                             'activate starts scoring')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``monitor`` executable."""
    return run_node('monitor', build_parser(), _node,
                    (ValueError, ParameterException, NameValidationException), argv,
                    on_stop=_stopped)


def _stopped(node: Any) -> None:
    node.stopped_deliberately()


def _node(lifecycle: bool) -> MonitorNode:
    return MonitorNode() if lifecycle else Monitor()


if __name__ == '__main__':
    sys.exit(main())
