"""What the monitor's on_configure creates and its on_cleanup destroys, held by handle.

``create_entities`` makes the outputs (lifecycle publishers: they publish while the node is
active; a heatmap per camera, ``~/heatmap`` for one camera, ``~/<camera>/heatmap`` for
several), one subscription per camera (fidel_ros.ros.monitor_cameras), the joint-state
subscription, the ~/reset service and the joint-state check timer; ``destroy_entities``
destroys exactly those. ``~/failure`` and /diagnostics are not among them: they exist in
every state (fidel_ros.ros.monitor_node).
"""

from __future__ import annotations

import functools

from dataclasses import dataclass
from collections.abc import Sequence
from typing import Any, Callable

from fidel_msgs.msg import AnomalyScore, FailureEvent
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from fidel_ros.io.storage import live_input_notes
from fidel_ros.ros.monitor_settings import compressed_topic, DEFAULT_JOINTS, ImageInput
from fidel_ros.runtime.settings import MonitorSettings

# History depth of the joint state subscription: joint states are small and may come at
# hundreds of Hz, so none is overwritten while the executor is busy with a frame (the frame
# would then be scored without its state).
JOINT_QUEUE_DEPTH = 100
# Seconds after configure before a joint topic without a publisher is warned about
# (discovery of a publisher that exists takes well under a second on a LAN).
JOINT_GRACE_S = 2.0
_SENSOR = dict(reliability=qos_profile_sensor_data.reliability,
               durability=qos_profile_sensor_data.durability,
               history=qos_profile_sensor_data.history)


@dataclass(frozen=True)
class Heatmap:
    """One camera's heatmap publishers: the overlay raw and as JPEG."""

    raw: Any
    jpeg: Any


@dataclass(frozen=True)
class Outputs:
    """The publishers the scoring thread publishes on (``heatmaps`` by camera name)."""

    score: Any
    anomaly: Any
    heatmaps: dict[str, Heatmap]

    @property
    def publishers(self) -> list[Any]:
        return [self.score, self.anomaly,
                *(p for h in self.heatmaps.values() for p in (h.raw, h.jpeg))]


@dataclass(frozen=True)
class CameraSubscription:
    """One camera's subscription: the camera's name in the memory and the topic subscribed
    (resolved; the compressed stream's for a compressed camera)."""

    name: str
    topic: str
    subscription: Any


@dataclass(frozen=True)
class Callbacks:
    """The node's callbacks of the entities."""

    image: Callable[[str, Any, Any], None]   # (camera name, message, message info)
    message_lost: Callable[[str, Any], None]  # (camera name, QoS message-lost status)
    joints: Callable[[Any], None]
    reset: Callable[[Any, Any], Any]
    joint_check: Callable[[], None]


@dataclass(frozen=True)
class Entities:
    """Every handle on_configure creates (``cameras``: the camera subscriptions, in the
    memory's camera order)."""

    outputs: Outputs
    events: Any
    cameras: tuple[CameraSubscription, ...]
    joint_subs: tuple[Any, ...]   # one subscription per joint state topic
    reset: Any
    joint_check: Any

    @property
    def image_topic(self) -> str:
        """The camera topics subscribed, comma-separated."""
        return ', '.join(c.topic for c in self.cameras)

    def input_publishers(self) -> int:
        """The publishers the camera subscriptions are matched with (with several cameras,
        the fewest of any camera's)."""
        return min(c.subscription.get_publisher_count() for c in self.cameras)

    def publishers_of(self, camera: str) -> int:
        """The publishers one camera's subscription is matched with."""
        return next(c.subscription.get_publisher_count() for c in self.cameras
                    if c.name == camera)

    def joint_publishers(self) -> int:
        """The publishers the joint state subscriptions are matched with, all topics."""
        return sum(sub.get_publisher_count() for sub in self.joint_subs)

    def missing_joints_warning(self, joint_dim: int | None) -> str | None:
        """What to say when a memory built with joint states finds no publisher of them, on
        a joint state topic, after JOINT_GRACE_S (a missing remap); None when each has one
        or none is needed."""
        silent = [sub.topic_name for sub in self.joint_subs if sub.get_publisher_count() == 0]
        if joint_dim is None or not silent:
            return None
        if len(silent) < len(self.joint_subs):
            return (f'joint state topic {", ".join(silent)} has no publisher after '
                    f'{JOINT_GRACE_S:g} s: the joints only it gives are missing, and frames '
                    'are scored without joints; check joint_topics')
        return (f'the memory was built with joint states ({joint_dim} joints) but '
                f'{", ".join(silent)} has no publisher after {JOINT_GRACE_S:g} s: '
                'frames are scored on the image alone, which follows the robot less '
                'closely; remap joint_states to the robot\'s joint state topic (or give '
                'joint_topics)')

    def start_notes(self, settings: MonitorSettings, pipeline: Any) -> tuple[str, list[str]]:
        """The start-up log: what the monitor watches with what (info), and each camera's
        notes on its input against the memory's recording (warnings)."""
        several = len(self.cameras) > 1
        watched = (', '.join(f'{c.name} on {c.topic}' for c in self.cameras) if several
                   else f'{self.image_topic} ({settings.image_transport})')
        info = (f'monitoring {watched} with memory {settings.memory}, rule '
                f'{settings.threshold_rule}, search {pipeline.search}, VLM '
                f'{settings.vlm_backend}; band calibrated on {pipeline.band_source}'
                + (f'; frame sets within {settings.frame_slop_s:g} s' if several else ''))
        warnings = []
        for camera, subscribed in zip(pipeline.memory.cameras, self.cameras):
            transport = 'compressed' if subscribed.topic.endswith('/compressed') else 'raw'
            for note in live_input_notes(camera.metadata, subscribed.topic, transport,
                                         pipeline.encoder.config.get('domain')):
                warnings.append(f'camera {camera.name}: {note}' if several else note)
        return info, warnings


def create_entities(node: LifecycleNode, settings: MonitorSettings,
                    cameras: list[ImageInput], callbacks: Callbacks, clock: Any,
                    joint_topics: Sequence[str] = (DEFAULT_JOINTS,)) -> Entities:
    """The publishers, subscriptions, service and timer of a configured monitor
    (``cameras``: the memory's cameras, each its input, matched by match_cameras; ``clock``:
    the joint check timer's, the steady clock; ``joint_topics``: one subscription each, all
    feeding one pairing)."""
    reliable = QoSProfile(depth=max(settings.qos_depth, 10),
                          reliability=ReliabilityPolicy.RELIABLE)
    publisher = node.create_lifecycle_publisher
    several = len(cameras) > 1
    heatmaps = {}
    for camera in cameras:
        base = f'~/{camera.name}/heatmap' if several else '~/heatmap'
        heatmaps[camera.name] = Heatmap(
            raw=publisher(Image, base, QoSProfile(depth=2)),
            jpeg=publisher(CompressedImage, f'{base}/compressed', QoSProfile(depth=2)))
    outputs = Outputs(score=publisher(AnomalyScore, '~/score', reliable),
                      anomaly=publisher(Bool, '~/anomaly', reliable), heatmaps=heatmaps)
    subscriptions = []
    for camera in cameras:
        image = node.resolve_topic_name(camera.topic)
        image_type = CompressedImage if camera.compressed else Image
        topic = compressed_topic(image) if camera.compressed else image
        # Frames the middleware dropped before the callback saw them (its queue of
        # qos_depth was full) are reported by the message-lost event and counted too.
        subscriptions.append(CameraSubscription(camera.name, topic, node.create_subscription(
            image_type, topic, functools.partial(callbacks.image, camera.name),
            QoSProfile(depth=settings.qos_depth, **_SENSOR),
            event_callbacks=SubscriptionEventCallbacks(
                message_lost=functools.partial(callbacks.message_lost, camera.name)))))
    return Entities(
        outputs=outputs,
        events=publisher(FailureEvent, '~/events', reliable),
        cameras=tuple(subscriptions),
        joint_subs=tuple(node.create_subscription(JointState, topic, callbacks.joints,
                                                  QoSProfile(depth=JOINT_QUEUE_DEPTH,
                                                             **_SENSOR))
                         for topic in joint_topics),
        reset=node.create_service(Trigger, '~/reset', callbacks.reset),
        # a missing joint state publisher is said once discovery had time to find one
        joint_check=node.create_timer(JOINT_GRACE_S, callbacks.joint_check, clock=clock))


def destroy_entities(node: LifecycleNode, entities: Entities) -> None:
    """Destroy what create_entities created."""
    for publisher in (*entities.outputs.publishers, entities.events):
        node.destroy_lifecycle_publisher(publisher)
    for camera in entities.cameras:
        node.destroy_subscription(camera.subscription)
    for joint_sub in entities.joint_subs:
        node.destroy_subscription(joint_sub)
    node.destroy_service(entities.reset)
    node.destroy_timer(entities.joint_check)
