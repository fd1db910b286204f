"""Thin bag readers for evaluation: estimate, truth, biases and per-image updates -> arrays.

The bag is opened with the project's :class:`fiducial_ins_ros.io.bag.BagReader` (rosbag2
directory or single ``.mcap``); the CDR bytes are decoded with the rosbags typestore, so that
evaluation needs neither rclpy nor a ROS install. Stamps are the messages' header stamps [s].

Truth (:func:`read_truth`) may be any of :data:`TRUTH_TYPES` on any topic (a motion-capture
rigid body as geometry_msgs/PoseStamped, say), or /tf (tf2_msgs/TFMessage) with the child frame
named; :func:`apply_body_offset` then moves a tracked rigid body's pose to base_link.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import BagError
from .metrics import BiasSeries, EvaluationError, PoseTrajectory

__all__ = ["ESTIMATE_TOPIC", "TRUTH_TOPIC", "BIAS_TOPICS", "FRAME_UPDATES_TOPIC", "TRUTH_TYPES",
           "bag_topics", "read_odometry", "read_truth", "read_biases", "read_frame_updates",
           "apply_body_offset", "FrameUpdates"]

ESTIMATE_TOPIC = "/fiducial_ins/odom"
TRUTH_TOPIC = "/ground_truth/odom"
#: The bias topics (sensor_msgs/Imu as the node and ``fiducial_ins run`` write them: gyro bias in
#: angular_velocity, accelerometer bias in linear_acceleration, body axes, with their
#: covariances) of the estimate and, when a simulator writes it, of the truth.
BIAS_TOPICS = {"estimate": "/fiducial_ins/imu_bias", "truth": "/ground_truth/imu_bias"}
FRAME_UPDATES_TOPIC = "/fiducial_ins/frame_updates"
#: Message types :func:`read_truth` reads, and where the pose is in each.
TRUTH_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
               "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TransformStamped",
               "tf2_msgs/msg/TFMessage")

_ODOM = "nav_msgs/msg/Odometry"
_IMU = "sensor_msgs/msg/Imu"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> type of the bag at ``path`` (BagError if it cannot be opened)."""
    from ..io.bag import BagReader

    with BagReader(path) as reader:
        return reader.topics()


def _messages(path: str | Path, topic: str, msgtype: str | tuple[str, ...]):
    """The decoded messages of ``topic`` (of type ``msgtype``, or one of several)."""
    from ..io.bag import BagReader

    types = (msgtype,) if isinstance(msgtype, str) else msgtype
    with BagReader(path) as reader:
        topics = reader.topics()
        if topic not in topics:
            raise EvaluationError(f"bag {path} has no topic {topic} (it has {sorted(topics)})")
        if topics[topic] not in types:
            raise EvaluationError(f"topic {topic} in {path} is {topics[topic]}, expected "
                                  + " or ".join(types))
        store = _typestore()
        try:
            for m in reader.messages([topic]):
                yield store.deserialize_cdr(m.data, m.msgtype)
        except BagError as e:
            raise EvaluationError(str(e)) from None
        except (ValueError, IndexError, KeyError, AssertionError) as e:   # rosbags' decoder
            raise EvaluationError(f"a {topics[topic]} message on {topic} in {path} does not "
                                  f"decode: {e}") from None


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _trajectory(t: list, r: list, q: list, c: list | None, name: str) -> PoseTrajectory:
    """Sorted by stamp; samples with a repeated stamp keep the last."""
    if not t:
        raise EvaluationError(f"{name} holds no poses")
    t_arr = np.asarray(t, float)
    order = np.argsort(t_arr, kind="stable")
    t_arr = t_arr[order]
    last = np.r_[np.diff(t_arr) > 0.0, True]          # keep the last of equal stamps
    idx = order[last]
    q_arr = np.asarray(q, float)[idx]
    q_arr /= np.linalg.norm(q_arr, axis=1, keepdims=True)   # float32 writers: renormalise
    traj = PoseTrajectory(t_arr[last], np.asarray(r, float)[idx], q_arr,
                          None if c is None else np.asarray(c, float)[idx], name=name)
    traj.check()
    return traj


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
    return _trajectory(t, r, q, c, topic)


def read_truth(path: str | Path, topic: str = TRUTH_TOPIC, child_frame: str | None = None
               ) -> PoseTrajectory:
    """The truth poses on ``topic``, of any of :data:`TRUTH_TYPES` (no covariance). For
    tf2_msgs/TFMessage (/tf) ``child_frame`` names the transform to read (required); for a
    TransformStamped topic it filters, when given. A TransformStamped's translation and rotation
    are the pose of its child frame in its parent frame, as a PoseStamped's are."""
    from ..io.bag import BagReader

    with BagReader(path) as reader:
        msgtype = reader.topics().get(topic)
    if msgtype == "tf2_msgs/msg/TFMessage" and not child_frame:
        raise EvaluationError(f"topic {topic} in {path} is tf2_msgs/TFMessage: name the tracked "
                              "frame with --gt-child-frame")
    t, r, q = [], [], []
    seen: set[str] = set()

    def add(stamp_msg, p, o) -> None:
        t.append(_stamp(stamp_msg))
        r.append((p.x, p.y, p.z))
        q.append((o.x, o.y, o.z, o.w))

    for msg in _messages(path, topic, TRUTH_TYPES):
        if msgtype == "tf2_msgs/msg/TFMessage":
            transforms = msg.transforms
        elif msgtype == "geometry_msgs/msg/TransformStamped":
            transforms = [msg]
        else:
            pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
            add(msg, pose.position, pose.orientation)
            continue
        for tf in transforms:
            seen.add(tf.child_frame_id)
            if child_frame and tf.child_frame_id != child_frame:
                continue
            add(tf, tf.transform.translation, tf.transform.rotation)
    if not t and child_frame:
        raise EvaluationError(f"no transform to child frame {child_frame!r} on {topic} in {path} "
                              f"(child frames there: {sorted(seen)})")
    return _trajectory(t, r, q, None, topic)


def apply_body_offset(traj: PoseTrajectory, offset: tuple[float, ...]) -> PoseTrajectory:
    """The poses of base_link B from those of a tracked rigid body R: ``offset`` = (x, y, z, qx,
    qy, qz, qw), the transform from R to B (B's position in R [m] and B's orientation relative to
    R): ``r_G_BG = r_G_RG + R_GR r_R_BR``, ``R_GB = R_GR R_RB``."""
    from scipy.spatial.transform import Rotation

    o = np.asarray(offset, float)
    if o.shape != (7,) or not np.all(np.isfinite(o)) or abs(np.linalg.norm(o[3:]) - 1.0) > 1e-3:
        raise EvaluationError("--gt-body-offset takes x y z qx qy qz qw with a unit quaternion, "
                              f"got {list(offset)}")
    R_GR = traj.rotations
    R_RB = Rotation.from_quat(o[3:] / np.linalg.norm(o[3:]))
    out = PoseTrajectory(traj.t, traj.r_G + R_GR.apply(o[:3]), (R_GR * R_RB).as_quat(),
                         traj.cov_pose, traj.name)
    out.check()
    return out


def read_biases(path: str | Path, which: str = "estimate") -> BiasSeries | None:
    """The bias series ``which`` ('estimate' or 'truth') from :data:`BIAS_TOPICS` with the
    1-sigma per axis from their covariances (None when zero), or None when the bag lacks the
    topic (nav_msgs/Odometry itself carries no biases)."""
    topic = BIAS_TOPICS[which]
    if topic not in bag_topics(path):
        return None
    rows = []
    for m in _messages(path, topic, _IMU):
        a, w = m.linear_acceleration, m.angular_velocity
        rows.append((_stamp(m), a.x, a.y, a.z, w.x, w.y, w.z,
                     *np.diagonal(np.reshape(m.linear_acceleration_covariance, (3, 3))),
                     *np.diagonal(np.reshape(m.angular_velocity_covariance, (3, 3)))))
    if not rows:
        return None
    v = np.asarray(rows, float)
    v = v[np.argsort(v[:, 0], kind="stable")]
    var_a, var_g = v[:, 7:10], v[:, 10:13]
    sig = lambda var: np.sqrt(np.maximum(var, 0.0)) if np.any(var > 0) else None  # noqa: E731
    b = BiasSeries(v[:, 0], v[:, 1:4], v[:, 4:7], sig(var_a), sig(var_g))
    b.check()
    return b


class FrameUpdates:
    """The per-image update results of ``fiducial_ins run`` (:data:`FRAME_UPDATES_TOPIC`), one
    array per column of :data:`fiducial_ins_ros.io.cdr.FRAME_UPDATE_FIELDS`, plus ``t`` [s]."""

    def __init__(self, columns: dict[str, np.ndarray]) -> None:
        self.columns = columns
        self.t = columns["stamp_sec"] + 1e-9 * columns["stamp_nanosec"]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.t)


def read_frame_updates(path: str | Path) -> FrameUpdates | None:
    """The per-image update results in the bag, or None when it has none. The columns are
    found by the labels the message carries (``layout.dim[0].label``)."""
    from ..io.cdr import FRAME_UPDATE_FIELDS

    if FRAME_UPDATES_TOPIC not in bag_topics(path):
        return None
    rows, labels = [], None
    for m in _messages(path, FRAME_UPDATES_TOPIC, "std_msgs/msg/Float64MultiArray"):
        labels = labels or (m.layout.dim[0].label.split(",") if m.layout.dim else [])
        rows.append(np.asarray(m.data, float))
    missing = [f for f in FRAME_UPDATE_FIELDS if f not in (labels or [])]
    if not rows:
        return None
    if missing or any(len(r) != len(labels) for r in rows):
        raise EvaluationError(f"{FRAME_UPDATES_TOPIC} in {path}: columns {labels} do not hold "
                              f"{list(FRAME_UPDATE_FIELDS)}")
    a = np.vstack(rows)
    a = a[np.lexsort((a[:, labels.index("stamp_nanosec")], a[:, labels.index("stamp_sec")]))]
    return FrameUpdates({name: a[:, labels.index(name)] for name in FRAME_UPDATE_FIELDS})
