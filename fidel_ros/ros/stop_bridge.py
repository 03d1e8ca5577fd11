"""Node ``fidel_stop_bridge``: turns a confirmed failure into a call of the robot's stop service.

It subscribes the relative ``fidel/failure`` (std_msgs/Bool, reliable, transient local: the
monitor's latched e-stop signal and heartbeat), so that beside a monitor in the same
namespace it connects with no remapping. It calls the configured stop service once per
stop event. Stop events:

- a rising edge of ``fidel/failure`` (a confirmed failure, a monitor that cannot score or
  whose camera went silent); a reset (false) before the call is sent cancels it;
- the monitor going silent: no message for ``heartbeat_timeout_s`` after one was received
  (the monitor re-publishes the topic every ``heartbeat_period_s``).

At most one call is in flight. A service that is not available is called as soon as it
appears (checked every tick; the backoff only paces the log and ``max_attempts``). A call
that fails (a transport error, ``success: false``) is retried with exponential backoff. A
call without an answer after ``call_timeout_s`` is reported (once) and awaited, not sent
again: a ROS service request cannot be recalled, so a second one would reach the robot as
well when it unblocks. It is sent again only when the service goes away with it unanswered
(the request went with it).

No monitor at all within ``startup_timeout_s`` is an error on the log and /diagnostics.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool
from std_srvs.srv import Empty, SetBool, Trigger

from fidel_ros.errors import FidelError, RosError
from fidel_ros.ros.common import run_node
from fidel_ros.ros.parameters import declare_parameters, STOP_BRIDGE_PARAMETERS

SERVICE_TYPES = ('trigger', 'empty', 'setbool')
FAILURE_TOPIC = 'fidel/failure'


class StopBridgeError(RosError, ValueError):
    """A stop-bridge setting is invalid."""


def _service_class(kind: str) -> Any:
    classes = {'trigger': Trigger, 'empty': Empty, 'setbool': SetBool}
    if kind not in classes:
        raise StopBridgeError(
            f'stop_service_type {kind!r} is not supported: use one of {", ".join(SERVICE_TYPES)}')
    return classes[kind]


def backoff_delay(attempt: int, initial: float, factor: float, maximum: float) -> float:
    """Delay before retry number ``attempt`` (1-based): initial * factor**(attempt-1), capped."""
    return min(maximum, initial * factor ** max(0, attempt - 1))


class StopBridge(Node):
    """Calls the stop service once per stop event (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__('fidel_stop_bridge')

        declare_parameters(self, STOP_BRIDGE_PARAMETERS, refuse_unknown=True)

        param = self.get_parameter
        self.service_name = str(param('stop_service').value)
        self.service_type = str(param('stop_service_type').value).lower()
        self._srv_class = _service_class(self.service_type)
        self._setbool_value = bool(param('setbool_value').value)
        self._retry_initial = float(param('retry_initial_s').value)
        self._retry_max = float(param('retry_max_s').value)
        self._retry_factor = float(param('retry_factor').value)
        self._call_timeout = float(param('call_timeout_s').value)
        self._max_attempts = int(param('max_attempts').value)
        self._heartbeat_timeout = float(param('heartbeat_timeout_s').value)
        self._startup_timeout = float(param('startup_timeout_s').value)

        self._client = self.create_client(self._srv_class, self.service_name)
        self._raised = False          # the last fidel/failure value
        self._silent = False          # the monitor stopped publishing
        self._active = False          # a stop event is not confirmed yet
        self._cause = ''
        self._attempt = 0
        self._next_attempt_at = 0.0
        self._waiting_for_service = False   # call as soon as the service appears
        # The call in flight (sent, unanswered), also after a reset (it cannot be recalled):
        # a new stop event awaits it rather than sending a second request behind it.
        self._future: Any = None
        self._call_started = 0.0
        self._timeout_reported = False
        self._started_at = time.monotonic()
        self._last_message_at: float | None = None
        self._startup_error = False
        self._last_problem = ''
        self.calls_confirmed = 0

        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.failure_topic = self.resolve_topic_name(FAILURE_TOPIC)
        self._subscription = self.create_subscription(Bool, FAILURE_TOPIC, self._on_failure, qos)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.05, self._tick, clock=steady)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.get_logger().info(
            f'watching {self.failure_topic} (heartbeat timeout {self._heartbeat_timeout:g} s); '
            f'on failure calls {self.service_name} ({self.service_type})')

    def _on_failure(self, msg: Any) -> None:
        self._last_message_at = time.monotonic()
        if self._silent:
            self._silent = False
            self.get_logger().info(f'monitor heard again on {self.failure_topic}')
        if self._startup_error:
            self._startup_error = False
            self.get_logger().info(f'monitor found on {self.failure_topic}')
        if msg.data and not self._raised:
            self._raised = True
            self._begin_stop('failure raised')
            self._tick()
        elif not msg.data and self._raised:
            self._raised = False
            if self._active and self._cause == 'failure raised':
                self._active = False
                if self._future is None:
                    self.get_logger().warn(
                        'failure reset before the stop was confirmed: cancelling the stop call')
                else:
                    self.get_logger().warn(
                        'failure reset before the stop was confirmed: the call already sent '
                        f'to {self.service_name} cannot be recalled; its answer is only logged')
            else:
                self.get_logger().info('failure reset')

    def _begin_stop(self, cause: str) -> None:
        if self._active:
            return  # a stop call is already under way
        self._active = True
        self._cause = cause
        self._attempt = 0
        self._next_attempt_at = 0.0
        self._waiting_for_service = False
        if self._future is not None:
            self._attempt = 1  # the call sent before a reset counts as this event's first
            self.get_logger().warn(
                f'{cause}: stopping the robot (awaiting the call already sent to '
                f'{self.service_name})')
        else:
            self.get_logger().warn(f'{cause}: stopping the robot')

    def _watch_monitor(self, now: float) -> None:
        if self._last_message_at is None:
            if not self._startup_error and now - self._started_at > self._startup_timeout:
                self._startup_error = True
                publishers = self.count_publishers(self.failure_topic)
                self._last_problem = (
                    f'no monitor on {self.failure_topic} after {self._startup_timeout:g} s '
                    f'({publishers} publishers): check that the monitor runs in this '
                    'namespace (or remap fidel/failure)')
                self.get_logger().error(self._last_problem)
            return
        silent_for = now - self._last_message_at
        if self._heartbeat_timeout > 0 and not self._silent \
                and silent_for > self._heartbeat_timeout:
            self._silent = True
            self._last_problem = (f'monitor silent on {self.failure_topic} for '
                                  f'{silent_for:.1f} s')
            self.get_logger().error(self._last_problem)
            self._begin_stop('monitor silent (heartbeat timeout)')

    def _request(self) -> Any:
        request = self._srv_class.Request()
        if self.service_type == 'setbool':
            request.data = self._setbool_value
        return request

    def _drop_call(self) -> None:
        """Forget the call in flight (its service went away); its future's callbacks see it
        is no longer the current call, so nothing runs re-entrantly."""
        future, self._future = self._future, None
        if future is not None:
            self._client.remove_pending_request(future)
            future.cancel()

    def _schedule_retry(self, reason: str) -> None:
        if self._max_attempts and self._attempt >= self._max_attempts:
            self._last_problem = (f'{reason}; gave up after {self._attempt} attempts: THE '
                                  f'ROBOT WAS NOT STOPPED by {self.service_name}')
            self.get_logger().error(self._last_problem)
            self._active = False
            self._waiting_for_service = False
            return
        delay = backoff_delay(self._attempt, self._retry_initial, self._retry_factor,
                              self._retry_max)
        self._next_attempt_at = time.monotonic() + delay
        if self._waiting_for_service:
            self.get_logger().warn(f'{reason} (attempt {self._attempt}); calling it as soon '
                                   f'as it appears (next report in {delay:.2f} s)')
        else:
            self.get_logger().warn(f'{reason} (attempt {self._attempt}); '
                                   f'retrying in {delay:.2f} s')

    def _tick(self) -> None:
        now = time.monotonic()
        self._watch_monitor(now)
        if self._future is not None:
            self._watch_call(now)
            return
        if not self._active:
            return
        if self._waiting_for_service and self._client.service_is_ready():
            self._send(now)  # the service appeared: the same attempt goes on at once
            return
        if now < self._next_attempt_at:
            return
        self._attempt += 1
        if not self._client.service_is_ready():
            self._waiting_for_service = True
            self._schedule_retry(f'stop service {self.service_name} is not available')
            return
        self._send(now)

    def _send(self, now: float) -> None:
        self._waiting_for_service = False
        self.get_logger().info(
            f'calling {self.service_name} ({self.service_type}), attempt {self._attempt}')
        self._call_started = now
        self._timeout_reported = False
        self._future = future = self._client.call_async(self._request())
        future.add_done_callback(self._on_call_done)

    def _on_call_done(self, future: Any) -> None:
        # Runs on the executor when the answer comes (or synchronously from cancel(), by
        # which time the future is no longer the current call): never re-enters _tick.
        if future is self._future and future.done():
            self._handle_result()

    def _watch_call(self, now: float) -> None:
        future = self._future
        if future.done():
            self._handle_result()
            return
        waited = now - self._call_started
        if not self._client.service_is_ready():
            # The server went away with the request: it will never be answered.
            self._drop_call()
            if self._active:
                self._waiting_for_service = True
                self._next_attempt_at = 0.0
                self._last_problem = (f'{self.service_name} went away {waited:.1f} s into '
                                      'the stop call without answering it')
                self.get_logger().warn(
                    f'{self._last_problem}: calling it again as soon as it is back')
            return
        if not self._timeout_reported and waited > self._call_timeout:
            self._timeout_reported = True
            self._last_problem = (
                f'no response from {self.service_name} within {self._call_timeout:.1f} s '
                f'(attempt {self._attempt}): still awaiting that call; it is not sent again '
                'while the service is up (a second request would reach the robot as well)')
            self.get_logger().error(self._last_problem)

    def _handle_result(self) -> None:
        future, self._future = self._future, None
        try:
            response = future.result()
        except Exception as exc:  # noqa: BLE001 - any transport error means retry
            response, error = None, f'call of {self.service_name} failed: {exc}'
        else:
            error = '' if response is not None else f'call of {self.service_name} was cancelled'
        success = response is not None and bool(getattr(response, 'success', True))
        message = str(getattr(response, 'message', '')) if response is not None else ''
        if not success and not error:
            error = f'{self.service_name} refused to stop: {message!r}'
        late = (f' after {time.monotonic() - self._call_started:.1f} s'
                if self._timeout_reported else '')
        if not self._active:
            # the answer to a call sent before the failure was reset
            outcome = 'stopped the robot' if success else error
            self.get_logger().info(f'the call sent before the reset answered{late}: {outcome}')
            return
        if error:
            self._schedule_retry(error)
            return
        self._active = False
        self.calls_confirmed += 1
        detail = f': {message}' if message else ''
        self.get_logger().info(f'robot stop confirmed by {self.service_name}{late}{detail}')

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        age = 'never' if self._last_message_at is None else f'{now - self._last_message_at:.2f}'
        if self._startup_error or self._silent:
            level, message = DiagnosticStatus.ERROR, self._last_problem
        elif self._active and self._timeout_reported and self._future is not None:
            level, message = DiagnosticStatus.ERROR, (
                f'stop call to {self.service_name} unanswered for '
                f'{now - self._call_started:.1f} s ({self._cause})')
        elif self._active:
            level, message = DiagnosticStatus.WARN, f'stopping the robot ({self._cause})'
        else:
            level, message = DiagnosticStatus.OK, f'watching {self.failure_topic}'
        values = {'failure_topic': self.failure_topic, 'failure': self._raised,
                  'monitor_silent': self._silent, 'seconds_since_message': age,
                  'publishers': self.count_publishers(self.failure_topic),
                  'stop_pending': self._active, 'stop_cause': self._cause,
                  'call_in_flight_s': ('no' if self._future is None
                                       else f'{now - self._call_started:.2f}'),
                  'stops_confirmed': self.calls_confirmed, 'attempts': self._attempt,
                  'last_problem': self._last_problem}
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: stop bridge',
                                  hardware_id=self.service_name, level=level, message=message,
                                  values=[KeyValue(key=k, value=str(v))
                                          for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def build_parser() -> argparse.ArgumentParser:
    """Command-line parser (only --help; settings are ROS parameters)."""
    return argparse.ArgumentParser(
        prog='stop_bridge',
        description='fidel_stop_bridge: on a rising edge of fidel/failure (std_msgs/Bool, '
                    'relative: beside a monitor in the same namespace), or when the monitor '
                    'goes silent for heartbeat_timeout_s, call the robot\'s stop service '
                    'once (one call in flight; a call unanswered after call_timeout_s is '
                    'awaited, not repeated), retrying with backoff after a refusal and at once '
                    'when an unavailable service appears. Parameters: stop_service (default '
                    '/robot/stop), stop_service_type (trigger|empty|setbool), setbool_value, '
                    'retry_initial_s, retry_max_s, retry_factor, call_timeout_s, max_attempts, '
                    'heartbeat_timeout_s, startup_timeout_s. Example: stop_bridge --ros-args '
                    '-r __ns:=/robot1 -p stop_service:=/arm/stop -p stop_service_type:=empty')


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stop_bridge`` executable."""
    return run_node('stop_bridge', build_parser(), StopBridge,
                    (FidelError, ParameterException, NameValidationException), argv)


if __name__ == '__main__':
    sys.exit(main())
