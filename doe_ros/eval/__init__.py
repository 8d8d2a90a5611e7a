"""Evaluation: metrics, dataset evaluation, rosbag replay, closed loop, reports."""
