"""Frame-to-score latency and sustained throughput of the live monitor.

    python -m fidel_ros.ros.live_bench --memory MEMORY --bag BAG [--rate R]

Starts `monitor` as a real process, plays BAG into it with `play` at R times its recorded
rate, and reports the `latency_s` field of ~/score (frame arrival to publication, p50/p95),
scored frames per second, and the node's own received / scored / dropped counters from
/diagnostics. With a memory of several cameras the monitor subscribes the topics the memory
was built from (``--image-topics`` to give others), BAG holds every camera, the latency is
frame set to score (from the frame that completed the frame set), the counts are of frame
sets, and each camera's received / paired / unpaired / missing counts are reported too.
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np
import rclpy
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from fidel_msgs.msg import AnomalyScore
from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC
from fidel_ros.ros.live_demo import _executable


def memory_topics(memory: Path) -> str:
    """``image_topics`` for a memory of several cameras (NAME=TOPIC, the topics it was built
    from), '' for a memory of one camera."""
    from fidel_ros.core.memory.file import load_memory
    cameras = load_memory(str(memory)).cameras
    if len(cameras) < 2:
        return ''
    return ','.join(f'{c.name}={c.metadata.get("image_topic") or DEFAULT_IMAGE_TOPIC}'
                    for c in cameras)


def run(memory: Path, bag: Path, rate: float, log_dir: Path, image_topics: str = '') -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    log_dir.mkdir(parents=True, exist_ok=True)
    cameras = ['-p', f'image_topics:={image_topics}'] if image_topics else \
        ['-r', f'image:={DEFAULT_IMAGE_TOPIC}']
    monitor = subprocess.Popen(
        _executable('monitor') + ['--ros-args', '-p', f'memory:={memory}', *cameras,
                                  '-p', 'heatmap.enabled:=false',
                                  '-p', "failure_latch_file:=''"],
        env=env, stdout=(log_dir / 'monitor.log').open('w'), stderr=subprocess.STDOUT)
    rclpy.init()
    node = Node('fidel_live_bench')
    latencies, arrivals = [], []
    counters: dict[str, str] = {}
    per_camera: dict[str, dict[str, str]] = {}

    def on_score(msg: AnomalyScore) -> None:
        latencies.append(msg.latency_s)
        arrivals.append(time.monotonic())

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.hardware_id != str(memory):
                continue
            values = {kv.key: kv.value for kv in status.values}
            if status.name.endswith(': monitor'):
                counters.update(values)
            elif ': camera ' in status.name:
                per_camera[status.name.rsplit(': camera ', 1)[1]] = values

    node.create_subscription(AnomalyScore, '/fidel/score', on_score, 1000)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    try:
        deadline = time.monotonic() + 300
        while node.count_publishers('/fidel/score') == 0 or not counters:
            if monitor.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f'the monitor did not start; see {log_dir / "monitor.log"}')
            rclpy.spin_once(node, timeout_sec=0.1)
        player = subprocess.Popen(_executable('play') + [str(bag), '--rate', str(rate),
                                                         '--wait-for-subscribers', '1'],
                                  env=env, stdout=subprocess.DEVNULL,
                                  stderr=(log_dir / 'play.log').open('w'))
        while player.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
        settle = time.monotonic() + 3.0
        while time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        monitor.terminate()
        monitor.wait(timeout=10)
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else float('nan')
    return {
        'scores': len(latencies),
        'latency_p50_ms': float(np.percentile(latencies, 50) * 1e3),
        'latency_p95_ms': float(np.percentile(latencies, 95) * 1e3),
        'scored_per_s': (len(arrivals) - 1) / span if span > 0 else float('nan'),
        'received': int(counters.get('received', 0)), 'scored': int(counters.get('scored', 0)),
        'dropped': int(counters.get('dropped', 0)), 'skipped': int(counters.get('skipped', 0)),
        'lost_before_node': int(counters.get('lost_before_node', 0)),
        **({'cameras': {name: {key: int(values.get(key, 0)) for key in (
            'received', 'paired', 'unpaired', 'missing', 'skipped', 'lost_before_node')}
            for name, values in sorted(per_camera.items())}} if per_camera else {}),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='live_bench', description=__doc__.splitlines()[0])
    parser.add_argument('--memory', type=Path, required=True, help='memory file')
    parser.add_argument('--bag', type=Path, required=True, help='bag to play into the node')
    parser.add_argument('--rate', type=float, default=1.0, help='play rate (default 1)')
    parser.add_argument('--image-topics', default=None, metavar='TOPICS',
                        help="the monitor's image_topics (default: a memory of several "
                             "cameras, the topics it was built from; one camera, image "
                             f'remapped to {DEFAULT_IMAGE_TOPIC})')
    parser.add_argument('--json', type=Path, default=None, help='also write JSON here')
    args = parser.parse_args(argv)
    memory = args.memory.resolve()
    topics = memory_topics(memory) if args.image_topics is None else args.image_topics
    result = run(memory, args.bag, args.rate,
                 Path(tempfile.mkdtemp(prefix='fidel_live_bench_')), topics)
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
