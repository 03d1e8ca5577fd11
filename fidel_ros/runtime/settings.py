"""The monitor's settings, declared once: ``MonitorSettings``, one field per setting.

Each field of ``MonitorSettings`` is one setting: a parameter of the live node (its name,
default, type, description, range or choices, whether it may change while the node runs)
and, where it names an option, an option of `fidel replay`. Everything else comes from
these declarations: ``SETTINGS`` (the rows, as ``Setting``), the node's parameter
descriptors (fidel_ros.ros.parameters), the checks of the node's settings and of replay's
options (the same function, so a value refused live is refused offline with the same
message), replay's options and their help (fidel_ros.tools.cli) and the README's parameter
table (fidel_ros.runtime.settings_table);
config/monitor.yaml carries the same defaults (test/ros/test_parameters.py fails when
either drifts). The node reads its parameters into a MonitorSettings, `fidel replay` makes
one from its options (ReplaySettings extends it), and fidel_ros.runtime.factory builds the
decision path from it. Settings keep the node's conventions: '' for an unset text, -1 for
the calibrated patch fraction. No ROS, no torch here.
"""

from __future__ import annotations

from dataclasses import dataclass, Field, field, fields, MISSING
import math
import os
from typing import Any, Callable, get_type_hints

from fidel_ros.core.choices import (BACKENDS, DEFAULT_MODEL, DEFAULT_RULE, DEFAULT_URL,
                                    ON_ERROR, RESPONSE_FORMATS, SEARCHES, THRESHOLD_RULES,
                                    VERDICTS)
from fidel_ros.core.device import DEFAULT_DEVICE, DEVICE_HELP
from fidel_ros.errors import DecisionError


class SettingError(DecisionError, ValueError):
    """A setting is outside its range or choices; the message names it, them and the value."""


@dataclass(frozen=True)
class Range:
    """A numeric range: low/high None means unbounded; the flags say whether they count."""

    low: float | None
    high: float | None = None
    low_inclusive: bool = True
    high_inclusive: bool = True

    @property
    def closed(self) -> bool:
        """Both ends given and included: ROS's numeric ranges can state it."""
        return (self.low is not None and self.high is not None and self.low_inclusive
                and self.high_inclusive)

    def text(self) -> str:
        lo = '-inf' if self.low is None else f'{self.low:g}'
        hi = 'inf' if self.high is None else f'{self.high:g}'
        left = '[' if self.low_inclusive and self.low is not None else '('
        right = ']' if self.high_inclusive and self.high is not None else ')'
        return f'{left}{lo}, {hi}{right}'

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or
                                     (value == self.low and not self.low_inclusive)):
            return False
        if self.high is not None and (value > self.high or
                                      (value == self.high and not self.high_inclusive)):
            return False
        return True


def _shown(value: Any) -> str:
    return f'{value:g}' if isinstance(value, float) else repr(value)


# A field <group>_<rest> of MonitorSettings is the node parameter <group>.<rest> (a ROS
# parameter namespace, a nested key in config/monitor.yaml).
GROUPS = ('heatmap', 'vlm')
_ROW = 'fidel_setting'  # the key of a field's row in its metadata


def parameter_name(field_name: str) -> str:
    """The node parameter of a MonitorSettings field: ``vlm_url`` is ``vlm.url``."""
    group, _, rest = field_name.partition('_')
    return f'{group}.{rest}' if group in GROUPS and rest else field_name


@dataclass(frozen=True)
class Setting:
    """One setting of the monitor (a row of the table that MonitorSettings declares): a node
    parameter, and an option of `fidel replay` when ``option`` names one.

    Its type is the type of ``default``. ``unset`` is a value outside the range or the
    choices that the setting also takes, and what it stands for (patch_fraction -1: the
    calibrated fraction). ``runtime``: it may change while the node runs. ``hidden``: an
    option for tests, left out of --help. ``required``: the node and replay need a value.
    """

    name: str
    default: bool | int | float | str
    description: str
    range: Range | None = None
    choices: tuple[str, ...] = ()
    unset: tuple[float | str, str] | None = None
    runtime: bool = False
    option: str = ''
    metavar: str | None = None
    hidden: bool = False
    required: bool = False

    @property
    def field(self) -> str:
        """The setting's field in MonitorSettings (and the CLI option's dest)."""
        return self.name.replace('.', '_')

    @property
    def kind(self) -> type:
        return type(self.default)

    def constraints(self) -> str:
        """The range or the choices as text ('' when there are none)."""
        if self.range is not None:
            text = f'in {self.range.text()}'
        elif self.choices:
            text = 'one of ' + ', '.join(self.choices)
        else:
            return ''
        if self.unset is not None:
            text += f' or {_shown(self.unset[0])} ({self.unset[1]})'
        return text

    def check(self, value: Any) -> Any:
        """``value`` as the setting's type, or SettingError naming the range or choices."""
        if self.kind in (int, float):
            value = self._number(value)
        elif self.kind is bool and not isinstance(value, bool):
            raise SettingError(f'{self.name} must be true or false, got {value!r}')
        if self.unset is not None and value == self.unset[0]:
            return value
        hint = '' if self.unset is None else \
            f'; use {_shown(self.unset[0])} for {self.unset[1]}'
        if self.choices and value not in self.choices:
            raise SettingError(f'{self.name} must be {self.constraints()}, got {value!r}')
        if self.range is not None and not self.range.contains(value):
            raise SettingError(f'{self.name} must be in {self.range.text()}, got '
                               f'{value!r}{hint}')
        return value

    def _number(self, value: Any) -> int | float:
        what = 'an integer' if self.kind is int else 'a number'
        where = '' if self.range is None else f' in {self.range.text()}'
        if isinstance(value, bool):
            raise SettingError(f'{self.name} must be {what}{where}, got {value!r}')
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise SettingError(f'{self.name} must be {what}{where}, got {value!r}') from None
        if self.kind is int:
            if not math.isfinite(number) or number != int(number):
                raise SettingError(f'{self.name} must be {what}{where}, got {value!r}')
            return int(number)
        return number


def _setting(default: bool | int | float | str, description: str, **row: Any) -> Any:
    """A MonitorSettings field: its default, and the rest of its row (Setting's fields)."""
    return field(default=default, metadata={_ROW: dict(row, description=description)})


def _required(description: str, **row: Any) -> Any:
    """A MonitorSettings field without a default (its node parameter defaults to '')."""
    return field(metadata={_ROW: dict(row, description=description, required=True)})


@dataclass(frozen=True, kw_only=True)
class MonitorSettings:
    """The monitor's settings, typed: one field per setting, each declared here once with
    its default and its row of the table (see Setting); ``memory`` has to be given."""

    memory: str = _required('Memory file built by `fidel build-memory` (required).',
                            option='--memory')
    threshold_rule: str = _setting(
        DEFAULT_RULE,
        'Decision rule behind the anomaly flag: cp_fused (CP on visual and joint deviation), '
        'cp_space (CP time+space), cp_time, gaussian, global_quantile.',
        choices=THRESHOLD_RULES, option='--threshold-rule')
    compare_rules: bool = _setting(
        False,
        'Also decide the other threshold rules on every frame and set their raw flags '
        '(anomaly_<rule> on ~/score, their scores.csv columns), to compare them; false: only '
        'the active rule is decided, the other flags are false on ~/score and empty in '
        'scores.csv.', option='--compare-rules')
    patch_fraction: float = _setting(
        -1.0,
        'CP-space: fraction of watched patches above their bound that makes a frame '
        'anomalous.', range=Range(0.0, 1.0, high_inclusive=False),
        unset=(-1.0, 'the calibrated fraction'), runtime=True, option='--patch-fraction',
        metavar='FRACTION')
    mask: str = _setting(
        '',
        'Optional mask image (PNG, camera size, white = watched); it must be the one the '
        'memory was calibrated with (fidel build-memory --mask).')
    search: str = _setting(
        '', 'Temporal alignment search.', choices=SEARCHES,
        unset=('', 'the search the memory was calibrated with; another is refused'),
        option='--search')
    # auto: the same settings serve a robot with a GPU and one without
    device: str = _setting(DEFAULT_DEVICE, f'Torch device: {DEVICE_HELP}.', option='--device')
    # `fidel` has --threads instead, by default for the machine it runs on (default_threads)
    torch_threads: int = _setting(
        1,
        'CPU threads for torch. One thread is faster on small machines shared with DDS, the '
        'camera driver and the policy: see docs/benchmarks.md.', range=Range(1, None))
    encoder_weights: str = _setting(
        '', "Optional local weights of the memory's encoder (default: the packaged ones).",
        option='--encoder-weights', metavar='PATH')
    task_description: str = _setting(
        '', 'Task told to the VLM (default: the task stored in the memory).', runtime=True,
        option='--task', metavar='TEXT')
    debounce: int = _setting(
        1, 'Anomalous frames in a row before the anomaly flag is raised.',
        range=Range(1, None), runtime=True, option='--debounce', metavar='N')
    heatmap_enabled: bool = _setting(
        True, 'Publish the heatmap overlay on ~/heatmap and ~/heatmap/compressed.',
        runtime=True)
    heatmap_every_n: int = _setting(
        1, 'Publish the heatmap of every n-th scored frame.', range=Range(1, 1000),
        runtime=True)
    image_topics: str = _setting(
        '',
        'Several cameras: their image topics, comma-separated, one per camera of the memory, '
        'each TOPIC or NAME=TOPIC (NAME: the camera\'s name in the memory; by default the '
        'topic\'s, /wrist/image_raw -> wrist); a topic ending in /compressed is subscribed '
        'as sensor_msgs/CompressedImage, the others as image_transport says. Their frames '
        'are paired into frame sets within frame_slop_s. Empty: one camera, on image (remap '
        'it).')
    image_transport: str = _setting(
        'raw',
        'raw: sensor_msgs/Image on image (each of image_topics); compressed: '
        "sensor_msgs/CompressedImage on <image>/compressed (image_transport's naming).",
        choices=('raw', 'compressed'))
    qos_depth: int = _setting(1, 'History depth of each camera subscription.',
                              range=Range(1, 100))
    joint_topics: str = _setting(
        '',
        'Joint state topics, comma-separated, where the robot\'s drivers publish on several '
        '(an arm\'s and a gripper\'s); their states are merged joint by joint. Empty: one '
        'topic, joint_states (remap it).')
    joint_slop_s: float = _setting(
        0.05,
        'A frame is paired with the joint state nearest in stamp within this many seconds, '
        'by joint name; without one it is scored without joints (and counted).',
        range=Range(0.0, 10.0), option='--joint-slop-s', metavar='S')
    frame_slop_s: float = _setting(
        0.02,
        'With a memory of several cameras: a frame set is scored when every camera has a '
        'frame within this many seconds of the first camera\'s frame (the nearest in '
        'stamp); frames left out are counted. Keep it below the frame period, so that no '
        'frame is paired with another camera\'s frame of another moment.',
        range=Range(0.0, 1.0), option='--frame-slop-s', metavar='S')
    idle_reset_s: float = _setting(
        0.0,
        'Start a new episode (alignment only) after this many seconds without frames; it '
        'never clears a latched failure (0: never).', range=Range(0.0, 86400.0))
    input_timeout_s: float = _setting(
        0.0,
        'While active, no frame scored for this many seconds (none came, or each was bad '
        'or failed to score) latches a failure (the robot is stopped until ~/reset); 0: off.',
        range=Range(0.0, 3600.0))
    heartbeat_period_s: float = _setting(
        0.5,
        'Period of the heartbeat: ~/failure is re-published this often (steady clock); the '
        'stop bridge stops the robot when it stays silent.', range=Range(0.01, 10.0))
    failure_latch_file: str = _setting(
        'auto',
        'File that keeps a latched failure across a crash or kill of the monitor: written '
        'when the latch rises, removed by ~/reset and by a deliberate stop (Ctrl-C, SIGTERM), '
        'read at start-up, so a monitor respawned after a crash while latched says failure '
        'until ~/reset. auto: $ROS_HOME/fidel/domain_<ROS_DOMAIN_ID>/<node '
        "name>.failure_latch.json (ROS_HOME defaults to ~/.ros); '': off.")
    # the semantic filter (fidel_ros.semantic), built by fidel_ros.runtime.factory
    vlm_backend: str = _setting(
        'none',
        'Semantic filter: none (every anomaly is a failure), openai, transformers, or fixed '
        '(a canned answer, for tests).', choices=BACKENDS, option='--vlm')
    vlm_url: str = _setting(
        '',
        "Base URL of the openai backend's server, with or without /v1 (default "
        f'{DEFAULT_URL}).', option='--vlm-url', metavar='URL')
    vlm_model: str = _setting(
        '',
        "The model: the openai backend's served model name, the transformers backend's local "
        f'directory or cached hub id (default {DEFAULT_MODEL}).',
        option='--vlm-model', metavar='MODEL')
    vlm_timeout: float = _setting(
        10.0, 'Seconds one judgement may take, retries included.',
        range=Range(0.0, None, low_inclusive=False), option='--vlm-timeout',
        metavar='SECONDS')
    vlm_on_error: str = _setting(
        'failure', 'Verdict on error, timeout or unparseable answer.', choices=ON_ERROR,
        option='--vlm-on-error')
    vlm_max_new_tokens: int = _setting(
        128, 'Longest answer, in tokens.', range=Range(1, None), option='--vlm-max-tokens',
        metavar='N')
    vlm_device: str = _setting(
        'cpu', 'Device of the transformers backend: cpu, cuda, cuda:N or auto.',
        option='--vlm-device', metavar='DEVICE')
    # `fidel replay` reads the default variable
    vlm_api_key_env: str = _setting(
        'OPENAI_API_KEY', "Environment variable holding the openai backend's API key.")
    vlm_min_consecutive: int = _setting(
        1, 'Anomalous frames in a row before the VLM is asked.', range=Range(1, None),
        option='--vlm-min-consecutive', metavar='N')
    vlm_cooldown: float = _setting(
        5.0, 'Seconds after a VLM call before the next one.', range=Range(0.0, None),
        option='--vlm-cooldown', metavar='SECONDS')
    vlm_response_format: str = _setting(
        'auto',
        "Structured output asked of the openai backend; auto: the answer's JSON schema, "
        'dropped if the server refuses it.', choices=RESPONSE_FORMATS,
        option='--vlm-response-format')
    vlm_clip_frames: int = _setting(
        1,
        'Camera frames up to the current one sent as a clip (1: the current frame only); '
        'dropped if the server refuses several images.', range=Range(1, None),
        option='--vlm-clip-frames', metavar='N')
    vlm_fixed_verdict: str = _setting(
        'failure', "The fixed backend's answer.", choices=VERDICTS,
        option='--vlm-fixed-verdict', hidden=True)
    vlm_fixed_delay: float = _setting(
        0.0, 'Seconds the fixed backend takes to answer.', range=Range(0.0, None),
        option='--vlm-fixed-delay', hidden=True)


def _row(declared: Field, kind: Any) -> Setting:
    default = kind() if declared.default is MISSING else declared.default
    if type(default) is not kind:  # a float field declared with an int default, say
        raise TypeError(f'MonitorSettings.{declared.name} is {kind.__name__}, its default '
                        f'{default!r} is not')
    return Setting(parameter_name(declared.name), default, **declared.metadata[_ROW])


_KINDS = get_type_hints(MonitorSettings)
SETTINGS: tuple[Setting, ...] = tuple(_row(f, _KINDS[f.name]) for f in fields(MonitorSettings))
SETTING: dict[str, Setting] = {setting.name: setting for setting in SETTINGS}


def check_setting(name: str, value: Any) -> Any:
    """``value`` as the setting's type, or SettingError naming its range or choices."""
    return SETTING[name].check(value)


def read_settings(value: Callable[[str], Any]) -> MonitorSettings:
    """MonitorSettings from ``value`` (setting name -> value, e.g. a node's parameters)."""
    return MonitorSettings(**{setting.field: value(setting.name) for setting in SETTINGS})


def default_threads(cores: int | None = None) -> int:
    """torch threads by default: 1 on machines with <= 4 cores, else half the cores, <= 8.

    On small machines a second thread gains little and collapses when another process
    takes the other core (docs/benchmarks.md); on larger ones half the cores leaves room
    for the camera driver, the robot's controller and the VLM.
    """
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') \
            else (os.cpu_count() or 1)
    return 1 if cores <= 4 else min(8, cores // 2)


def set_threads(threads: int | None, flush_denormal: bool = True) -> int:
    """torch.set_num_threads(threads or default_threads()) and flush denormal floats to
    zero; returns the count used. Every command that encodes or scores (build-memory,
    replay, bench, demo, the monitor node) calls it before it builds an encoder: ONNX
    Runtime sessions take their thread count from torch's when they are created.

    Denormals (below 1e-38 in float32) take a slow path on x86 CPUs; the encoder's
    activations produce some, and flushing them measured up to 1.5x faster for torch's
    EfficientNet-Lite0 (docs/benchmarks.md). Nothing this project computes depends on them.
    """
    import torch  # lazily: `fidel --help` must not pay for torch

    count = default_threads() if threads is None else int(check_setting('torch_threads',
                                                                        threads))
    torch.set_num_threads(count)
    torch.set_flush_denormal(flush_denormal)
    return count
