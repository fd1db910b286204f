"""The ROS 2 layer: message conversions and the nodes. Callbacks convert a message into a plain
type (:mod:`fiducial_ins_ros.core.measurements`) and feed it to the shared pipeline; nothing else.
"""
