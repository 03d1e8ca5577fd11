"""The monitor's diagnostics: the values and the level it reports on /diagnostics, computed by
pure functions from what its frame accounting (fidel_ros.runtime.frames) and its decisions
(``Counters``) counted."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import math
from typing import Any, Mapping, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np

from fidel_ros.runtime.frames import FrameReport, Rates

# A WARN when more than this fraction of the frames received in the last period were
# dropped (the camera outruns the scorer).
MAX_DROPPED_FRACTION = 0.5


@dataclass
class Counters:
    """What the node decided and how fast (the frames themselves: FrameAccounting)."""

    anomalies: int = 0
    failures: int = 0
    resets: int = 0
    last_error: str = ''
    queue_age_s: float = math.nan
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))


def percentile(values: Sequence[float], q: float) -> float:
    """q-th percentile of ``values`` (NaN when empty)."""
    if not values:
        return float('nan')
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def _by_kind(counter: collections.Counter) -> str:
    return ', '.join(f'{k}: {v}' for k, v in sorted(counter.items()))


def _stream_values(frames: FrameReport) -> dict[str, Any]:
    """What a camera's stamps say of its stream: its period, pauses, new periods and time
    bases, and the stamps that were zero, repeated or went back."""
    return {
        'camera_period_s': ('unknown' if frames.camera_period_ns is None else
                            f'{frames.camera_period_ns / 1e9:.4f}'),
        'camera_pauses': frames.camera_pauses, 'camera_new_periods': frames.camera_new_periods,
        'camera_new_time_bases': frames.camera_new_time_bases,
        'stamps_zero': frames.stamps_zero, 'stamps_repeated': frames.stamps_repeated,
        'stamps_backwards': frames.stamps_backwards,
    }


def diagnostic_values(frames: FrameReport, counters: Counters, *, state: str,
                      input_topic: str, failure_latched: bool, stop_reason: str,
                      cannot_score: str, episode: int, vlm_backend: str, vlm_stats: Any,
                      input_publishers: int = 0, joint_publishers: int = 0,
                      latch_file: str = '', shared_joints: Sequence[str] = ()
                      ) -> dict[str, str]:
    """The values published on /diagnostics, as strings (``vlm_stats``: the VLM worker's
    WorkerStats, None without a worker; ``*_publishers``: the publishers the image and joint
    subscriptions are matched with; ``latch_file``: the file keeping the latch, '' none)."""
    c, counts, tally, rate = counters, frames.counts, frames.tally, frames.rate
    latencies = list(c.latencies)
    since = frames.seconds_since_frame
    values = {
        'state': state, 'input_topic': input_topic, 'input_publishers': input_publishers,
        'joint_publishers': joint_publishers,
        'joints_of_two_drivers': ','.join(shared_joints),
        'received': tally.received, 'scored': tally.scored, 'dropped': tally.dropped,
        'skipped': counts.skipped, 'lost_before_node': tally.lost,
        'lost_by_stamp': counts.lost_by_stamp,
        **_stream_values(frames),
        'without_joints': counts.without_joints,
        'without_joints_reasons': _by_kind(counts.without_joints_reasons),
        'last_joint_reason': counts.last_joint_reason,
        'input_hz': f'{rate.input_hz:.2f}', 'scored_hz': f'{rate.scored_hz:.2f}',
        'seconds_since_frame': 'never' if since is None else f'{since:.2f}',
        'skip_reasons': _by_kind(counts.skip_reasons),
        'anomalies': c.anomalies, 'failures': c.failures,
        'failure_latched': failure_latched, 'stop_reason': stop_reason,
        'latch_file': latch_file,
        'cannot_score': cannot_score, 'episode': episode,
        'resets': c.resets, 'queue_age_s': f'{c.queue_age_s:.4f}',
        'latency_p50_s': f'{percentile(latencies, 50):.4f}',
        'latency_p95_s': f'{percentile(latencies, 95):.4f}',
        'last_error': c.last_error, 'last_skip_reason': counts.last_skip,
        'vlm_backend': vlm_backend,
        'vlm_calls': vlm_stats.calls if vlm_stats else 0,
        'vlm_errors': vlm_stats.errors if vlm_stats else 0,
        'vlm_in_flight': vlm_stats.in_flight if vlm_stats else False,
        'vlm_latency_s': f'{vlm_stats.last_latency_s:.3f}' if vlm_stats else 'nan',
    }
    return {k: str(v) for k, v in values.items()}


def diagnostic_level(values: dict[str, str], rate: Rates) -> tuple[int, str]:
    """(level, message): ERROR when it cannot score; STALE/WARN when frames do not come,
    are dropped or are skipped (while they last: in the window ``rate`` covers); a latched
    task failure is a value, not a fault of the node."""
    if values['cannot_score']:
        return DiagnosticStatus.ERROR, f'cannot score: {values["cannot_score"]}'
    several = bool(values.get('cameras'))  # the counts are of frame sets, not of frames
    if values['seconds_since_frame'] == 'never':
        return DiagnosticStatus.WARN, (
            f'no frame set made yet from {values["input_topic"]}' if several else
            f'no frame received on {values["input_topic"]}: check the topic name, its '
            'type (image_transport) and QoS')
    if float(values['seconds_since_frame']) > 2.0:
        return DiagnosticStatus.STALE, (
            f'no {"frame set from" if several else "frame on"} {values["input_topic"]} '
            f'for {values["seconds_since_frame"]} s')
    dropped, received = rate.dropped, rate.sent
    if received and dropped / received > MAX_DROPPED_FRACTION:
        return DiagnosticStatus.WARN, (
            f'cannot keep up: scoring {values["scored_hz"]} Hz of {values["input_hz"]} Hz '
            f'received ({dropped} of {received} camera frames dropped or lost before the '
            'node in the last second)')
    if rate.skipped > 0:
        return DiagnosticStatus.WARN, (
            f'skipping frames: {rate.skipped} of {rate.received} received in the last '
            f'second not scored ({values["skip_reasons"]}); last: {values["last_skip_reason"]}')
    if rate.without_joints > 0:
        return DiagnosticStatus.WARN, (
            f'{rate.without_joints} of {rate.scored} frames scored in the last second without '
            f'a joint state (the memory was built with them): {values["last_joint_reason"]}')
    if values.get('joints_of_two_drivers'):
        return DiagnosticStatus.WARN, (
            f'joints {values["joints_of_two_drivers"]} are published by two drivers (messages '
            'naming other sets of joints): each frame takes them from whichever state is '
            "nearer in stamp; stop the one that is not the robot's (a joint_state_publisher "
            'left running?)')
    latched = ' (failure latched)' if values['failure_latched'] == 'True' else ''
    return DiagnosticStatus.OK, f'monitoring at {values["scored_hz"]} Hz{latched}'


def camera_values(camera: str, topic: str, publishers: int, report: Any) -> dict[str, str]:
    """One camera's values on /diagnostics, with several cameras (``report``: its
    fidel_ros.ros.monitor_cameras.CameraReport)."""
    frames, pairing = report.frames, report.pairing
    counts, tally, rate = frames.counts, frames.tally, frames.rate
    since = frames.seconds_since_frame
    values = {
        'camera': camera, 'input_topic': topic, 'input_publishers': publishers,
        'received': tally.received, 'paired': pairing.paired, 'unpaired': pairing.unpaired,
        'missing': pairing.missing, 'last_unpaired_reason': pairing.last_reason,
        'skipped': counts.skipped, 'skip_reasons': _by_kind(counts.skip_reasons),
        'last_skip_reason': counts.last_skip, 'lost_before_node': tally.lost,
        'lost_by_stamp': counts.lost_by_stamp,
        **_stream_values(frames),
        'input_hz': f'{rate.input_hz:.2f}',
        'seconds_since_frame': 'never' if since is None else f'{since:.2f}',
    }
    return {k: str(v) for k, v in values.items()}


def camera_level(values: dict[str, str], report: Any) -> tuple[int, str]:
    """(level, message) of one camera: WARN when it never sent a frame, STALE when it
    stopped (2 s), WARN while its frames are skipped or left out of frame sets (in the
    last period), OK otherwise."""
    topic = values['input_topic']
    if values['seconds_since_frame'] == 'never':
        return DiagnosticStatus.WARN, (
            f'no frame received on {topic}: check the topic name, its type (image_transport) '
            'and QoS')
    if float(values['seconds_since_frame']) > 2.0:
        return DiagnosticStatus.STALE, (
            f'no frame on {topic} for {values["seconds_since_frame"]} s')
    rate = report.frames.rate
    if rate.skipped > 0:
        return DiagnosticStatus.WARN, (
            f'skipping frames: {rate.skipped} of {rate.received} received in the last '
            f'second not scored ({values["skip_reasons"]}); last: {values["last_skip_reason"]}')
    if report.unpaired_now > 0 or report.missing_now > 0:
        return DiagnosticStatus.WARN, (
            f'frames not in frame sets in the last second: {report.unpaired_now} of its own, '
            f'{report.missing_now} of the first camera\'s without one of its; last: '
            f'{values["last_unpaired_reason"] or "none"}')
    return DiagnosticStatus.OK, f'{values["input_hz"]} Hz'


def camera_status(name: str, hardware_id: str, camera: str, topic: str, publishers: int,
                  report: Any) -> DiagnosticStatus:
    """One camera's DiagnosticStatus (named ``name``, e.g. '/fidel: camera wrist')."""
    values = camera_values(camera, topic, publishers, report)
    level, message = camera_level(values, report)
    return DiagnosticStatus(name=name, hardware_id=hardware_id, level=level, message=message,
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def camera_statuses(node: str, hardware_id: str, subscribed: Sequence[Any],
                    reports: Mapping[str, Any]) -> list[DiagnosticStatus]:
    """Each camera's status, ``<node>: camera <name>``: ``subscribed``, the node's camera
    subscriptions (name, topic, subscription) in the order of ``reports`` (camera ->
    CameraReport)."""
    return [camera_status(f'{node}: camera {camera}', hardware_id, camera, entry.topic,
                          entry.subscription.get_publisher_count(), report)
            for entry, (camera, report) in zip(subscribed, reports.items())]


def with_cameras(level: Any, message: str, cameras: Sequence[DiagnosticStatus]
                 ) -> tuple[Any, str]:
    """The monitor's (level, message) with its cameras' faults said: STALE when a camera is
    stale, else the worse of its own level and theirs (its own ERROR or STALE stays); each
    camera's fault appended to the message."""
    faults = [c for c in cameras if c.level != DiagnosticStatus.OK]
    if not faults:
        return level, message
    said = '; '.join(f'{c.name.rsplit(": ", 1)[-1]}: {c.message}' for c in faults)
    if level not in (DiagnosticStatus.ERROR, DiagnosticStatus.STALE):
        levels = [c.level for c in faults]
        level = DiagnosticStatus.STALE if DiagnosticStatus.STALE in levels \
            else max([level, *levels])
    return level, f'{message}; {said}'


def monitor_diagnostics(node: str, hardware_id: str, values: dict[str, str], rate: Rates,
                        entities: Any, cameras: Any, now_ns: int) -> DiagnosticArray:
    """The monitor's /diagnostics array (unstamped): its status ``<node>: monitor`` from
    ``values`` (diagnostic_values) and, with several cameras (``cameras``, the node's
    CameraFrames), each camera's status, whose faults its own says too."""
    statuses = []
    if cameras is not None:
        values['cameras'] = ', '.join(cameras.cameras)
    level, message = diagnostic_level(values, rate)
    if cameras is not None and entities is not None:
        statuses = camera_statuses(node, hardware_id, entities.cameras, cameras.report(now_ns))
        level, message = with_cameras(level, message, statuses)
    status = DiagnosticStatus(name=f'{node}: monitor', hardware_id=hardware_id, level=level,
                              message=message,
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    return DiagnosticArray(status=[status, *statuses])
