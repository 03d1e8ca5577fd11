"""Recordings in: ROS 2 bags, LeRobot datasets, image conversion, labels and results."""
