"""Process and measurement models (8), (9): Jacobians against finite differences; propagation."""
import numpy as np
import pytest

from filter_reference import D1, D3, G_matrix, Q_c, discretize, drift, h_marker, process_noise_c
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.model import (F_matrix, H_markers, h_markers,
                                         half_process_noise, propagate_mean, transition_matrix)
from fiducial_ins_ros.core.rotations import euler_to_D
from fiducial_ins_ros.core.state import ATT, BIAS_ACC, BIAS_GYR, N_STATE, POS, VEL
from fiducial_ins_ros.sim.imu import ImuNoiseModel, simulate_imu
from fiducial_ins_ros.sim.trajectory import figure_eight

RNG = np.random.default_rng(7)


def random_state():
    x = RNG.normal(size=N_STATE)
    x[ATT] = RNG.uniform(-np.pi, np.pi, 3)
    x[7] = RNG.uniform(-1.3, 1.3)
    x[BIAS_ACC] *= 0.1
    x[BIAS_GYR] *= 0.01
    return x


def rel_err(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


@pytest.mark.parametrize("trial", range(25))
def test_F_against_central_differences(trial):
    x, u = random_state(), RNG.normal(size=6) * [3, 3, 3, 1, 1, 1]
    num = np.zeros((N_STATE, N_STATE))
    for k in range(N_STATE):
        e = np.zeros(N_STATE)
        e[k] = 1e-6
        num[:, k] = (drift(x + e, u, 9.81) - drift(x - e, u, 9.81)) / 2e-6
    assert rel_err(F_matrix(x, u), num) < 1e-6


@pytest.mark.parametrize("trial", range(25))
def test_H_against_central_differences(trial):
    x = random_state()
    r_G = RNG.normal(size=3) * 3
    D_CB, r_B_CB = D1(np.pi) @ D3(RNG.uniform(-3, 3)), RNG.normal(size=3) * 0.1
    num = np.zeros((3, N_STATE))
    for k in range(N_STATE):
        e = np.zeros(N_STATE)
        e[k] = 1e-6
        num[:, k] = (h_marker(x + e, r_G, D_CB, r_B_CB) - h_marker(x - e, r_G, D_CB, r_B_CB)) / 2e-6
    assert rel_err(H_markers(x, r_G, D_CB), num) < 1e-6
    # only the position and attitude blocks are nonzero
    H = H_markers(x, r_G, D_CB)
    assert not H[:, VEL].any() and not H[:, BIAS_ACC].any() and not H[:, BIAS_GYR].any()


def test_h_is_the_seed_equation_9_and_stacks():
    x = random_state()
    D_CB, r_B_CB = D1(np.pi), np.array([0.05, 0.0, -0.02])
    r_G = RNG.normal(size=(5, 3))
    want = [D_CB @ (euler_to_D(x[ATT]) @ (r - x[POS]) - r_B_CB) for r in r_G]
    np.testing.assert_allclose(h_markers(x, r_G, D_CB, r_B_CB), want, atol=1e-14)
    H = H_markers(x, r_G, D_CB)
    for i in range(5):
        np.testing.assert_allclose(H[3 * i:3 * i + 3], H_markers(x, r_G[i], D_CB), atol=1e-14)


def test_filter_process_noise_is_G_Q_Gt():
    cfg = EstimatorConfig.default()
    ekf = Ekf(cfg)
    for _ in range(10):
        x = random_state()
        want = process_noise_c(x, Q_c(cfg))
        np.testing.assert_allclose(2 * half_process_noise(ekf._Qc_const, x, ekf._q_gyr, 1.0), want,
                                   rtol=1e-12, atol=1e-15 * np.abs(want).max())
    assert G_matrix(x).shape == (15, 12)


def test_discretisation_is_second_order():
    x, u = random_state(), RNG.normal(size=6)
    F = F_matrix(x, u)
    from scipy.linalg import expm
    for dt in (1e-2, 5e-3):
        Phi, _ = discretize(F, np.eye(N_STATE), dt)
        np.testing.assert_allclose(Phi, transition_matrix(F, dt), atol=1e-15)
        # local error O(dt^3)
        assert np.abs(Phi - expm(F * dt)).max() < 10 * (np.abs(F).max() * dt) ** 3


def test_noise_free_propagation_of_the_figure_eight_drifts_under_1mm_in_10s():
    traj = figure_eight()
    imu = simulate_imu(traj, 10.0, 200.0, ImuNoiseModel().scaled(0.0), seed=0)
    x = imu.true_state(0)
    u_prev = np.r_[imu.accel[0], imu.gyro[0]]
    for k in range(1, len(imu)):
        u = np.r_[imu.accel[k], imu.gyro[k]]
        x = propagate_mean(x, u_prev, u, float(imu.t[k] - imu.t[k - 1]), 9.80665)
        u_prev = u
    truth = imu.true_state(len(imu) - 1)
    assert np.linalg.norm(x[POS] - truth[POS]) < 1e-3
    assert np.linalg.norm(x[VEL] - truth[VEL]) < 1e-3
    assert np.abs(x[ATT] - truth[ATT]).max() < 1e-5
