"""The parameters of the fidel_ros nodes (monitor and stop bridge), declared once.

Each node declares its parameters from its table here (name, default, description,
constraint); config/monitor.yaml and config/stop_bridge.yaml carry the same defaults and
the `fidel` CLI's options shared with the monitor the same defaults too (both checked by
test/ros/test_parameters.py). The ranges of the settings the node shares with the CLI come
from fidel_ros.core.settings.RANGES; ROS's numeric ranges cannot say "open" or "unbounded",
so those are stated as text and checked by the node at start-up and on each change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

from fidel_ros.core.choices import DEFAULT_RULE, SEARCHES, THRESHOLD_RULES
from fidel_ros.core.device import DEFAULT_DEVICE, DEVICE_HELP
from fidel_ros.core.settings import RANGES
from fidel_ros.semantic import VLM_PARAMETERS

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


def declare_parameters(node: Any, table: Sequence[Parameter]) -> None:
    """Declare every parameter of ``table`` on ``node`` with its default and descriptor."""
    for parameter in table:
        node.declare_parameter(parameter.name, parameter.default, parameter.descriptor())


def defaults(table: Sequence[Parameter]) -> dict[str, Any]:
    """Name -> default of every parameter of ``table``."""
    return {parameter.name: parameter.default for parameter in table}


def _ranged(name: str) -> str:
    """The range of a setting of fidel_ros.core.settings, as a constraint text."""
    extra = ' or -1 (the calibrated fraction)' if name == 'patch_fraction' else ''
    return f'in {RANGES[name].text()}{extra}'


MONITOR_PARAMETERS: tuple[Parameter, ...] = (
    Parameter('memory', '', 'Memory file built by `fidel build-memory` (required).'),
    Parameter('threshold_rule', DEFAULT_RULE,
              'Decision rule: cp_fused (CP on visual and joint deviation), cp_space (CP '
              'time+space), cp_time, gaussian, global_quantile.',
              constraints='one of ' + ', '.join(THRESHOLD_RULES)),
    Parameter('compare_rules', False,
              'Also decide the other threshold rules on every frame and set their raw flags '
              'on ~/score (anomaly_<rule>), to compare them; false: only the active rule is '
              'decided and the other flags stay false.'),
    Parameter('patch_fraction', -1.0,
              'CP-space: fraction of watched patches above their bound that makes a frame '
              'anomalous; -1 keeps the fraction the memory was calibrated with.',
              runtime=True, constraints=_ranged('patch_fraction')),
    Parameter('mask', '',
              'Optional mask image (PNG, camera size, white = watched); it must be the one '
              'the memory was calibrated with (fidel build-memory --mask).'),
    Parameter('search', '',
              'Alignment search: ' + ', '.join(SEARCHES) + '; empty: the one the memory was '
              'calibrated with (another one is refused).'),
    # auto: the same settings serve a robot with a GPU and one without
    Parameter('device', DEFAULT_DEVICE, f'Torch device: {DEVICE_HELP}.'),
    Parameter('torch_threads', 1,
              'CPU threads for torch. One thread is faster on small machines shared with '
              'DDS, the camera driver and the policy: see docs/benchmarks.md.',
              constraints=_ranged('torch_threads')),
    Parameter('encoder_weights', '',
              "Optional local weights of the memory's encoder (default: the packaged ones)."),
    Parameter('task_description', '',
              'Task told to the VLM; empty uses the task stored in the memory.', runtime=True),
    Parameter('debounce', 1, 'Anomalous frames in a row before the anomaly flag is raised.',
              runtime=True, constraints=_ranged('debounce')),
    Parameter('heatmap.enabled', True,
              'Publish the heatmap overlay on ~/heatmap and ~/heatmap/compressed.',
              runtime=True),
    Parameter('heatmap.every_n', 1, 'Publish the heatmap of every n-th scored frame.',
              runtime=True, int_range=(1, 1000)),
    Parameter('image_transport', 'raw',
              'raw: sensor_msgs/Image on image; compressed: sensor_msgs/CompressedImage on '
              "<image>/compressed (image_transport's naming)."),
    Parameter('qos_depth', 1, 'History depth of the camera subscription.',
              int_range=(1, 100)),
    Parameter('joint_slop_s', 0.05,
              'A frame is paired with the joint state nearest in stamp within this many '
              'seconds; without one it is scored without joints (and counted).',
              float_range=(0.0, 10.0)),
    Parameter('idle_reset_s', 0.0,
              'Start a new episode (alignment only) after this many seconds without frames; '
              'it never clears a latched failure (0: never).', float_range=(0.0, 86400.0)),
    Parameter('input_timeout_s', 0.0,
              'While active, no frame for this many seconds latches a failure (the robot is '
              'stopped until ~/reset); 0: off.', float_range=(0.0, 3600.0)),
    Parameter('heartbeat_period_s', 0.5,
              'Period of the heartbeat: ~/failure is re-published this often (steady '
              'clock); the stop bridge stops the robot when it stays silent.',
              float_range=(0.01, 10.0)),
    *(Parameter(f'vlm.{name}', default, f'VLM: {text}.',
                constraints=_ranged(f'vlm.{name}') if f'vlm.{name}' in RANGES else '')
      for name, default, text in VLM_PARAMETERS),
)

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
