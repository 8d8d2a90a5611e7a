"""doe_ros: a Doe-1 style driving world model (perception, planning, prediction) for ROS 2 Jazzy.

Layers (imports point downwards only): cli -> eval -> ros -> train -> data -> world -> model.
Only `doe_ros.ros` imports rclpy; everything else works without ROS installed.
"""

__version__ = "0.1.0"
