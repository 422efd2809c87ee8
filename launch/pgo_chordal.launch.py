"""Launch ``pgo_node`` (node ``pgo_chordal``) with the package's parameter file.

    ros2 launch pgo_chordal pgo_chordal.launch.py odom_topic:=/frontend/odom \\
        loop_closure_topic:=/frontend/loop_closure use_sim_time:=true

Arguments: ``params_file`` (default: the installed ``config/pgo.yaml``), ``odom_topic``,
``loop_closure_topic`` (remappings of the node's ``odom`` and ``loop_closure`` inputs), ``use_sim_time``,
``log_level``. Every parameter is in docs/ros_interface.md.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("pgo_chordal")
    arguments = [
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "pgo.yaml"),
                              description="node parameter file"),
        DeclareLaunchArgument("odom_topic", default_value="odom", description="the front-end's nav_msgs/Odometry"),
        DeclareLaunchArgument("loop_closure_topic", default_value="loop_closure",
                              description="the front-end's geometry_msgs/PoseWithCovarianceStamped loop closures"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock (bag replay)"),
        DeclareLaunchArgument("log_level", default_value="info", description="node log level"),
    ]
    node = Node(
        package="pgo_chordal",
        executable="pgo_node",
        name="pgo_chordal",
        output="screen",
        parameters=[LaunchConfiguration("params_file"), {"use_sim_time": LaunchConfiguration("use_sim_time")}],
        remappings=[("odom", LaunchConfiguration("odom_topic")),
                    ("loop_closure", LaunchConfiguration("loop_closure_topic"))],
        arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level")],
    )
    return LaunchDescription([*arguments, node])
