"""fidel_msgs messages construct and cross a real DDS link between two processes."""

import json
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.ros

SUBSCRIBER = textwrap.dedent('''
    import json, sys
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy
    from fidel_msgs.msg import AnomalyScore, FailureEvent

    rclpy.init()
    node = Node('fidel_msgs_listener')
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    got = {}

    def on_score(msg):
        got['score'] = dict(stamp=[msg.header.stamp.sec, msg.header.stamp.nanosec],
                            frame_id=msg.header.frame_id, score=msg.score,
                            threshold=msg.threshold, memory_step=msg.memory_step,
                            progress=msg.progress, rule=msg.rule,
                            patch_fraction=msg.patch_fraction, anomaly=msg.anomaly,
                            global_quantile=msg.anomaly_global_quantile,
                            latency_s=msg.latency_s)

    def on_event(msg):
        got['event'] = dict(verdict=msg.verdict, explanation=msg.explanation,
                            backend=msg.backend, memory_step=msg.memory_step,
                            current=[msg.current_image.format, list(msg.current_image.data)])

    node.create_subscription(AnomalyScore, 'score', on_score, qos)
    node.create_subscription(FailureEvent, 'events', on_event, qos)
    print('ready', flush=True)
    while rclpy.ok() and len(got) < 2:
        rclpy.spin_once(node, timeout_sec=0.1)
    print(json.dumps(got), flush=True)
''')

PUBLISHER = textwrap.dedent('''
    import time
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy
    from fidel_msgs.msg import AnomalyScore, FailureEvent

    rclpy.init()
    node = Node('fidel_msgs_talker')
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    score_pub = node.create_publisher(AnomalyScore, 'score', qos)
    event_pub = node.create_publisher(FailureEvent, 'events', qos)
    score = AnomalyScore()
    score.header.stamp.sec = 12
    score.header.stamp.nanosec = 345
    score.header.frame_id = 'camera'
    score.score, score.threshold, score.memory_step, score.rule = 1.5, 2.25, 42, 'cp_time'
    score.progress, score.patch_fraction, score.anomaly = 0.5, 0.125, True
    score.anomaly_global_quantile, score.latency_s = True, 0.0625
    event = FailureEvent()
    event.verdict = FailureEvent.VERDICT_FAILURE
    event.explanation = 'the block fell'
    event.backend = 'openai'
    event.memory_step = 42
    event.current_image.format = 'jpeg'
    event.current_image.data = bytes([255, 216, 1, 2])
    score_pub.publish(score)
    event_pub.publish(event)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.1)
''')


def test_messages_cross_dds_between_processes(ros_env):
    listener = subprocess.Popen([sys.executable, '-c', SUBSCRIBER], env=ros_env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert listener.stdout.readline().strip() == 'ready'
    talker = subprocess.Popen([sys.executable, '-c', PUBLISHER], env=ros_env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        out, err = listener.communicate(timeout=60)
    finally:
        talker.kill()
        talker.wait()
    assert listener.returncode == 0, err
    got = json.loads(out.strip().splitlines()[-1])
    assert got['score'] == dict(stamp=[12, 345], frame_id='camera', score=1.5, threshold=2.25,
                                memory_step=42, progress=0.5, rule='cp_time',
                                patch_fraction=0.125, anomaly=True, global_quantile=True,
                                latency_s=0.0625)
    assert got['event'] == dict(verdict=1, explanation='the block fell', backend='openai',
                                memory_step=42, current=['jpeg', [255, 216, 1, 2]])


def test_failure_event_constants():
    from fidel_msgs.msg import FailureEvent
    assert {FailureEvent.VERDICT_UNKNOWN, FailureEvent.VERDICT_FAILURE,
            FailureEvent.VERDICT_BENIGN} == {0, 1, 2}
