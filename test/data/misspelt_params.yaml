# A params file for both fidel nodes with one name misspelt (test_ros_monitor.py): the
# stop bridge's parameter is let through, vlm.timout is refused.
/**:
  ros__parameters:
    heartbeat_timeout_s: 2.0
    vlm:
      timout: 3.0
