"""Thin bag readers for evaluation: nav_msgs/Odometry and optional bias topics -> plain arrays.

The bag is opened with the project's :class:`fiducial_ins_ros.io.bag.BagReader` (rosbag2
directory or single ``.mcap``); the CDR bytes are decoded with the rosbags typestore, so that
evaluation needs neither rclpy nor a ROS install. Stamps are the messages' header stamps [s].
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BagError
from .metrics import BiasSeries, EvaluationError, PoseTrajectory

__all__ = ["ESTIMATE_TOPIC", "TRUTH_TOPIC", "BIAS_TOPICS", "bag_topics", "read_odometry",
           "read_biases"]

ESTIMATE_TOPIC = "/fiducial_ins/odom"
TRUTH_TOPIC = "/ground_truth/odom"
#: Optional bias topics (geometry_msgs/msg/Vector3Stamped, body axes, m/s^2 and rad/s):
#: (estimate accel, estimate gyro) and (truth accel, truth gyro). Read when present.
BIAS_TOPICS = {"estimate": ("/fiducial_ins/accel_bias", "/fiducial_ins/gyro_bias"),
               "truth": ("/ground_truth/accel_bias", "/ground_truth/gyro_bias")}

_ODOM = "nav_msgs/msg/Odometry"
_VEC = "geometry_msgs/msg/Vector3Stamped"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> type of the bag at ``path`` (BagError if it cannot be opened)."""
    from ..io.bag import BagReader

    return BagReader(path).topics()


def _messages(path: str | Path, topic: str, msgtype: str):
    from ..io.bag import BagReader

    reader = BagReader(path)
    topics = reader.topics()
    if topic not in topics:
        raise EvaluationError(f"bag {path} has no topic {topic} (it has {sorted(topics)})")
    if topics[topic] != msgtype:
        raise EvaluationError(f"topic {topic} in {path} is {topics[topic]}, expected {msgtype}")
    store = _typestore()
    try:
        for m in reader.messages([topic]):
            yield store.deserialize_cdr(m.data, m.msgtype)
    except BagError as e:
        raise EvaluationError(str(e)) from None


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def read_odometry(path: str | Path, topic: str = ESTIMATE_TOPIC) -> PoseTrajectory:
    """All nav_msgs/Odometry poses of ``topic``: t [s], r_G, quat_xyzw, pose covariance (6, 6)
    over [r_G, theta_G] (zero for ground truth). Samples with a repeated stamp keep the last."""
    t, r, q, c = [], [], [], []
    for msg in _messages(path, topic, _ODOM):
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        t.append(_stamp(msg))
        r.append((p.x, p.y, p.z))
        q.append((o.x, o.y, o.z, o.w))
        c.append(np.asarray(msg.pose.covariance, float).reshape(6, 6))
    if not t:
        raise EvaluationError(f"topic {topic} in {path} holds no messages")
    t_arr = np.asarray(t)
    order = np.argsort(t_arr, kind="stable")
    t_arr = t_arr[order]
    last = np.r_[np.diff(t_arr) > 0.0, True]          # keep the last of equal stamps
    idx = order[last]
    traj = PoseTrajectory(t_arr[last], np.asarray(r)[idx], np.asarray(q)[idx], np.asarray(c)[idx],
                          name=topic)
    traj.check()
    return traj


def read_biases(path: str | Path, which: str = "estimate") -> BiasSeries | None:
    """The bias series ``which`` ('estimate' or 'truth') from :data:`BIAS_TOPICS`, or None when
    the bag lacks those topics (nav_msgs/Odometry itself carries no biases)."""
    topics = bag_topics(path)
    acc_topic, gyr_topic = BIAS_TOPICS[which]
    if acc_topic not in topics or gyr_topic not in topics:
        return None
    series = []
    for topic in (acc_topic, gyr_topic):
        rows = [(_stamp(m), m.vector.x, m.vector.y, m.vector.z) for m in _messages(path, topic, _VEC)]
        series.append(np.asarray(rows, float).reshape(-1, 4))
    acc, gyr = series
    if len(acc) == 0 or len(gyr) == 0:
        return None
    t = acc[:, 0]
    gyr_on_t = np.column_stack([np.interp(t, gyr[:, 0], gyr[:, k]) for k in (1, 2, 3)])
    b = BiasSeries(t, acc[:, 1:], gyr_on_t)
    b.check()
    return b
