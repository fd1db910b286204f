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
from geometry_msgs.msg import (Point, PoseWithCovarianceStamped, TransformStamped,
                               Vector3)
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from ..core.measurements import ImuSample
from ..core.rotations import (euler_and_partial_entries, matrix_from_quat, quat_from_matrix,
                              rotvec_G_from_euler_entries, rotvec_G_from_euler_jacobian)
from ..core.state import ATT, BIAS_ACC, BIAS_GYR, N_STATE, POS
from ..errors import ConfigError, InputRejected
from ..vision.camera import CameraModel

__all__ = [
    "stamp_to_ns", "ns_to_stamp", "imu_to_sample", "sample_to_imu", "image_to_mono", "mono_from_fields",
    "compressed_to_mono", "mono_to_image", "mono_to_compressed", "camera_info_to_model",
    "camera_model_to_info", "attitude_rotvec_jacobian",
    "odometry_covariances", "odometry_values", "output_values", "imu_bias_values", "state_to_odometry",
    "values_to_odometry", "OdometryRecord", "odometry_to_record",
    "transform_stamped", "transform_to_mounting", "extrinsics_params", "marker_array",
    "diagnostic_array",
    "pose_with_covariance_to_plain", "pose_covariance_to_euler",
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
    """sensor_msgs/Image (mono8, bgr8, rgb8, bgra8, rgba8) -> (H, W) uint8 (:func:`mono_from_fields`)."""
    return mono_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)


def mono_from_fields(encoding: str, height: int, width: int, step: int, data: Any) -> np.ndarray:
    """An Image's fields -> (H, W) uint8 (a view of ``data`` when it is mono8 without padding).

    Raises InputRejected naming the problem: an unsupported encoding, a zero size, a ``step``
    shorter than a row, or a data length that disagrees with ``step * height``.
    """
    enc = encoding
    channels = IMAGE_ENCODINGS.get(enc)
    if channels is None:
        raise InputRejected(f"image_bad_encoding: encoding {enc!r} is not one of "
                            f"{sorted(IMAGE_ENCODINGS)}")
    h, w, step = int(height), int(width), int(step)
    if h == 0 or w == 0:
        raise InputRejected(f"image_zero_size: image is {w}x{h}")
    if step < w * channels:
        raise InputRejected(f"image_bad_step: step {step} < width {w} x {channels} bytes")
    buf = np.frombuffer(data, dtype=np.uint8)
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
def attitude_rotvec_jacobian(alpha: Sequence[float]) -> np.ndarray:
    """``J_att = d theta_G / d alpha`` (3, 3): Euler 1-2-3 perturbation -> rotation vector in G
    (:func:`..core.rotations.rotvec_G_from_euler_entries`)."""
    return rotvec_G_from_euler_jacobian(alpha)




def odometry_values(x: np.ndarray, P: np.ndarray | None, omega_B: Sequence[float],
                    gyro_var: float = 0.0) -> np.ndarray:
    """The 85 numbers of the Odometry of state ``x`` (15,), ``P`` (15, 15) (None: zero
    covariances, for ground truth; ``gyro_var`` is then ignored), in wire order
    (:data:`..io.cdr.ODOMETRY_VALUES`): position, orientation xyzw, pose covariance, v_B,
    omega_B, twist covariance.

    pose: ``[r_G, theta_G]`` with ``J = blockdiag(I, J_att)``, ``J_att = d theta_G / d alpha``
    (:func:`attitude_rotvec_jacobian`; for 1-2-3 angles its columns are ``e_1``, ``D1^T e_2`` and
    ``(D2 D1)^T e_3``). twist: ``[v_B, omega_B]`` with ``v_B = D(alpha) v_G`` and
    ``omega_B = omega_meas - beta_g``: ``J = [[D, [dD/dalpha_i v_G]_i, 0], [0, 0, -I]]`` over
    ``[v_G, alpha, beta_g]``, plus ``gyro_var`` (the white gyro noise variance of one reading,
    [rad^2/s^2]) on omega. Both through one (12, 15) Jacobian of the whole state (this runs at
    the IMU rate: compiled with numba when it is installed, see :func:`_fill_odometry`).
    """
    out = np.empty(85)
    if P is None:
        P, gyro_var = _NO_COVARIANCE, 0.0
    _FILL_ODOMETRY(_read_only(x), _read_only(P), np.asarray(omega_B, float), float(gyro_var),
                   _ODOM_J, out)
    return out


def _read_only(a) -> np.ndarray:
    """``a`` as a read-only float array: numba compiles one specialisation per writeability,
    and the filter's estimates are read-only views (:func:`..core.fusion._frozen`) while other
    callers pass arrays of their own; without this the first run compiled this step twice."""
    a = np.asarray(a, float)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


_ODOM_J = np.zeros((12, N_STATE))            # rows: pose [r, theta_G], twist [v_B, omega_B]
_ODOM_J[0:3, POS] = np.eye(3)
_ODOM_J[9:12, BIAS_GYR] = -np.eye(3)
_GYRO_DIAG = np.array([9 * 13, 10 * 13, 11 * 13])


def _fill_odometry(x, P, omega_B, gyro_var, J0, out):
    """:func:`odometry_values` into ``out``: scalar code and one matrix product, so that numba
    compiles it as it is (plain Python without numba, the same numbers, slower)."""
    a = ATT.start
    D, d_phi, d_theta, d_psi = euler_and_partial_entries(x[a], x[a + 1], x[a + 2])
    d00, d01, d02, d10, d11, d12, d20, d21, d22 = D
    q = quat_from_matrix(((d00, d10, d20), (d01, d11, d21), (d02, d12, d22)))
    vx, vy, vz = x[3], x[4], x[5]
    for i in range(3):
        out[i] = x[i]
        out[46 + i] = omega_B[i]
    for i in range(4):
        out[3 + i] = q[i]
    out[43] = d00 * vx + d01 * vy + d02 * vz
    out[44] = d10 * vx + d11 * vy + d12 * vz
    out[45] = d20 * vx + d21 * vy + d22 * vz
    J = J0.copy()
    J_att = rotvec_G_from_euler_entries(x[a], x[a + 1], x[a + 2])
    for r in range(3):
        for k in range(3):
            J[3 + r, 6 + k] = J_att[3 * r + k]
    J[6, 3], J[6, 4], J[6, 5] = d00, d01, d02
    J[7, 3], J[7, 4], J[7, 5] = d10, d11, d12
    J[8, 3], J[8, 4], J[8, 5] = d20, d21, d22
    for k, dk in enumerate((d_phi, d_theta, d_psi)):   # dD/dalpha_k v_G: column 6 + k (twist)
        for r in range(3):
            J[6 + r, 6 + k] = dk[3 * r] * vx + dk[3 * r + 1] * vy + dk[3 * r + 2] * vz
    C = J @ P @ J.T
    for i in range(12):
        for j in range(i + 1, 12):
            v = 0.5 * (C[i, j] + C[j, i])
            C[i, j] = v
            C[j, i] = v
    for i in range(9, 12):
        C[i, i] += gyro_var
    for i in range(6):
        for j in range(6):
            out[7 + 6 * i + j] = C[i, j]
            out[49 + 6 * i + j] = C[6 + i, 6 + j]


def _compile_odometry():
    from ..core.predict_kernel import AVAILABLE, compiled

    if not AVAILABLE:
        return _fill_odometry
    kernel = compiled(_fill_odometry)       # its callees (D and partials, quaternion) too
    kernel(_read_only(np.zeros(N_STATE)), _read_only(np.eye(N_STATE)), np.zeros(3), 0.0,
           _ODOM_J, np.empty(85))                                                    # load now
    return kernel


_NO_COVARIANCE = np.zeros((N_STATE, N_STATE))
_NO_COVARIANCE.flags.writeable = False
_FILL_ODOMETRY = _compile_odometry()


def odometry_covariances(x: np.ndarray, P: np.ndarray, gyro_var: float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pose_cov (6, 6), twist_cov (6, 6), v_B (3,))`` of :func:`odometry_values`."""
    v = odometry_values(x, P, np.zeros(3), gyro_var)
    return v[7:43].reshape(6, 6), v[49:85].reshape(6, 6), v[43:46].copy()


def state_to_odometry(stamp_ns: int, x: np.ndarray, P: np.ndarray | None, omega_B: Sequence[float],
                      frame_id: str, child_frame_id: str, gyro_var: float = 0.0,
                      reuse: Odometry | None = None) -> Odometry:
    """A filter state (seed (8) layout) -> nav_msgs/Odometry (module docstring for conventions).

    ``omega_B``: body rate [rad/s] (bias-corrected gyro). ``P`` None: zero covariances (ground
    truth). ``reuse``: a message to overwrite instead of building one (building an Odometry
    costs ~60 us; publishing serialises at once, so the publisher can reuse its message).
    """
    return values_to_odometry(stamp_ns, odometry_values(x, P, omega_B, gyro_var), frame_id,
                              child_frame_id, reuse)


def values_to_odometry(stamp_ns: int, v: np.ndarray, frame_id: str, child_frame_id: str,
                       reuse: Odometry | None = None) -> Odometry:
    """The 85 numbers of :func:`odometry_values` -> nav_msgs/Odometry."""
    if reuse is None:
        msg = Odometry(header=_header(stamp_ns, frame_id), child_frame_id=child_frame_id)
    else:
        msg = reuse
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    f = v.tolist()
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = f[0:3]
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = f[3:7]
    msg.pose.covariance = v[7:43]
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = f[43:46]
    tw.angular.x, tw.angular.y, tw.angular.z = f[46:49]
    msg.twist.covariance = v[49:85]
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


def transform_to_mounting(msg: TransformStamped, parent_frame: str, child_frame: str
                          ) -> tuple[list[float], list[float]]:
    """A TF transform ``parent -> child`` (as tf2's ``lookup_transform(parent, child)`` returns
    it, or as /tf_static carries it) -> ``(quat_xyzw, position)``: the rotation of the child
    frame in the parent (it rotates child vectors into parent coordinates; normalised) and the
    child's origin in parent coordinates [m]. ConfigError when the frames are not the asked ones
    or a number is not finite or the quaternion is zero."""
    got = (msg.header.frame_id.lstrip("/"), msg.child_frame_id.lstrip("/"))
    if got != (parent_frame.lstrip("/"), child_frame.lstrip("/")):
        raise ConfigError(f"transform is {got[0]} -> {got[1]}, expected "
                          f"{parent_frame} -> {child_frame}")
    r, t = msg.transform.rotation, msg.transform.translation
    q = [float(r.x), float(r.y), float(r.z), float(r.w)]
    pos = [float(t.x), float(t.y), float(t.z)]
    n = math.sqrt(sum(c * c for c in q))
    if not all(math.isfinite(v) for v in q + pos) or n < 1e-9:
        raise ConfigError(f"transform {parent_frame} -> {child_frame} is not finite or has a "
                          f"zero quaternion: rotation {q}, translation {pos}")
    return [c / n for c in q], pos


def extrinsics_params(body_to_imu: TransformStamped | None,
                      body_to_camera: TransformStamped | None, body_frame: str, imu_frame: str,
                      camera_frame: str) -> dict[str, list[float]]:
    """The mounting parameters given by TF: ``imu.orientation_in_body_xyzw`` from body -> imu,
    ``camera.orientation_in_body_xyzw`` and ``camera.position_in_body`` from body -> camera
    optical frame (seed (9): ``D^{C/B}`` is the transpose of that rotation, ``r_B^{C/B}`` its
    translation). A transform that is None gives no keys (the parameters stay). The IMU's
    translation is not a parameter: the model has the IMU at the body origin."""
    out: dict[str, list[float]] = {}
    if body_to_imu is not None:
        out["imu.orientation_in_body_xyzw"] = transform_to_mounting(
            body_to_imu, body_frame, imu_frame)[0]
    if body_to_camera is not None:
        q, pos = transform_to_mounting(body_to_camera, body_frame, camera_frame)
        out["camera.orientation_in_body_xyzw"] = q
        out["camera.position_in_body"] = pos
    return out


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


def output_values(out: Any) -> np.ndarray | None:
    """The 85 Odometry numbers of a pipeline OdometryOutput (:func:`odometry_values`), or None
    when any of them, or of the state, is not finite: the one gate before odometry leaves."""
    v = odometry_values(out.x, out.P, out.omega_B, out.gyro_var)
    if not math.isfinite(float(np.add.reduce(v, None)) + float(np.add.reduce(out.x, None))):
        return None
    return v


def _bias_index() -> np.ndarray:
    """Where the 24 bias numbers are in ``concatenate((x, P.ravel()))``."""
    def block(sl: slice) -> list[int]:
        return [N_STATE + r * N_STATE + c for r in range(sl.start, sl.stop)
                for c in range(sl.start, sl.stop)]
    g, a = BIAS_GYR, BIAS_ACC
    return np.array([*range(g.start, g.stop), *block(g), *range(a.start, a.stop), *block(a)])


_BIAS_INDEX = _bias_index()


def imu_bias_values(x: np.ndarray, P: np.ndarray) -> np.ndarray | None:
    """The 24 numbers of the bias estimate as sensor_msgs/Imu (:data:`..io.cdr.IMU_BIAS_VALUES`
    order: gyro bias, its 3x3 block of P, accelerometer bias, its block; body axes, seed (3)-(6)),
    or None when any is not finite. Encode with :class:`..io.cdr.ImuBiasEncoder`."""
    v = np.concatenate((np.ravel(x), np.ravel(P)))[_BIAS_INDEX]
    return v if math.isfinite(float(v.sum())) else None


def pose_covariance_to_euler(alpha: Sequence[float], cov6: np.ndarray) -> np.ndarray:
    """A pose covariance over ``[r_G, theta_G]`` (Odometry convention) -> over ``[r_G, alpha]``,
    with the pseudo-inverse of :func:`attitude_rotvec_jacobian` (finite near the singularity)."""
    T = np.eye(6)
    T[3:, 3:] = np.linalg.pinv(attitude_rotvec_jacobian(alpha))
    C = T @ np.asarray(cov6, float) @ T.T
    return 0.5 * (C + C.T)
