"""The monitor's settings checks: everything that can be checked without loading anything,
and the files the settings name."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from fidel_ros.core.choices import BACKENDS, SEARCHES, THRESHOLD_RULES
from fidel_ros.core.device import check_device_name, DeviceError
from fidel_ros.core.settings import RANGES, SettingError, check_setting
from fidel_ros.errors import RosError
from fidel_ros.semantic import chat_completions_url, check_policy

TRANSPORTS = ('raw', 'compressed')
RUNTIME_PARAMETERS = ('task_description', 'patch_fraction', 'debounce', 'heatmap.enabled',
                      'heatmap.every_n')


class MonitorSetupError(RosError, ValueError):
    """The monitor cannot start with these parameters; the message says what to change."""


def check_range(name: str, value: Any) -> None:
    """MonitorSetupError unless ``value`` is in the setting's range (patch_fraction: or -1)."""
    if name == 'patch_fraction' and value == -1.0:
        return
    try:
        check_setting(name, value)
    except SettingError as exc:
        extra = '; use -1 for the calibrated fraction' if name == 'patch_fraction' else ''
        raise MonitorSetupError(f'{exc}{extra}') from None


def check_settings(p: Callable[[str], Any]) -> None:
    """MonitorSetupError unless the parameters (``p``: name -> value) are usable."""
    if not str(p('memory')):
        raise MonitorSetupError(
            'parameter memory is required: give the memory file built by '
            '`fidel build-memory`, e.g. --ros-args -p memory:=/path/to/memory')
    for name, allowed in (('threshold_rule', THRESHOLD_RULES), ('search', ('', *SEARCHES)),
                          ('image_transport', TRANSPORTS), ('vlm.backend', BACKENDS)):
        if p(name) not in allowed:
            raise MonitorSetupError(
                f'parameter {name} is {p(name)!r}: use one of {", ".join(allowed)}')
    for name in RANGES:
        check_range(name, p(name))
    try:
        check_device_name(str(p('device')))
        check_policy(float(p('vlm.timeout')), str(p('vlm.on_error')))
        if p('vlm.backend') == 'openai' and p('vlm.url'):
            chat_completions_url(str(p('vlm.url')))
    except (DeviceError, ValueError) as exc:
        raise MonitorSetupError(str(exc)) from None


def check_files(p: Callable[[str], Any]) -> None:
    """FileNotFoundError for a file the parameters name that does not exist."""
    for name, hint in (('memory', 'build one with `fidel build-memory DEMOS... -o MEMORY` '
                                  'and pass its path'),
                       ('mask', 'give the PNG mask the memory was calibrated with'),
                       ('encoder_weights', 'give the encoder weights file, or leave it '
                                           'empty for the packaged ones')):
        path = str(p(name))
        if path and not Path(path).exists():
            raise FileNotFoundError(f'{name} file {path} does not exist; {hint}')


def compressed_topic(resolved_image: str) -> str:
    """image_transport's name for the compressed stream of ``resolved_image``."""
    return resolved_image.rstrip('/') + '/compressed'
