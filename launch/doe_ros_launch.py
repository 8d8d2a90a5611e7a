"""Launch the doe_ros nodes (needs a full ROS 2 install with launch_ros; the PyPI wheels have none).

    ros2 launch doe_ros doe_ros_launch.py [params_file:=/path/to/doe_ros.yaml]

Starts `bringup`: perception, planner and predictor in one process, sharing one model.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """The bringup node with the package's parameter file (overridable by `params_file:=`)."""
    default_params = os.path.join(get_package_share_directory("doe_ros"), "config", "doe_ros.yaml")
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS 2 parameter file for the doe_ros nodes"),
        # No `name=`: it would rename every node of the process (all three) to one name.
        Node(package="doe_ros", executable="bringup", output="screen",
             parameters=[params_file]),
    ])
