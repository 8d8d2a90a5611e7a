"""ROS 2 layer: DriveSession, nodes, bringup, bag play/record/echo/info, message conversion (rclpy)."""
