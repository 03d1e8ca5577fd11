# Parameters of the fidel_stop_bridge node (stop_bridge --ros-args --params-file this-file).
# `/**` applies the file under any namespace and node name.
/**:
  ros__parameters:
    # The robot's stop service, called once on each rising edge of fidel/failure (relative:
    # /<namespace>/fidel/failure) and when the monitor goes silent.
    stop_service: /robot/stop
    # trigger (std_srvs/Trigger), empty (std_srvs/Empty) or setbool (std_srvs/SetBool).
    stop_service_type: trigger
    # data sent when stop_service_type is setbool
    setbool_value: true
    # backoff after a refusal (success: false) or a failed call; an unavailable service is
    # called as soon as it appears (the backoff then paces the log and max_attempts)
    retry_initial_s: 0.5
    retry_max_s: 5.0
    retry_factor: 2.0
    # a call unanswered this long is an error (log, /diagnostics) and is awaited: it is sent
    # again only when the service goes away with it unanswered
    call_timeout_s: 5.0
    # 0: keep retrying until the stop is confirmed or the failure is reset
    max_attempts: 0
    # stop the robot when the monitor is silent on fidel/failure this long (it re-publishes
    # every heartbeat_period_s, 0.5 s by default); 0: off
    heartbeat_timeout_s: 2.0
    # no monitor within this many seconds of start-up: an error on the log and /diagnostics
    startup_timeout_s: 5.0
