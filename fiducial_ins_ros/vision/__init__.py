"""Seeing the markers: camera model, marker map, detection and the measurement (7).

``camera`` and ``markers`` are numpy-only plain data (the simulator uses them too); ``detector``
and ``measurement`` use OpenCV. Nothing here imports rclpy.
"""
