"""Every message <-> plain type conversion, in one module (STYLE 2).

Callbacks call one function here and feed the result on; nothing else in the package builds or
reads message fields. The math of the covariance mapping is plain numpy (``*_jacobian``,
:func:`odometry_covariances`) so that it is tested without messages.

Time: message stamps are integer nanoseconds (``stamp_ns``). The filter works in float seconds
relative to an origin ``t0_ns`` (:class:`fiducial_ins_ros.pipeline.TimeBase`), because a wall-clock
stamp of 1.7e9 s held in a double keeps only ~0.2 us and a 1 ms IMU interval would lose four
digits.

Odometry conventions (REP-103/105, nav_msgs/Odometry):

* ``pose`` is in ``header.frame_id`` (the world frame G). Its orientation quaternion rotates body
  vectors into G: ``q = quat(D(alpha)^T)`` (MODEL.md). Its 6x6 covariance is over
  ``[x, y, z, rot_x, rot_y, rot_z]`` where the rotation part is a small rotation vector about the
  fixed axes of the parent frame: ``R_GB(alpha + d alpha) = exp([dtheta_G x]) R_GB(alpha)``, with
  ``dtheta_G = J_att(alpha) d alpha`` (:func:`attitude_rotvec_jacobian`).
* ``twist`` is in ``child_frame_id`` (the body frame B): ``v_B = D(alpha) v_G`` and
  ``omega_B = D_BI omega_meas - beta_g`` (seed (3)); its covariance through the Jacobian of those
  expressions (:func:`odometry_covariances`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (Point, PoseStamped, PoseWithCovarianceStamped, TransformStamped,
                               Vector3)
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from ..core.measurements import ImuSample
from ..core.rotations import euler_partials, euler_to_D, euler_to_quat_xyzw, matrix_from_quat
from ..core.state import ATT, BIAS_GYR, N_STATE, POS, VEL
from ..errors import ConfigError, InputRejected
from ..vision.camera import CameraModel

__all__ = [
    "stamp_to_ns", "ns_to_stamp", "imu_to_sample", "sample_to_imu", "image_to_mono",
    "compressed_to_mono", "mono_to_image", "mono_to_compressed", "camera_info_to_model",
    "camera_model_to_info", "attitude_rotvec_jacobian",
    "odometry_covariances", "state_to_odometry", "OdometryRecord", "odometry_to_record",
    "transform_stamped", "pose_stamped", "path_message", "marker_array", "diagnostic_array",
    "pose_with_covariance_to_plain", "numbers_finite", "output_to_odometry", "pose_covariance_to_euler",
    "IMAGE_ENCODINGS",
]

NS = 1_000_000_000

#: Image encodings accepted on /camera/image_raw -> channels per pixel.
IMAGE_ENCODINGS = {"mono8": 1, "8UC1": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}
_TO_GRAY = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
            "bgra8": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}


# ---- time ----------------------------------------------------------------------------------------
def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * NS + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time (negative times clamp to 0)."""
    stamp_ns = max(0, int(stamp_ns))
    return Time(sec=stamp_ns // NS, nanosec=stamp_ns % NS)


def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# ---- IMU -----------------------------------------------------------------------------------------
def imu_to_sample(msg: Imu, t0_ns: int = 0) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample at ``t = (stamp - t0_ns)`` [s], in the IMU frame.

    Values are copied as they are (NaN included): judging them is the filter's job (it counts the
    rejection by reason).
    """
    a, w = msg.linear_acceleration, msg.angular_velocity
    return ImuSample((stamp_to_ns(msg.header.stamp) - t0_ns) * 1e-9,
                     np.array((a.x, a.y, a.z)), np.array((w.x, w.y, w.z)))


def sample_to_imu(accel: Sequence[float], gyro: Sequence[float], stamp_ns: int, frame_id: str,
                  accel_var: float = 0.0, gyro_var: float = 0.0) -> Imu:
    """A simulated reading -> sensor_msgs/Imu (no orientation: orientation_covariance[0] = -1)."""
    msg = Imu(header=_header(stamp_ns, frame_id))
    msg.orientation.w = 1.0
    msg.orientation_covariance[0] = -1.0
    msg.linear_acceleration = Vector3(x=float(accel[0]), y=float(accel[1]), z=float(accel[2]))
    msg.angular_velocity = Vector3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2]))
    msg.linear_acceleration_covariance = np.diag([accel_var] * 3).ravel()
    msg.angular_velocity_covariance = np.diag([gyro_var] * 3).ravel()
    return msg


# ---- images --------------------------------------------------------------------------------------
def image_to_mono(msg: Image) -> np.ndarray:
    """sensor_msgs/Image (mono8, bgr8, rgb8, bgra8, rgba8) -> (H, W) uint8.

    Raises InputRejected naming the problem: an unsupported encoding, a zero size, a ``step``
    shorter than a row, or a data length that disagrees with ``step * height``.
    """
    enc = msg.encoding
    channels = IMAGE_ENCODINGS.get(enc)
    if channels is None:
        raise InputRejected(f"image_bad_encoding: encoding {enc!r} is not one of "
                            f"{sorted(IMAGE_ENCODINGS)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise InputRejected(f"image_zero_size: image is {w}x{h}")
    if step < w * channels:
        raise InputRejected(f"image_bad_step: step {step} < width {w} x {channels} bytes")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size != step * h:
        raise InputRejected(f"image_bad_size: {buf.size} bytes of data, step x height = {step * h}")
    rows = buf.reshape(h, step)[:, :w * channels]
    if channels == 1:
        return np.ascontiguousarray(rows)
    return cv2.cvtColor(rows.reshape(h, w, channels), _TO_GRAY[enc])


def compressed_to_mono(msg: CompressedImage) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg or png) -> (H, W) uint8 with cv2.imdecode.

    Raises InputRejected for empty or undecodable (e.g. truncated) data.
    """
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size == 0:
        raise InputRejected("image_zero_size: compressed image has no data")
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise InputRejected(f"image_undecodable: compressed image ({buf.size} bytes, format "
                            f"{msg.format!r}) cannot be decoded: truncated or not jpeg/png")
    return img


def mono_to_image(img: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """(H, W) uint8 -> sensor_msgs/Image mono8."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim != 2:
        raise ValueError(f"mono_to_image needs a (H, W) array, got {img.shape}")
    msg = Image(header=_header(stamp_ns, frame_id), height=img.shape[0], width=img.shape[1],
                encoding="mono8", is_bigendian=0, step=img.shape[1])
    msg.data = img.tobytes()
    return msg


def mono_to_compressed(img: np.ndarray, stamp_ns: int, frame_id: str,
                       fmt: str = "png") -> CompressedImage:
    """(H, W) uint8 -> sensor_msgs/CompressedImage (``png`` lossless, or ``jpeg``)."""
    ok, data = cv2.imencode("." + ("jpg" if fmt == "jpeg" else fmt), np.asarray(img, np.uint8))
    if not ok:
        raise ValueError(f"cannot encode image as {fmt}")
    msg = CompressedImage(header=_header(stamp_ns, frame_id), format=f"mono8; {fmt} compressed mono8")
    msg.data = data.tobytes()
    return msg


def camera_info_to_model(msg: CameraInfo) -> CameraModel:
    """sensor_msgs/CameraInfo -> CameraModel; InputRejected if uncalibrated or malformed."""
    k = [float(v) for v in msg.k]
    if k[0] == 0.0 or k[4] == 0.0:
        raise InputRejected("camera_info_uncalibrated: K has fx or fy = 0")
    try:
        return CameraModel.from_camera_info_dict(
            {"k": k, "d": [float(v) for v in msg.d], "width": int(msg.width),
             "height": int(msg.height), "distortion_model": msg.distortion_model or "plumb_bob"})
    except (ConfigError, ValueError) as e:
        raise InputRejected(f"camera_info_invalid: {e}") from None


def camera_model_to_info(model: CameraModel, stamp_ns: int, frame_id: str) -> CameraInfo:
    """CameraModel -> sensor_msgs/CameraInfo with R = I and P = [K | 0]."""
    msg = CameraInfo(header=_header(stamp_ns, frame_id), width=int(model.width),
                     height=int(model.height), distortion_model=model.distortion_model)
    msg.k = model.K.ravel().astype(float)
    msg.d = [float(v) for v in model.D]
    msg.r = np.eye(3).ravel()
    P = np.zeros((3, 4))
    P[:, :3] = model.K
    msg.p = P.ravel()
    return msg


# ---- covariance mapping (plain numpy) ---------------------------------------------------------
def _vee(S: np.ndarray) -> np.ndarray:
    return np.array((S[2, 1], S[0, 2], S[1, 0]))


def attitude_rotvec_jacobian(alpha: Sequence[float]) -> np.ndarray:
    """``J_att = d theta_G / d alpha`` (3, 3): Euler 1-2-3 perturbation -> rotation vector in G.

    With ``R_GB = D(alpha)^T`` (body -> world) and ``R_GB(alpha + d alpha) = exp([dtheta_G x])
    R_GB(alpha)``, to first order ``[dtheta_G x] = sum_i (dD/dalpha_i)^T D d alpha_i``, so column
    i is ``vee((dD/dalpha_i)^T D)``. Singular at theta = +-90 deg, like A(alpha) of seed (1).
    """
    D = euler_to_D(alpha)
    return np.column_stack([_vee(dD.T @ D) for dD in euler_partials(alpha)])


_POSE_IDX = np.r_[np.arange(N_STATE)[POS], np.arange(N_STATE)[ATT]]
_TWIST_IDX = np.r_[np.arange(N_STATE)[VEL], np.arange(N_STATE)[ATT], np.arange(N_STATE)[BIAS_GYR]]
_POSE_IX = np.ix_(_POSE_IDX, _POSE_IDX)
_TWIST_IX = np.ix_(_TWIST_IDX, _TWIST_IDX)


def odometry_covariances(x: np.ndarray, P: np.ndarray, gyro_var: float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pose_cov (6, 6), twist_cov (6, 6), v_B (3,))`` of the state ``x`` (15,), ``P`` (15, 15).

    pose: ``[r_G, theta_G]`` with ``J = blockdiag(I, J_att)``. twist: ``[v_B, omega_B]`` with
    ``v_B = D(alpha) v_G`` and ``omega_B = omega_meas - beta_g``:
    ``J = [[D, [dD/dalpha_i v_G]_i, 0], [0, 0, -I]]`` over ``[v_G, alpha, beta_g]``, plus
    ``gyro_var`` (the white gyro noise variance of one reading, [rad^2/s^2]) on omega.
    """
    alpha = x[ATT]
    v_G = x[VEL]
    D = euler_to_D(alpha)
    dDs = np.array(euler_partials(alpha))                   # (3, 3, 3): dD/dalpha_i
    M = np.einsum("kji,jl->kil", dDs, D)                    # (dD_k)^T D
    J_att = np.array((M[:, 2, 1], M[:, 0, 2], M[:, 1, 0]))   # column k = vee(M_k)
    Jp = np.eye(6)
    Jp[3:, 3:] = J_att
    pose_cov = Jp @ P[_POSE_IX] @ Jp.T
    Jt = np.zeros((6, 9))
    Jt[:3, :3] = D
    Jt[:3, 3:6] = (dDs @ v_G).T
    Jt[3:, 6:] = -np.eye(3)
    twist_cov = Jt @ P[_TWIST_IX] @ Jt.T
    twist_cov[3, 3] += gyro_var
    twist_cov[4, 4] += gyro_var
    twist_cov[5, 5] += gyro_var
    return 0.5 * (pose_cov + pose_cov.T), 0.5 * (twist_cov + twist_cov.T), D @ v_G


def state_to_odometry(stamp_ns: int, x: np.ndarray, P: np.ndarray | None, omega_B: Sequence[float],
                      frame_id: str, child_frame_id: str, gyro_var: float = 0.0,
                      reuse: Odometry | None = None) -> Odometry:
    """A filter state (seed (8) layout) -> nav_msgs/Odometry (module docstring for conventions).

    ``omega_B``: body rate [rad/s] (bias-corrected gyro). ``P`` None: zero covariances (ground
    truth). ``reuse``: a message to overwrite instead of building one (building an Odometry
    costs ~60 us; publishing serialises at once, so the publisher can reuse its message).
    """
    if reuse is None:
        msg = Odometry(header=_header(stamp_ns, frame_id), child_frame_id=child_frame_id)
    else:
        msg = reuse
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    q = euler_to_quat_xyzw(x[ATT])
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in x[POS])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in q)
    if P is None:
        v_B = euler_to_D(x[ATT]) @ x[VEL]
    else:
        pose_cov, twist_cov, v_B = odometry_covariances(x, P, gyro_var)
        msg.pose.covariance = pose_cov.ravel()
        msg.twist.covariance = twist_cov.ravel()
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = (float(v) for v in v_B)
    tw.angular.x, tw.angular.y, tw.angular.z = (float(v) for v in omega_B)
    return msg


@dataclass(frozen=True)
class OdometryRecord:
    """nav_msgs/Odometry as plain arrays: stamp [ns], r_G (3,), quat_xyzw (4,), v_B (3,),
    omega_B (3,), pose_cov (6, 6), twist_cov (6, 6), frame ids."""

    stamp_ns: int
    r_G: np.ndarray
    quat_xyzw: np.ndarray
    v_B: np.ndarray
    omega_B: np.ndarray
    pose_cov: np.ndarray
    twist_cov: np.ndarray
    frame_id: str
    child_frame_id: str

    def as_vector(self) -> np.ndarray:
        """All numbers in one (85,) array, for exact comparisons."""
        return np.concatenate((self.r_G, self.quat_xyzw, self.v_B, self.omega_B,
                               self.pose_cov.ravel(), self.twist_cov.ravel()))


def odometry_to_record(msg: Odometry) -> OdometryRecord:
    """nav_msgs/Odometry (rclpy or rosbags message, same field names) -> OdometryRecord."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    tl, ta = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometryRecord(stamp_to_ns(msg.header.stamp), np.array((p.x, p.y, p.z)),
                          np.array((o.x, o.y, o.z, o.w)), np.array((tl.x, tl.y, tl.z)),
                          np.array((ta.x, ta.y, ta.z)),
                          np.asarray(msg.pose.covariance, float).reshape(6, 6),
                          np.asarray(msg.twist.covariance, float).reshape(6, 6),
                          msg.header.frame_id, msg.child_frame_id)


# ---- TF, path, visualisation, diagnostics ---------------------------------------------------------
def transform_stamped(stamp_ns: int, r_G: Sequence[float], quat_xyzw: Sequence[float],
                      parent_frame: str, child_frame: str) -> TransformStamped:
    """The TF parent -> child transform of a body pose (translation r_G, rotation body -> G)."""
    msg = TransformStamped(header=_header(stamp_ns, parent_frame), child_frame_id=child_frame)
    t, r = msg.transform.translation, msg.transform.rotation
    t.x, t.y, t.z = (float(v) for v in r_G)
    r.x, r.y, r.z, r.w = (float(v) for v in quat_xyzw)
    return msg


def pose_stamped(stamp_ns: int, r_G: Sequence[float], quat_xyzw: Sequence[float],
                 frame_id: str) -> PoseStamped:
    msg = PoseStamped(header=_header(stamp_ns, frame_id))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in r_G)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quat_xyzw)
    return msg


def path_message(stamp_ns: int, frame_id: str, poses: Iterable[PoseStamped]) -> Path:
    """nav_msgs/Path of already built poses (the node keeps a decimated, bounded deque)."""
    return Path(header=_header(stamp_ns, frame_id), poses=list(poses))


_GREY = ColorRGBA(r=0.6, g=0.6, b=0.6, a=0.8)
_ORANGE = ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0)
_GREEN = ColorRGBA(r=0.1, g=0.9, b=0.2, a=1.0)


def _cube_list(stamp_ns: int, frame_id: str, ns: str, points: np.ndarray, size: float,
               color: ColorRGBA, z_lift: float) -> Marker:
    m = Marker(header=_header(stamp_ns, frame_id), ns=ns, id=0, type=Marker.CUBE_LIST,
               action=Marker.ADD if len(points) else Marker.DELETE)
    m.pose.orientation.w = 1.0
    m.scale = Vector3(x=float(size), y=float(size), z=0.01)
    m.color = color
    m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) + z_lift) for p in points]
    return m


def marker_array(stamp_ns: int, frame_id: str, positions_G: Mapping[int, Sequence[float]],
                 size: float, seen_ids: Iterable[int] = (), used_ids: Iterable[int] = (),
                 include_map: bool = True) -> MarkerArray:
    """visualization_msgs/MarkerArray: the map (grey, ns ``map``), the markers seen in the last
    image (orange, ns ``seen``) and those its update used (green, ns ``used``), as flat squares."""
    out = MarkerArray()
    if include_map:
        pts = np.array(list(positions_G.values()), float).reshape(-1, 3)
        out.markers.append(_cube_list(stamp_ns, frame_id, "map", pts, size, _GREY, 0.0))
    seen = np.array([positions_G[i] for i in seen_ids if i in positions_G], float).reshape(-1, 3)
    used = np.array([positions_G[i] for i in used_ids if i in positions_G], float).reshape(-1, 3)
    out.markers.append(_cube_list(stamp_ns, frame_id, "seen", seen, size * 1.2, _ORANGE, 0.005))
    out.markers.append(_cube_list(stamp_ns, frame_id, "used", used, size * 1.4, _GREEN, 0.01))
    return out


def diagnostic_array(stamp_ns: int, name: str, hardware_id: str, level: int, message: str,
                     values: Mapping[str, object]) -> DiagnosticArray:
    """diagnostic_msgs/DiagnosticArray with one status; ``level`` 0 OK, 1 WARN, 2 ERROR."""
    st = DiagnosticStatus(level=bytes([int(level)]), name=name, message=message,
                          hardware_id=hardware_id)
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return DiagnosticArray(header=_header(stamp_ns, ""), status=[st])


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def pose_with_covariance_to_plain(msg: PoseWithCovarianceStamped, t0_ns: int = 0
                                  ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """geometry_msgs/PoseWithCovarianceStamped -> ``(t [s], r_G (3,), quat_xyzw (4,), cov (6, 6))``.

    InputRejected if a number is not finite or the quaternion is zero.
    """
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    r = np.array((p.x, p.y, p.z))
    q = np.array((o.x, o.y, o.z, o.w))
    cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(q)) and np.all(np.isfinite(cov))):
        raise InputRejected("set_pose_non_finite: position, orientation or covariance is not finite")
    try:
        matrix_from_quat(q)
    except ValueError as e:
        raise InputRejected(f"set_pose_bad_quaternion: {e}") from None
    return (stamp_to_ns(msg.header.stamp) - t0_ns) * 1e-9, r, q / np.linalg.norm(q), cov


def numbers_finite(*arrays: np.ndarray) -> bool:
    """True when every number of every array is finite (checked before anything is published)."""
    return all(math.isfinite(float(np.sum(a))) for a in arrays)


def output_to_odometry(out: Any, frame_id: str, child_frame_id: str,
                       reuse: Odometry | None = None) -> Odometry | None:
    """A pipeline OdometryOutput -> nav_msgs/Odometry, or None when any number of it (state,
    covariances, rates) is not finite: the one gate before publishing or writing odometry."""
    msg = state_to_odometry(out.stamp_ns, out.x, out.P, out.omega_B, frame_id, child_frame_id,
                            out.gyro_var, reuse)
    if not numbers_finite(msg.pose.covariance, msg.twist.covariance, out.x, out.omega_B):
        return None
    return msg


def pose_covariance_to_euler(alpha: Sequence[float], cov6: np.ndarray) -> np.ndarray:
    """A pose covariance over ``[r_G, theta_G]`` (Odometry convention) -> over ``[r_G, alpha]``,
    with the pseudo-inverse of :func:`attitude_rotvec_jacobian` (finite near the singularity)."""
    T = np.eye(6)
    T[3:, 3:] = np.linalg.pinv(attitude_rotvec_jacobian(alpha))
    C = T @ np.asarray(cov6, float) @ T.T
    return 0.5 * (C + C.T)
