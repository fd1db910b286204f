"""Fixtures for the evaluation tests: a short signal-level run and bags written with rosbags."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.rotations import rotvec_G_from_euler_jacobian
from fiducial_ins_ros.sim.profiles import matched_config
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate


@pytest.fixture(scope="session")
def short_run():
    """A 6 s figure-eight (signal level) and the EKF's record over it, from x0 ~ N(x, P0)."""
    cfg = matched_config()                   # the filter told the simulator's noise
    run = simulate(ScenarioConfig(trajectory="figure8", duration=6.0, seed=3, estimator=cfg))
    P0 = cfg.initial_covariance()
    x0 = run.true_state(0) + np.linalg.cholesky(P0) @ np.random.default_rng(7).standard_normal(15)
    rec = run_filter(run, FusionEstimator(cfg), x0=x0, P0=P0)
    return run, cfg, x0, P0, rec


def pose_covariance(x: np.ndarray, P: np.ndarray) -> np.ndarray:
    """[r_G, theta_G] covariance (6, 6) of a state, as the odometry publishes it."""
    J = np.zeros((6, 15))
    J[:3, :3] = np.eye(3)
    J[3:, 6:9] = rotvec_G_from_euler_jacobian(x[6:9])
    return J @ P @ J.T


@pytest.fixture(scope="session")
def bag_writer():
    """:func:`write_bag`, as a fixture (test modules here are not a package)."""
    return write_bag


def write_bag(path: Path, series: dict[str, tuple], t0_ns: int = 100_000_000_000) -> Path:
    """A rosbag2 (mcap) directory written with rosbags alone.

    ``series``: topic -> ("odom", t (n,), x (n, 15), P (n, 15, 15) or None) for
    nav_msgs/Odometry; ("pose" | "posecov" | "tf" | "tfmsg", t (n,), r_G (n, 3), quat_xyzw (n, 4))
    for geometry_msgs/PoseStamped, PoseWithCovarianceStamped, TransformStamped (child frame
    ``body``) and tf2_msgs/TFMessage (an unrelated transform, then ``body``); ("bias", t (n,),
    accel (n, 3), gyro (n, 3), sigma (n, 6) or None) for sensor_msgs/Imu as the estimator
    writes its biases.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    msgs = []
    for topic, spec in series.items():
        kind, t = spec[0], spec[1]
        for k, tk in enumerate(t):
            ns = t0_ns + int(round(tk * 1e9))
            hdr = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="map")
            if kind == "odom":
                x, P = spec[2][k], None if spec[3] is None else spec[3][k]
                q = Rotation.from_euler("XYZ", x[6:9]).as_quat()
                cov = np.zeros(36) if P is None else pose_covariance(x, P).ravel()
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=x[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
                V3 = T["geometry_msgs/msg/Vector3"]
                twist = T["geometry_msgs/msg/Twist"](linear=V3(x=0.0, y=0.0, z=0.0),
                                                     angular=V3(x=0.0, y=0.0, z=0.0))
                msg = T["nav_msgs/msg/Odometry"](
                    header=hdr, child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                                     covariance=np.zeros(36)))
                msgs.append((ns, topic, "nav_msgs/msg/Odometry", msg))
            elif kind == "bias":
                V3 = T["geometry_msgs/msg/Vector3"]
                a, g = spec[2][k], spec[3][k]
                var = np.zeros(6) if spec[4] is None else spec[4][k] ** 2
                msg = T["sensor_msgs/msg/Imu"](
                    header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0,
                                                                             w=1.0),
                    orientation_covariance=np.r_[-1.0, np.zeros(8)],
                    angular_velocity=V3(x=g[0], y=g[1], z=g[2]),
                    angular_velocity_covariance=np.diag(var[3:]).ravel(),
                    linear_acceleration=V3(x=a[0], y=a[1], z=a[2]),
                    linear_acceleration_covariance=np.diag(var[:3]).ravel())
                msgs.append((ns, topic, "sensor_msgs/msg/Imu", msg))
            else:
                r, q = spec[2][k], spec[3][k]
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=r[0], y=r[1], z=r[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
                tf = T["geometry_msgs/msg/TransformStamped"](
                    header=hdr, child_frame_id="body", transform=T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x=r[0], y=r[1], z=r[2]),
                        rotation=pose.orientation))
                if kind == "pose":
                    msg = T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)
                    mt = "PoseStamped"
                elif kind == "posecov":
                    msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                        header=hdr, pose=T["geometry_msgs/msg/PoseWithCovariance"](
                            pose=pose, covariance=np.eye(6).ravel() * 1e-6))
                    mt = "PoseWithCovarianceStamped"
                elif kind == "tf":
                    msg, mt = tf, "TransformStamped"
                else:
                    other = T["geometry_msgs/msg/TransformStamped"](
                        header=hdr, child_frame_id="camera", transform=tf.transform)
                    msg = T["tf2_msgs/msg/TFMessage"](transforms=[other, tf])
                    msgs.append((ns, topic, "tf2_msgs/msg/TFMessage", msg))
                    continue
                msgs.append((ns, topic, f"geometry_msgs/msg/{mt}", msg))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for ns, topic, mt, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=store)
            w.write(conns[topic], ns, store.serialize_cdr(msg, mt))
    return path
