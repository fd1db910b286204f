"""The marker-yaw measurement: zero at the truth for exact corners, the analytic Jacobian equal
to central differences, and untouched by the planar pose ambiguity."""
import numpy as np

from fiducial_ins_ros.core.initialization import mirrored_solution
from filter_reference import D1, yaw_residual
from fiducial_ins_ros.core.marker_yaw import yaw_measurements
from fiducial_ins_ros.core.measurements import MarkerObservation
from fiducial_ins_ros.core.rotations import euler_to_D
from fiducial_ins_ros.core.state import ATT, N_STATE, POS

RNG = np.random.default_rng(8)
D_CB = D1(np.pi)


def observation(x, r_G_i, R_GM, noise_rad=0.0):
    """The marker attitude R_CM a perfect (or rotated by noise) corner fit would give."""
    R_CM = D_CB @ euler_to_D(x[ATT]) @ R_GM
    if noise_rad:
        w = RNG.normal(0.0, noise_rad, 3)
        th = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
        R_CM = (np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K) @ R_CM
    r_C = D_CB @ (euler_to_D(x[ATT]) @ (r_G_i - x[POS]))
    return MarkerObservation(1, r_C, np.eye(3) * 1e-6, r_G_i, R_CM, R_GM, np.eye(6) * 1e-4)


def test_zero_at_the_truth_and_the_jacobian_is_the_derivative():
    for _ in range(20):
        x = np.zeros(N_STATE)
        x[POS] = RNG.normal(0, 1, 3) + [0, 0, 1.5]
        x[ATT] = RNG.normal(0, 0.3, 3)
        R_GM = euler_to_D(RNG.normal(0, 0.2, 3)).T
        o = observation(x, RNG.normal(0, 1, 3), R_GM, noise_rad=0.05)
        exact = observation(x, o.r_G_iG, R_GM)
        nu0, _, _ = yaw_measurements(x, [exact], D_CB)
        assert abs(nu0[0]) < 1e-12
        xl = x.copy()
        xl[ATT] += RNG.normal(0, 0.1, 3)            # linearise away from the truth
        nu, H, var = yaw_measurements(xl, [o], D_CB)
        assert np.isclose(nu[0], yaw_residual(xl[ATT], o, D_CB), atol=1e-12)
        num = np.zeros(3)
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-6
            num[k] = -(yaw_residual(xl[ATT] + d, o, D_CB) - yaw_residual(xl[ATT] - d, o, D_CB)) / 2e-6
        np.testing.assert_allclose(H[0, ATT], num, atol=1e-7)
        assert not H[0, :6].any() and not H[0, 9:].any() and var[0] > 0


def test_the_mirrored_planar_solution_gives_nearly_the_same_yaw():
    x = np.zeros(N_STATE)
    x[POS] = [0.0, 0.0, 2.0]
    r_G_i = np.array([0.8, 0.4, 0.0])             # seen obliquely, from 2 m
    o = observation(x, r_G_i, np.eye(3))
    flipped = mirrored_solution(o.R_CM, o.r_C_iC)
    tilt = np.degrees(np.arccos(np.clip(flipped[:, 2] @ o.R_CM[:, 2], -1, 1)))
    assert tilt > 20.0                             # a different tilt ...
    o2 = MarkerObservation(1, o.r_C_iC, o.R_C, r_G_i, flipped, o.R_GM, o.pose_cov)
    assert abs(yaw_residual(x[ATT], o2, D_CB)) < np.radians(1.0)   # ... nearly the same yaw
