"""fiducial_ins_ros: IMU + fiducial-marker EKF for ROS 2 (see README.md)."""

__version__ = "0.1.0"
