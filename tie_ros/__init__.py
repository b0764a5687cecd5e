"""tie_ros: a learned particle digital twin (TIE+) for ROS 2 Jazzy."""

__version__ = "0.1.0"
