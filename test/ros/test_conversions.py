"""Message <-> plain type conversions: round trips, rejections, and the covariance Jacobians
against finite differences."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fiducial_ins_ros.core.rotations import euler_to_D, euler_to_quat_xyzw
from fiducial_ins_ros.core.state import ATT, BIAS_GYR, N_STATE, POS, VEL
from fiducial_ins_ros.errors import InputRejected
from fiducial_ins_ros.ros import conversions as cv
from fiducial_ins_ros.vision.camera import CameraModel

RNG = np.random.default_rng(1234)


def test_stamp_round_trip_is_exact():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_797_176_837_373_998_606):
        assert cv.stamp_to_ns(cv.ns_to_stamp(ns)) == ns


def test_imu_round_trip():
    msg = cv.sample_to_imu([0.1, -0.2, 9.8], [0.01, 0.02, -0.03], 5_000_000_123, "imu", 1e-4, 1e-6)
    s = cv.imu_to_sample(msg, t0_ns=5_000_000_000)
    assert s.t == pytest.approx(123e-9, abs=1e-15)
    np.testing.assert_array_equal(s.accel, [0.1, -0.2, 9.8])
    np.testing.assert_array_equal(s.gyro, [0.01, 0.02, -0.03])
    assert msg.orientation_covariance[0] == -1.0


def _raw_image(arr: np.ndarray, encoding: str, pad: int = 0):
    from sensor_msgs.msg import Image

    h, w = arr.shape[:2]
    c = 1 if arr.ndim == 2 else arr.shape[2]
    rows = np.zeros((h, w * c + pad), np.uint8)
    rows[:, :w * c] = arr.reshape(h, w * c)
    m = Image(height=h, width=w, encoding=encoding, step=w * c + pad)
    m.data = rows.tobytes()
    return m


def test_image_encodings_to_mono():
    img = RNG.integers(0, 256, (48, 64), dtype=np.uint8)
    np.testing.assert_array_equal(cv.image_to_mono(cv.mono_to_image(img, 1, "cam")), img)
    np.testing.assert_array_equal(cv.image_to_mono(_raw_image(img, "mono8", pad=3)), img)
    bgr = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    expect = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(cv.image_to_mono(_raw_image(bgr, "bgr8", pad=4)), expect)
    np.testing.assert_array_equal(cv.image_to_mono(_raw_image(bgr[:, :, ::-1].copy(), "rgb8")),
                                  expect)


@pytest.mark.parametrize("mutate, reason", [
    (lambda m: setattr(m, "encoding", "16UC1"), "image_bad_encoding"),
    (lambda m: setattr(m, "width", 0), "image_zero_size"),
    (lambda m: setattr(m, "step", 10), "image_bad_step"),
    (lambda m: setattr(m, "height", 47), "image_bad_size"),
])
def test_bad_images_are_rejected_with_reason(mutate, reason):
    m = cv.mono_to_image(np.zeros((48, 64), np.uint8), 1, "cam")
    mutate(m)
    with pytest.raises(InputRejected, match=reason):
        cv.image_to_mono(m)


def test_compressed_round_trip_and_truncation():
    img = RNG.integers(0, 256, (48, 64), dtype=np.uint8)
    m = cv.mono_to_compressed(img, 1, "cam", "png")
    np.testing.assert_array_equal(cv.compressed_to_mono(m), img)
    j = cv.mono_to_compressed(img, 1, "cam", "jpeg")
    assert cv.compressed_to_mono(j).shape == img.shape
    m.data = bytes(m.data)[: len(m.data) // 3]
    with pytest.raises(InputRejected, match="image_undecodable"):
        cv.compressed_to_mono(m)
    m.data = b""
    with pytest.raises(InputRejected, match="image_zero_size"):
        cv.compressed_to_mono(m)


def test_camera_info_round_trip_and_rejections():
    cam = CameraModel.from_fov(640, 480, 90.0, D=[0.1, -0.05, 0.001, 0.002, 0.01])
    msg = cv.camera_model_to_info(cam, 5, "cam")
    back = cv.camera_info_to_model(msg)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.D, cam.D)
    assert (back.width, back.height, back.distortion_model) == (640, 480, "plumb_bob")
    assert list(msg.p)[:3] == list(cam.K[0]) and msg.p[3] == 0.0
    msg.k = np.zeros(9)
    with pytest.raises(InputRejected, match="camera_info_uncalibrated"):
        cv.camera_info_to_model(msg)
    msg = cv.camera_model_to_info(cam, 5, "cam")
    msg.distortion_model = "no_such_model"
    with pytest.raises(InputRejected, match="camera_info_invalid"):
        cv.camera_info_to_model(msg)


def _rotvec_G(alpha_a, alpha_b) -> np.ndarray:
    """Rotation vector, in G, of R_GB(b) R_GB(a)^T: the world-frame rotation from a to b."""
    R_a, R_b = euler_to_D(alpha_a).T, euler_to_D(alpha_b).T
    return Rotation.from_matrix(R_b @ R_a.T).as_rotvec()


@pytest.mark.parametrize("seed", range(5))
def test_attitude_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    alpha = rng.uniform([-1.0, -1.2, -3.0], [1.0, 1.2, 3.0])
    J = cv.attitude_rotvec_jacobian(alpha)
    h = 1e-6
    J_num = np.column_stack([(_rotvec_G(alpha, alpha + h * e) - _rotvec_G(alpha, alpha - h * e))
                             / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(J, J_num, atol=1e-8)


def _close_in_sigmas(emp: np.ndarray, lin: np.ndarray, tol: float) -> None:
    """|emp - lin| <= tol * sigma_i sigma_j for every entry."""
    s = np.sqrt(np.diag(lin))
    assert np.all(np.abs(emp - lin) <= tol * np.outer(s, s) + 1e-15), (emp - lin) / np.outer(s, s)


def test_odometry_covariances_match_monte_carlo():
    """Draw state errors from P, push them through the exact maps (world rotation vector of the
    attitude, v_B = D v_G, omega = w - beta_g), compare the sample covariance with the linearised
    one."""
    rng = np.random.default_rng(7)
    x = np.zeros(N_STATE)
    x[POS], x[VEL], x[ATT] = [1.0, 2.0, 1.5], [0.5, -0.2, 0.1], [0.3, -0.4, 2.0]
    A = rng.normal(size=(N_STATE, N_STATE)) * 1e-3
    P = A @ A.T + np.eye(N_STATE) * 1e-6
    pose_cov, twist_cov, v_B = cv.odometry_covariances(x, P, gyro_var=0.0)
    n = 20_000
    d = rng.multivariate_normal(np.zeros(N_STATE), P, size=n)
    R_a = euler_to_D(x[ATT]).T
    R_b = np.array([euler_to_D(x[ATT] + di[ATT]).T for di in d])
    rv = Rotation.from_matrix(R_b @ R_a.T).as_rotvec()
    _close_in_sigmas(np.cov(np.column_stack((d[:, POS], rv)).T), pose_cov, 0.05)
    np.testing.assert_allclose(v_B, euler_to_D(x[ATT]) @ x[VEL])
    vB = np.einsum("nji,nj->ni", R_b, x[VEL] + d[:, VEL])          # D = R^T
    _close_in_sigmas(np.cov(np.column_stack((vB, -d[:, BIAS_GYR])).T), twist_cov, 0.05)


def test_twist_jacobian_exact_against_finite_differences():
    x = np.zeros(N_STATE)
    x[VEL], x[ATT] = [0.7, -0.3, 0.2], [0.2, 0.5, -1.0]
    h = 1e-6
    cols = []
    for k in range(N_STATE):
        e = np.zeros(N_STATE)
        e[k] = h
        f = lambda y: np.r_[euler_to_D(y[ATT]) @ y[VEL], -y[BIAS_GYR]]  # noqa: E731
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    J = np.column_stack(cols)
    for k in range(N_STATE):         # unit variance on one state at a time
        P = np.zeros((N_STATE, N_STATE))
        P[k, k] = 1.0
        _, twist_cov, _ = cv.odometry_covariances(x, P)
        np.testing.assert_allclose(twist_cov, np.outer(J[:, k], J[:, k]), atol=1e-8)


def test_state_to_odometry_fields_and_record_round_trip():
    x = np.zeros(N_STATE)
    x[POS], x[VEL], x[ATT] = [1.0, -2.0, 1.5], [0.4, 0.1, 0.0], [0.1, -0.2, 0.7]
    P = np.eye(N_STATE) * 1e-4
    msg = cv.state_to_odometry(123_456_789_000, x, P, [0.01, 0.02, 0.03], "map", "base_link", 1e-6)
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "base_link")
    rec = cv.odometry_to_record(msg)
    assert rec.stamp_ns == 123_456_789_000
    np.testing.assert_allclose(rec.r_G, x[POS])
    np.testing.assert_allclose(rec.quat_xyzw, euler_to_quat_xyzw(x[ATT]))
    # the quaternion rotates body vectors into G: q * e_x = first column of D^T
    R = Rotation.from_quat(rec.quat_xyzw).as_matrix()
    np.testing.assert_allclose(R, euler_to_D(x[ATT]).T, atol=1e-12)
    np.testing.assert_allclose(rec.v_B, euler_to_D(x[ATT]) @ x[VEL])
    np.testing.assert_allclose(rec.omega_B, [0.01, 0.02, 0.03])
    assert np.allclose(rec.pose_cov, rec.pose_cov.T) and np.all(np.linalg.eigvalsh(rec.pose_cov) > 0)
    assert rec.twist_cov[3, 3] == pytest.approx(1e-4 + 1e-6)


def test_output_values_refuse_non_finite():
    class Out:
        stamp_ns, x, P, omega_B, gyro_var = 1, np.zeros(N_STATE), np.eye(N_STATE), np.zeros(3), 0.0
    ok = Out()
    assert cv.output_values(ok) is not None
    bad = Out()
    bad.P = np.eye(N_STATE)
    bad.P[7, 7] = math.nan
    assert cv.output_values(bad) is None
    inf = Out()
    inf.omega_B = np.array([0.0, math.inf, 0.0])
    assert cv.output_values(inf) is None


def test_transform_markers_diagnostics_builders():
    tf = cv.transform_stamped(5, [1, 2, 3], [0, 0, 0, 1], "map", "base_link")
    assert (tf.header.frame_id, tf.child_frame_id, tf.transform.translation.z) == ("map", "base_link", 3.0)
    assert tf.transform.rotation.w == 1.0
    positions = {0: [0.0, 0.0, 0.0], 1: [1.0, 0.0, 0.0], 2: [2.0, 0.0, 0.0]}
    ma = cv.marker_array(5, "map", positions, 0.2, seen_ids=[0, 1, 7], used_ids=[1])
    by_ns = {m.ns: m for m in ma.markers}
    assert len(by_ns["map"].points) == 3 and len(by_ns["seen"].points) == 2
    assert len(by_ns["used"].points) == 1 and by_ns["used"].points[0].x == 1.0
    d = cv.diagnostic_array(5, "fiducial_ins: estimator", "fiducial_ins", 1, "no markers",
                            {"a": 1, "b": 0.5, "c": math.inf})
    st = d.status[0]
    assert st.level == b"\x01" and st.message == "no markers"
    assert {kv.key: kv.value for kv in st.values} == {"a": "1", "b": "0.5", "c": "nan"}


def test_set_pose_conversion_and_covariance_inverse():
    from geometry_msgs.msg import PoseWithCovarianceStamped

    alpha = np.array([0.2, -0.3, 1.0])
    q = euler_to_quat_xyzw(alpha)
    m = PoseWithCovarianceStamped()
    m.header.stamp = cv.ns_to_stamp(2_000_000_000)
    m.pose.pose.position.x, m.pose.pose.position.y = 1.0, 2.0
    o = m.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    C_euler = np.diag([1e-2, 2e-2, 3e-2, 1e-3, 2e-3, 3e-3])
    T = np.eye(6)
    T[3:, 3:] = cv.attitude_rotvec_jacobian(alpha)
    m.pose.covariance = (T @ C_euler @ T.T).ravel()
    t, r, qq, cov = cv.pose_with_covariance_to_plain(m, t0_ns=1_000_000_000)
    assert t == pytest.approx(1.0)
    np.testing.assert_allclose(r, [1, 2, 0])
    np.testing.assert_allclose(cv.pose_covariance_to_euler(alpha, cov), C_euler, atol=1e-12)
    o.x = math.nan
    with pytest.raises(InputRejected, match="set_pose_non_finite"):
        cv.pose_with_covariance_to_plain(m)


def test_compiled_odometry_values_equal_the_same_code_run_in_python():
    if cv._FILL_ODOMETRY is cv._fill_odometry:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(4)
    for _ in range(50):
        x = rng.normal(size=N_STATE)
        A = rng.normal(size=(N_STATE, N_STATE)) * 1e-2
        P = A @ A.T
        w = rng.normal(size=3)
        ref = np.empty(85)
        cv._fill_odometry(x, P, w, 1e-6, cv._ODOM_J, ref)
        np.testing.assert_allclose(cv.odometry_values(x, P, w, 1e-6), ref, rtol=1e-12, atol=1e-18)


def test_the_odometry_kernel_is_compiled_for_the_calls_it_gets():
    """Loaded at import for the types odometry_values passes: no compile at the first sample."""
    if cv._FILL_ODOMETRY is cv._fill_odometry:
        pytest.skip("numba is not installed")
    n = len(cv._FILL_ODOMETRY.signatures)
    x = np.zeros(N_STATE)
    cv.odometry_values(x, np.eye(N_STATE), x[12:15] - np.ones(3), 1e-6)
    cv.odometry_values(list(x), np.eye(N_STATE).tolist(), [0.0, 0.1, 0.2])
    assert len(cv._FILL_ODOMETRY.signatures) == n
