"""The executables' spin: SIGINT while a callback publishes is a clean exit, an error is not.

rclpy's SIGINT handler shuts the context down at once, also under a callback that is
publishing at that instant (the monitor's diagnostics timer, a frame's score): publish then
raises "context is invalid". The executables exit 0 then; an error raised while the context
is valid still ends them with it.
"""

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Bool

from fidel_ros.ros.common import spin_until_shutdown
from ros_helpers import next_domain_id


def _executor_with_timer(callback_of):
    context = Context()
    rclpy.init(context=context, domain_id=next_domain_id())
    node = rclpy.create_node('spin_test', context=context)
    publisher = node.create_publisher(Bool, 'spin_test', 1)
    node.create_timer(0.01, callback_of(context, publisher))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    return context, node, executor


def test_a_shutdown_under_a_publishing_callback_ends_the_spin_quietly():
    published = []

    def callback_of(context, publisher):
        def callback():
            rclpy.shutdown(context=context)     # what SIGINT does, at this very instant
            publisher.publish(Bool(data=True))  # raises: the context is invalid
            published.append(True)
        return callback

    context, node, executor = _executor_with_timer(callback_of)
    try:
        spin_until_shutdown(executor)
        assert not context.ok() and not published
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_an_error_while_running_is_raised():
    def callback_of(context, publisher):
        def callback():
            raise ValueError('a bug in a callback')
        return callback

    context, node, executor = _executor_with_timer(callback_of)
    try:
        with pytest.raises(ValueError, match='a bug in a callback'):
            spin_until_shutdown(executor)
        assert context.ok()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
