"""The parameters of the fidel_ros nodes (monitor and stop bridge), declared once.

Each node declares its parameters from its table here (name, default, description,
constraint). The monitor's is derived from the settings table
(fidel_ros.runtime.settings.SETTINGS), which `fidel replay`'s options come from too;
config/monitor.yaml and config/stop_bridge.yaml carry the same defaults (checked by
test/ros/test_parameters.py). ROS's numeric ranges cannot say "open" or "unbounded", nor
list choices: those are stated as text and checked by the node at start-up and on each
change.
"""

from __future__ import annotations

from dataclasses import dataclass
import difflib
from typing import Any, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

from fidel_ros.errors import RosError
from fidel_ros.runtime.settings import Setting, SETTINGS


class UnknownParameterError(RosError, ValueError):
    """A parameter given to a node (-p, a params file) that it does not have."""


_KINDS = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


@dataclass(frozen=True)
class Parameter:
    """One node parameter; its type is the type of ``default``."""

    name: str
    default: Any
    description: str
    runtime: bool = False                          # may change while the node runs
    float_range: tuple[float, float] | None = None
    int_range: tuple[int, int] | None = None
    constraints: str = ''                          # what the range cannot say, as text

    def descriptor(self) -> ParameterDescriptor:
        """A typed descriptor with the ranges, read-only unless ``runtime``."""
        desc = ParameterDescriptor(description=self.description,
                                   type=_KINDS[type(self.default)], read_only=not self.runtime,
                                   additional_constraints=self.constraints)
        if self.float_range is not None:
            desc.floating_point_range = [FloatingPointRange(
                from_value=self.float_range[0], to_value=self.float_range[1], step=0.0)]
        if self.int_range is not None:
            desc.integer_range = [IntegerRange(
                from_value=self.int_range[0], to_value=self.int_range[1], step=1)]
        return desc


def declare_parameters(node: Any, table: Sequence[Parameter], refuse_unknown: bool = False
                       ) -> None:
    """Declare every parameter of ``table`` on ``node`` with its default and descriptor.

    ``refuse_unknown``: UnknownParameterError for a parameter given to the node that is
    neither declared nor one of the other fidel node's (one params file may hold both under
    /**), naming the nearest it has: rclpy ignores such a name without a word, so a typo
    (``input_timeout`` for ``input_timeout_s``) would leave its setting at the default."""
    for parameter in table:
        node.declare_parameter(parameter.name, parameter.default, parameter.descriptor())
    if not refuse_unknown:
        return
    others = {p.name for p in (*MONITOR_PARAMETERS, *STOP_BRIDGE_PARAMETERS)}
    given = getattr(node, '_parameter_overrides', {})  # rclpy has no public accessor
    unknown = sorted(name for name in given if not node.has_parameter(name)
                     and name not in others and not name.startswith('qos_overrides.'))
    if unknown:
        names = [p.name for p in table]
        said = ', '.join(name + ''.join(f' (did you mean {near}?)' for near in
                                        difflib.get_close_matches(name, names, 1))
                         for name in unknown)
        raise UnknownParameterError(
            f'{node.get_name()} has no parameter {said}: rclpy would ignore such a name and '
            'keep the default; fix its name (`--help` of the node, README "Parameters")')


def defaults(table: Sequence[Parameter]) -> dict[str, Any]:
    """Name -> default of every parameter of ``table``."""
    return {parameter.name: parameter.default for parameter in table}


def monitor_parameter(setting: Setting) -> Parameter:
    """The node parameter of a setting: a closed range as ROS's range, any other (open,
    unbounded) and the choices as text."""
    closed = setting.range if setting.range is not None and setting.range.closed else None
    if closed is None or closed.low is None or closed.high is None:
        return Parameter(setting.name, setting.default, setting.description,
                         runtime=setting.runtime, constraints=setting.constraints())
    if setting.kind is int:
        return Parameter(setting.name, setting.default, setting.description,
                         runtime=setting.runtime, int_range=(int(closed.low), int(closed.high)))
    return Parameter(setting.name, setting.default, setting.description,
                     runtime=setting.runtime, float_range=(closed.low, closed.high))


MONITOR_PARAMETERS: tuple[Parameter, ...] = tuple(monitor_parameter(s) for s in SETTINGS)

STOP_BRIDGE_PARAMETERS: tuple[Parameter, ...] = (
    Parameter('stop_service', '/robot/stop', "Name of the robot's stop service."),
    Parameter('stop_service_type', 'trigger',
              'Type of the stop service: trigger (std_srvs/Trigger), empty (std_srvs/Empty) '
              'or setbool (std_srvs/SetBool).'),
    Parameter('setbool_value', True, 'The data field sent when stop_service_type is setbool.'),
    Parameter('retry_initial_s', 0.5, 'Delay before the first retry, in seconds.',
              float_range=(0.01, 60.0)),
    Parameter('retry_max_s', 5.0, 'Longest delay between retries, in seconds.',
              float_range=(0.01, 600.0)),
    Parameter('retry_factor', 2.0, 'Backoff factor between consecutive retries.',
              float_range=(1.0, 10.0)),
    Parameter('call_timeout_s', 5.0,
              'A call without a response after this many seconds is reported as an error '
              'and awaited (a request cannot be recalled, so it is not sent again unless '
              'the service goes away).',
              float_range=(0.1, 600.0)),
    Parameter('max_attempts', 0,
              'Give up after this many attempts per stop event (0: never give up).',
              int_range=(0, 1000000)),
    Parameter('heartbeat_timeout_s', 2.0,
              'Stop the robot when the monitor has been silent on fidel/failure this long '
              '(it re-publishes every heartbeat_period_s, default 0.5 s); 0: off.',
              float_range=(0.0, 3600.0)),
    Parameter('startup_timeout_s', 5.0,
              'Log an error and report it on /diagnostics when no monitor publishes '
              'fidel/failure within this many seconds of start-up.',
              float_range=(0.1, 3600.0)),
)
