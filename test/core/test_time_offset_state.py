"""The camera-IMU time offset as a state (core/time_offset.py): its Jacobian columns against
finite differences along a rotation, the considered (Schmidt) gain, the augmented state's
bookkeeping through predict, snapshot and restart, and the estimate on a late camera."""
import math
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.corners import corner_rates, linearize_corners
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.rotations import D_to_euler, euler_to_D, rotvec_to_frame_rotation
from fiducial_ins_ros.core.state import ATT, N_STATE, POS
from fiducial_ins_ros.core.time_offset import TimeOffset, augmented, point_rates, split
from fiducial_ins_ros.core.update_kernel import gain_step
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate

CFG = EstimatorConfig.default()


def rotated(x, omega_B, dt):
    """x after the body turned at omega_B for dt, standing still: D+ = exp(-[omega dt x]) D."""
    y = x.copy()
    y[ATT] = D_to_euler(rotvec_to_frame_rotation(*(np.asarray(omega_B) * dt)) @ euler_to_D(x[ATT]))
    return y


@pytest.fixture
def state():
    rng = np.random.default_rng(3)
    x = np.zeros(N_STATE)
    x[POS] = [0.2, -0.1, 1.4]
    x[ATT] = [0.1, -0.05, 0.7]
    return x, rng.uniform(-0.6, 0.6, 3)


def test_the_point_column_is_the_rate_of_the_prediction_along_a_rotation(state):
    x, omega = state
    p_G = np.array([[0.3, 0.2, 0.0], [-0.4, 0.1, 0.0], [0.0, -0.5, 0.1]])
    dt = 1e-6
    fd = (h_markers(rotated(x, omega, dt), p_G, CFG.D_CB, CFG.r_B_CB)
          - h_markers(rotated(x, omega, -dt), p_G, CFG.D_CB, CFG.r_B_CB)) / (2 * dt)
    assert np.allclose(point_rates(x, p_G, CFG.D_CB, omega), fd, rtol=1e-6, atol=1e-9)


def test_the_corner_column_is_the_rate_of_the_projected_corners(state):
    x, omega = state
    r_G = np.array([[0.1, 0.0, 0.0], [-0.3, 0.2, 0.0]])
    R_GM = np.stack([np.eye(3)] * 2)
    size = np.array([0.16, 0.1])
    dt = 1e-6
    def h(y):
        return linearize_corners(y, r_G, R_GM, size, CFG.D_CB, CFG.r_B_CB)[0]
    fd = (h(rotated(x, omega, dt)) - h(rotated(x, omega, -dt))) / (2 * dt)
    got = corner_rates(x, r_G, R_GM, size, CFG.D_CB, CFG.r_B_CB, omega)
    assert got.shape == (2, 8) and np.allclose(got, fd, rtol=1e-6, atol=1e-8)


def test_a_considered_state_does_not_move_and_keeps_the_joseph_covariance():
    rng = np.random.default_rng(1)
    n, m = 5, 3
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    H = rng.standard_normal((m, n))
    R = np.eye(m) * 0.3
    x, nu = rng.standard_normal(n), rng.standard_normal(m)
    HP = H @ P
    step = gain_step(x, P, H, HP, HP @ H.T + R, nu, n - 1)    # the last state considered
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    K[n - 1] = 0.0
    I_KH = np.eye(n) - K @ H
    assert step.ok and step.x[n - 1] == x[n - 1]
    assert np.allclose(step.x, x + K @ nu)
    assert np.allclose(step.P, I_KH @ P @ I_KH.T + K @ R @ K.T)
    assert step.P[n - 1, n - 1] == pytest.approx(P[n - 1, n - 1])


def test_augmented_and_split_are_inverse():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(N_STATE)
    A = rng.standard_normal((N_STATE, N_STATE))
    td = TimeOffset(-0.01, 4e-4, rng.standard_normal(N_STATE), 3.0)
    xa, Pa = augmented(x, A @ A.T, td)
    assert xa.shape == (16,) and Pa.shape == (16, 16) and np.allclose(Pa, Pa.T)
    x2, P2, td2 = split(xa, Pa, td)
    assert np.array_equal(x2, x) and np.allclose(P2, A @ A.T)
    assert td2.mean == td.mean and td2.var == td.var and np.array_equal(td2.cross, td.cross)
    assert td2.free_from == 3.0


def test_the_filter_carries_the_offset_through_predict_snapshot_and_restart():
    cfg = replace(CFG, camera_estimate_time_offset=True, camera_time_offset=-0.01,
                  camera_time_offset_sigma=0.02, camera_time_offset_hold=1.5)
    ekf = Ekf(cfg)
    x0 = np.zeros(N_STATE)
    x0[POS] = [0.0, 0.0, 1.5]
    ekf.initialize(1.0, x0)
    td = ekf.time_offset
    assert td.mean == -0.01 and td.var == pytest.approx(4e-4) and td.free_from == 2.5
    assert not td.cross.any()
    snap = ekf.snapshot()
    ekf.time_offset = td._replace(cross=np.ones(N_STATE))     # as an update would leave it
    for k in range(1, 11):                                     # turning and accelerating
        ekf.predict(ImuSample(1.0 + 0.005 * k, np.array([0.5, 0.0, 9.81]),
                              np.array([0.0, 0.3, 0.2])))
    assert ekf.time_offset.mean == -0.01 and not np.allclose(ekf.time_offset.cross, 1.0)
    assert np.all(np.isfinite(ekf.time_offset.cross))
    ekf.restore(snap)
    assert ekf.time_offset is td
    ekf.time_offset = td._replace(mean=-0.02, var=1e-6)        # learnt before a recovery
    ekf.initialize(5.0, x0)
    assert ekf.time_offset.mean == -0.02 and ekf.time_offset.var == 1e-6
    assert ekf.time_offset.free_from == 6.5 and not ekf.time_offset.cross.any()
    ekf.reset()
    assert ekf.time_offset is None
    assert Ekf(CFG).time_offset is None                        # off by default


@pytest.fixture(scope="module")
def late_aggressive():
    run = simulate(ScenarioConfig(trajectory="aggressive", duration=8.0, seed=2,
                                  profile="realistic", camera_delay=0.02))
    cfg = replace(run.estimator, camera_estimate_time_offset=True)
    est = FusionEstimator(cfg)
    log = []
    est.on_frame_update = lambda fu: log.append((fu.t, est.ekf.time_offset))
    rec = run_filter(replace(run, estimator=cfg), est)
    return rec, log


def test_a_camera_stamped_20_ms_late_is_estimated_in_aggressive_flight(late_aggressive):
    """Realistic profile, defaults plus camera.estimate_time_offset: the estimate holds its
    prior through the hold, then moves to the truth (-20 ms) within a few seconds: measured -20.5 ms +- 0.4 ms after 8 s; consistent with its sigma."""
    rec, log = late_aggressive
    held = [td for t, td in log if t < td.free_from]
    assert held and all(td.mean == 0.0 for td in held)
    t_end, td = log[-1]
    err = td.mean + 0.02
    assert abs(err) < 1.5e-3 and abs(err) < 3.0 * math.sqrt(td.var), (td.mean, math.sqrt(td.var))
    after_5s = [td for t, td in log if t > 5.0]
    assert all(abs(td.mean + 0.02) < 2e-3 for td in after_5s)
    # the frames it applied after converging are where the camera saw them (9 mm measured)
    e = rec.error[rec.t > 5.0, 0:3]
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.015
