"""Launch the FIDeL monitor and the stop bridge (on a ROS 2 machine with launch_ros).

    ros2 launch fidel_ros fidel.launch.py memory:=/path/to/memory \
        namespace:=robot1 image:=camera/image_raw stop_service:=/robot1/stop

Both nodes start in ``namespace``, so the bridge's relative ``fidel/failure`` meets the
monitor's ``~/failure`` with no remapping. Several cameras: one monitor, with
``image_topics`` in the params file (docs/deployment.md, "Several cameras").
``lifecycle:=true`` starts the managed monitor (configure and activate it with a lifecycle
manager or ``ros2 lifecycle set``). ``respawn:=true`` (the default) starts a node again
RESPAWN_DELAY_S after it exits: the bridge stops the robot when the monitor's heartbeat
stops, a monitor that crashed while latched says failure again from its latch file, and a
bridge started again meets the latched ``fidel/failure`` (a managed monitor comes back
unconfigured: its lifecycle manager configures it again).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC

# Seconds before a node that exited is started again (respawn:=true): long enough that a
# node failing at start-up does not spin and flood the log, short enough that the monitor
# is watching again soon after the bridge stopped the robot for its silence.
RESPAWN_DELAY_S = 2.0


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory('fidel_ros'), 'config')
    arg = LaunchConfiguration
    monitor_parameters = [arg('params_file'), {
        'memory': arg('memory'), 'use_sim_time': arg('use_sim_time'),
        'image_transport': arg('image_transport')}]
    remappings = [('image', arg('image')), ('joint_states', arg('joint_states'))]
    monitor = dict(package='fidel_ros', executable='monitor', name='fidel',
                   namespace=arg('namespace'), output='screen', parameters=monitor_parameters,
                   remappings=remappings, respawn=arg('respawn'),
                   respawn_delay=RESPAWN_DELAY_S)
    return LaunchDescription([
        DeclareLaunchArgument('memory', description='memory file from fidel build-memory'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of both nodes (e.g. robot1)'),
        DeclareLaunchArgument('image', default_value=DEFAULT_IMAGE_TOPIC,
                              description='camera topic (raw; with image_transport '
                                          'compressed, <image>/compressed is subscribed)'),
        DeclareLaunchArgument('joint_states', default_value=DEFAULT_JOINT_TOPIC),
        DeclareLaunchArgument('image_transport', default_value='raw',
                              description='raw or compressed'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (bag playback, simulation)'),
        DeclareLaunchArgument('lifecycle', default_value='false',
                              description='start the managed (lifecycle) monitor'),
        DeclareLaunchArgument('params_file',
                              default_value=os.path.join(config, 'monitor.yaml'),
                              description='monitor parameters (/**: keys)'),
        DeclareLaunchArgument('bridge_params_file',
                              default_value=os.path.join(config, 'stop_bridge.yaml'),
                              description='stop bridge parameters (/**: keys)'),
        DeclareLaunchArgument('respawn', default_value='true',
                              description='start a node again when it exits (crash, kill)'),
        DeclareLaunchArgument('stop_service', default_value='/robot/stop'),
        DeclareLaunchArgument('stop_service_type', default_value='trigger',
                              description='trigger, empty or setbool'),
        Node(condition=UnlessCondition(arg('lifecycle')), **monitor),
        LifecycleNode(condition=IfCondition(arg('lifecycle')), arguments=['--lifecycle'],
                      **monitor),
        Node(package='fidel_ros', executable='stop_bridge', name='fidel_stop_bridge',
             namespace=arg('namespace'), output='screen', respawn=arg('respawn'),
             respawn_delay=RESPAWN_DELAY_S,
             parameters=[arg('bridge_params_file'),
                         {'stop_service': arg('stop_service'),
                          'stop_service_type': arg('stop_service_type'),
                          'use_sim_time': arg('use_sim_time')}]),
    ])
