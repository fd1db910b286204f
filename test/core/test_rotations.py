"""Rotations: the seed's D1-D3, D(alpha), A(alpha) of (1), quaternions, rotation-vector Jacobians."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from filter_reference import D1, D2, D3
from fiducial_ins_ros.core.rotations import (A_entries, A_matrix, A_partial_entries, D_to_euler, euler_partials,
                                             euler_to_D, euler_to_quat_xyzw,
                                             matrix_from_quat,
                                             quat_from_matrix, quat_xyzw_to_euler,
                                             rotvec_G_from_euler_jacobian,
                                             rotvec_to_frame_rotation, skew)

RNG = np.random.default_rng(20261213)


def random_alphas(n=50):
    a = RNG.uniform(-np.pi, np.pi, (n, 3))
    a[:, 1] = RNG.uniform(-1.4, 1.4, n)
    return a


def test_elementary_rotations_match_the_seed():
    c, s = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(D1(0.3), [[1, 0, 0], [0, c, s], [0, -s, c]])
    np.testing.assert_allclose(D2(0.3), [[c, 0, -s], [0, 1, 0], [s, 0, c]])
    np.testing.assert_allclose(D3(0.3), [[c, s, 0], [-s, c, 0], [0, 0, 1]])


@pytest.mark.parametrize("alpha", random_alphas())
def test_D_is_D3_D2_D1_and_scipy_intrinsic_xyz(alpha):
    D = euler_to_D(alpha)
    np.testing.assert_allclose(D, D3(alpha[2]) @ D2(alpha[1]) @ D1(alpha[0]), atol=1e-14)
    np.testing.assert_allclose(D.T, Rotation.from_euler("XYZ", alpha).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(D @ D.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(D_to_euler(D), alpha, atol=1e-12)


def test_A_against_numerical_derivative_of_D():
    """d/dt D(alpha(t)) = -[omega x] D with alpha_dot = A(alpha) omega (seed (1))."""
    for alpha in random_alphas(30):
        omega = RNG.normal(size=3)
        alpha_dot = A_matrix(alpha) @ omega
        h = 1e-6
        dD = (euler_to_D(alpha + h * alpha_dot) - euler_to_D(alpha - h * alpha_dot)) / (2 * h)
        np.testing.assert_allclose(dD, -skew(omega) @ euler_to_D(alpha), atol=1e-8)


def test_euler_partials_against_finite_differences():
    for alpha in random_alphas(20):
        for k, dD in enumerate(euler_partials(alpha)):
            e = np.zeros(3)
            e[k] = 1e-6
            num = (euler_to_D(alpha + e) - euler_to_D(alpha - e)) / 2e-6
            np.testing.assert_allclose(dD, num, atol=1e-8)


def test_A_partials_against_finite_differences():
    """The partials F uses (at any cos(theta) passed in: unclamped here)."""
    for alpha in random_alphas(20):
        theta, psi = alpha[1], alpha[2]
        d_theta, d_psi = A_partial_entries(theta, psi, np.cos(theta))

        def A(t, p):
            return np.array(A_entries(t, p, np.cos(t))).reshape(3, 3)
        num_theta = (A(theta + 1e-6, psi) - A(theta - 1e-6, psi)) / 2e-6
        num_psi = (A(theta, psi + 1e-6) - A(theta, psi - 1e-6)) / 2e-6
        np.testing.assert_allclose(np.reshape(d_theta, (3, 3)), num_theta, atol=1e-6)
        np.testing.assert_allclose(np.reshape(d_psi, (3, 3)), num_psi, atol=1e-6)
        np.testing.assert_allclose(A(theta, psi), A_matrix(alpha), atol=1e-15)


def test_quaternions_rotate_body_into_ground_like_geometry_msgs():
    for alpha in random_alphas(30):
        q = euler_to_quat_xyzw(alpha)
        assert q[3] >= 0
        np.testing.assert_allclose(np.linalg.norm(q), 1.0)
        # scipy also uses (x, y, z, w) with active rotations: child -> parent
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), euler_to_D(alpha).T, atol=1e-12)
        np.testing.assert_allclose(matrix_from_quat(q), euler_to_D(alpha).T, atol=1e-12)
        np.testing.assert_allclose(quat_xyzw_to_euler(q), alpha, atol=1e-10)
        np.testing.assert_allclose(quat_from_matrix(matrix_from_quat(q)), q, atol=1e-12)


def test_quaternion_of_a_half_turn_and_the_default_downward_camera():
    np.testing.assert_allclose(matrix_from_quat([1, 0, 0, 0]), np.diag([1.0, -1, -1]))
    q = quat_from_matrix(D1(np.pi))          # w = 0: q and -q are the same rotation
    np.testing.assert_allclose(abs(q @ [1, 0, 0, 0]), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        matrix_from_quat([0, 0, 0, 0])
    with pytest.raises(ValueError):
        matrix_from_quat([np.nan, 0, 0, 1])


def test_gimbal_lock_extraction_is_finite_and_consistent():
    for theta in (np.pi / 2, -np.pi / 2):
        D = euler_to_D([0.4, theta, 0.0])
        a = D_to_euler(D)
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(euler_to_D(a), D, atol=1e-9)


def test_frame_rotation_matches_exponential_map():
    for _ in range(20):
        v = RNG.normal(size=3) * RNG.choice([1e-7, 1e-3, 0.5, 2.0])
        np.testing.assert_allclose(rotvec_to_frame_rotation(*v),
                                   Rotation.from_rotvec(v).as_matrix().T, atol=1e-13)


def test_rotation_vector_jacobians():
    for alpha in random_alphas(20):
        J = rotvec_G_from_euler_jacobian(alpha)
        R = euler_to_D(alpha).T
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1e-6
            d_theta = Rotation.from_matrix(euler_to_D(alpha + e).T @ R.T).as_rotvec() / 1e-6
            np.testing.assert_allclose(d_theta, J[:, k], atol=1e-5)
        # seed (1): d alpha = A(alpha) d theta_B, d theta_G = D^T d theta_B
        np.testing.assert_allclose(J @ A_matrix(alpha) @ euler_to_D(alpha), np.eye(3), atol=1e-10)
