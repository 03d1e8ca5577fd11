"""The monitor's settings checks: everything that can be checked without loading anything,
the files the settings name, and a change of the runtime parameters; and the camera topics
the settings name (``image_inputs``: one camera on ``image`` by default, remapped, or one
topic per camera of ``image_topics``, each ``TOPIC`` or ``NAME=TOPIC``, named from the
topic by fidel_ros.core.cameras, /wrist/image_raw -> wrist; a topic ending in
``/compressed`` subscribed as sensor_msgs/CompressedImage)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fidel_ros.core.cameras import camera_name, CameraNameError, check_camera_name
from fidel_ros.core.device import check_device_name, DeviceError
from fidel_ros.runtime.settings import MonitorSettings, SETTING, SETTINGS, SettingError
from fidel_ros.errors import RosError
from fidel_ros.semantic import chat_completions_url, check_policy

RUNTIME_PARAMETERS = tuple(setting.name for setting in SETTINGS if setting.runtime)


class MonitorSetupError(RosError, ValueError):
    """The monitor cannot start with these parameters; the message says what to change."""


def check_value(name: str, value: Any) -> Any:
    """``value`` as the setting's type, or MonitorSetupError naming its range or choices."""
    try:
        return SETTING[name].check(value)
    except SettingError as exc:
        raise MonitorSetupError(str(exc)) from None


def check_settings(settings: MonitorSettings) -> None:
    """MonitorSetupError unless the settings are usable."""
    if not settings.memory:
        raise MonitorSetupError(
            'parameter memory is required: give the memory file built by '
            '`fidel build-memory`, e.g. --ros-args -p memory:=/path/to/memory')
    for setting in SETTINGS:
        check_value(setting.name, getattr(settings, setting.field))
    image_inputs(settings)
    try:
        check_device_name(settings.device)
        check_policy(settings.vlm_timeout, settings.vlm_on_error)
        if settings.vlm_backend == 'openai' and settings.vlm_url:
            chat_completions_url(settings.vlm_url)
    except (DeviceError, ValueError) as exc:
        raise MonitorSetupError(str(exc)) from None


def changed_settings(settings: MonitorSettings, changes: dict[str, Any]) -> MonitorSettings:
    """``settings`` with ``changes`` (parameter name -> value) made: a new MonitorSettings,
    checked, or MonitorSetupError naming a parameter that cannot change at runtime or the
    value a parameter refuses."""
    fields = {}
    for name, value in changes.items():
        if name not in RUNTIME_PARAMETERS:
            raise MonitorSetupError(f'{name} cannot change at runtime; restart the node')
        fields[SETTING[name].field] = check_value(name, value)
    changed = replace(settings, **fields)
    check_settings(changed)
    return changed


def refused_before_configure(changes: dict[str, Any]) -> str:
    """Why parameter changes made before configure are refused ('' when they are not): each
    value the parameter table knows is checked as it is set (its type, range or choices), so
    `ros2 param set` says what is wrong at once and the refused value is not stored; the
    settings as a whole, and the files they name, are checked at configure."""
    for name, value in changes.items():
        if name in SETTING:
            try:
                check_value(name, value)
            except MonitorSetupError as exc:
                return str(exc)
    return ''


def check_files(settings: MonitorSettings) -> None:
    """FileNotFoundError for a file the settings name that does not exist."""
    for name, hint in (('memory', 'build one with `fidel build-memory DEMOS... -o MEMORY` '
                                  'and pass its path'),
                       ('mask', 'give the PNG mask the memory was calibrated with'),
                       ('encoder_weights', 'give the encoder weights file, or leave it '
                                           'empty for the packaged ones')):
        path = str(getattr(settings, name))
        if path and not Path(path).exists():
            raise FileNotFoundError(f'{name} file {path} does not exist; {hint}')


def compressed_topic(resolved_image: str) -> str:
    """image_transport's name for the compressed stream of ``resolved_image``."""
    return resolved_image.rstrip('/') + '/compressed'


# The default camera input (one camera, remapped), as a monitor of one camera subscribes it.
DEFAULT_IMAGE = 'image'
# The default joint state input (one topic, remapped).
DEFAULT_JOINTS = 'joint_states'
_COMPRESSED = '/compressed'


@dataclass(frozen=True)
class ImageInput:
    """One camera subscription: the camera's ``name`` ('' for the default, unnamed camera),
    its base ``topic`` as given (relative names resolve in the node's namespace) and whether
    it is subscribed ``compressed`` (sensor_msgs/CompressedImage on ``topic``/compressed)."""

    name: str
    topic: str
    compressed: bool


def image_inputs(settings: MonitorSettings) -> list[ImageInput]:
    """The camera subscriptions the settings ask for, in the order given;
    MonitorSetupError for a malformed list (a bad name, a camera or topic given twice)."""
    compressed = settings.image_transport == 'compressed'
    text = settings.image_topics.strip()
    if not text:
        return [ImageInput('', DEFAULT_IMAGE, compressed)]
    items = [item.strip() for item in text.split(',')]
    if any(not item for item in items):
        raise MonitorSetupError(
            f'image_topics {settings.image_topics!r} has an empty entry: give the topics '
            'comma-separated, e.g. fixed=/camera/image_raw,wrist=/wrist/image_raw')
    sources: dict[str, str] = {}
    for item in items:
        name, sep, topic = (part.strip() for part in item.partition('='))
        if not sep:
            name, topic = camera_name(item), item
        try:
            check_camera_name(name)
        except CameraNameError as exc:
            raise MonitorSetupError(f'image_topics: {exc}') from None
        if topic in sources.values():
            raise MonitorSetupError(f'image_topics: {topic} is given twice')
        if name in sources:
            raise MonitorSetupError(
                f"image_topics: two cameras are named {name!r} ({sources[name]} and {topic}); "
                f'name each as the memory does, e.g. image_topics:=fixed={sources[name]},'
                f'wrist={topic}')
        sources[name] = topic
    inputs: list[ImageInput] = []
    for name, topic in sources.items():
        base, own = topic.rstrip('/'), compressed
        if base.endswith(_COMPRESSED):
            base, own = base[:-len(_COMPRESSED)], True
        if not base:
            raise MonitorSetupError(f'image_topics: {topic!r} names no topic')
        # /a/ and /a, or /a and /a/compressed: one camera's stream under two names
        twin = next((i for i in inputs if i.topic == base), None)
        if twin is not None:
            raise MonitorSetupError(
                f'image_topics: {twin.name}={sources[twin.name]} and {name}={topic} are one '
                f'camera\'s stream ({base}); give each camera of the memory its own topic')
        inputs.append(ImageInput(name, base, own))
    return inputs


def joint_topics(settings: MonitorSettings) -> list[str]:
    """The joint state topics the settings ask for: ``joint_states`` (remapped) by default,
    else each of ``joint_topics``; MonitorSetupError for an empty entry, a topic given twice
    or a name that is no topic name."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_topic_name import validate_topic_name
    text = settings.joint_topics.strip()
    if not text:
        return [DEFAULT_JOINTS]
    topics = [item.strip() for item in text.split(',')]
    if any(not topic for topic in topics):
        raise MonitorSetupError(
            f'joint_topics {settings.joint_topics!r} has an empty entry: give the topics '
            'comma-separated, e.g. /joint_states,/gripper/joint_states')
    for topic in topics:
        if topics.count(topic) > 1:
            raise MonitorSetupError(f'joint_topics: {topic} is given twice')
        try:
            validate_topic_name(topic)
        except InvalidTopicNameException as exc:
            raise MonitorSetupError(f'joint_topics: {topic!r} is no topic name ({exc})') \
                from None
    return topics


def describe_inputs(inputs: Sequence[ImageInput]) -> str:
    """``name=topic`` of each input, for a message."""
    return ', '.join(f'{i.name}={i.topic}{_COMPRESSED if i.compressed else ""}'
                     if i.name else f'{i.topic} (image)' for i in inputs)
