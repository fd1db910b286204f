"""The camera-IMU time offset as a state (core/time_offset.py): its Jacobian columns against
finite differences along a rotation, the considered (Schmidt) gain, the augmented state's
bookkeeping through predict, snapshot and restart, the estimate on a late camera, and what the
recovery monitor and the adaptation judge a frame by when t_d is estimated."""
import math
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.corners import corner_rates, linearize_corners
from fiducial_ins_ros.core.ekf import Ekf, position_innovations
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.rotations import D_to_euler, euler_to_D, rotvec_to_frame_rotation
from fiducial_ins_ros.core.state import ATT, N_STATE, POS, VEL
from fiducial_ins_ros.core.time_offset import (TimeOffset, augmented, point_rates, split,
                                               translation_rate)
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


def test_the_translation_rate_is_the_corners_motion_along_the_velocity(state):
    """The translation's part of the rate (considered, not in t_d's column): the corners' image
    rate from ``-D^{C/B} D v`` equals finite differences of the body moved along v."""
    x, _ = state
    x = x.copy()
    x[VEL] = [0.8, -0.4, 0.3]
    r_G = np.array([[0.1, 0.0, 0.0], [-0.3, 0.2, 0.0]])
    R_GM = np.stack([np.eye(3)] * 2)
    size = np.array([0.16, 0.1])
    dt = 1e-6

    def h(d):
        y = x.copy()
        y[POS] = x[POS] + d * x[VEL]
        return linearize_corners(y, r_G, R_GM, size, CFG.D_CB, CFG.r_B_CB)[0]
    fd = (h(dt) - h(-dt)) / (2 * dt)
    v_rate = translation_rate(x, CFG.D_CB)
    got = corner_rates(x, r_G, R_GM, size, CFG.D_CB, CFG.r_B_CB, None, v_rate)
    assert np.allclose(got, fd, rtol=1e-6, atol=1e-6)
    p_G = np.array([[0.3, 0.2, 0.0]])
    fd_p = (h_markers(np.r_[x[POS] + dt * x[VEL], x[3:]], p_G, CFG.D_CB, CFG.r_B_CB)
            - h_markers(np.r_[x[POS] - dt * x[VEL], x[3:]], p_G, CFG.D_CB, CFG.r_B_CB)) / (2 * dt)
    assert np.allclose(v_rate, fd_p[0], rtol=1e-6, atol=1e-9)


def test_an_uncertain_t_d_counts_in_s_through_the_velocity():
    """A marker's S with t_d estimated holds ``q var(t_d) r r^T``, r the translation's rate, q
    the image's markers: the position error v (t_d - s) along the velocity (18 mm here, at 3.6
    m/s and 5 ms), common to the q markers (each block q times, so that together they carry
    the information one common error leaves)."""
    ekf, frame = _turning_filter()
    ekf.x = ekf.x.copy()
    ekf.x[VEL] = [3.0, -2.0, 0.5]
    x, P, td = ekf.x, ekf.P, ekf.time_offset
    motion = ekf.motion(frame, TURN)
    r = translation_rate(x, ekf.config.D_CB)
    assert np.allclose(motion.v_rate, r) and motion.var == td.var
    assert motion.markers == len(frame.observations) == 4
    fu = ekf.update(frame, TURN)
    cfg = ekf.config
    _, S0, _ = position_innovations(*augmented(x, P, td), frame.observations, cfg.D_CB,
                                    cfg.r_B_CB, motion._replace(var=0.0))
    for j, res in enumerate(fu.results):
        np.testing.assert_allclose(res.S - S0[j], 4 * td.var * np.outer(r, r), rtol=1e-9,
                                   atol=1e-15)
    assert math.sqrt(td.var) * np.linalg.norm(r) > 0.015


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


# ---- what watches the update (recovery monitor, adaptation) judges it with t_d --------------

TURN = np.array([0.4, -0.3, 3.0])             # rad/s: a fast turn, t_d's column is large
P_G = np.array([[0.3, 0.2, 0.0], [-0.4, 0.1, 0.0], [0.0, -0.5, 0.1], [0.6, -0.3, 0.0]])


def _turning_filter():
    """An Ekf with t_d estimated, its navigation state well known (mm, mrad), that has turned
    at TURN for 0.1 s, with t_d at a sigma of 5 ms and correlated with yaw and the yaw rate's
    bias (as updates leave it); and a frame of four markers there, its stamp moved by
    s = -4 ms while t_d's estimate is -10 ms."""
    cfg = replace(CFG, camera_estimate_time_offset=True, camera_time_offset=-0.01,
                  camera_time_offset_hold=0.0, update_measurement="position")
    ekf = Ekf(cfg)
    x0 = np.zeros(N_STATE)
    x0[POS], x0[ATT] = [0.2, -0.1, 1.4], [0.1, -0.05, 0.7]
    sig = np.r_[[1e-3] * 3, [1e-2] * 3, [1e-3] * 3, [1e-2] * 3, [1e-3] * 3]
    ekf.initialize(0.0, x0, np.diag(sig ** 2))
    cross = np.zeros(N_STATE)
    cross[[ATT.start + 2, N_STATE - 1]] = 0.3 * 5e-3 * sig[[ATT.start + 2, N_STATE - 1]]
    ekf.time_offset = ekf.time_offset._replace(var=5e-3 ** 2, cross=cross)
    for k in range(1, 21):
        ekf.predict(ImuSample(0.005 * k, np.array([0.0, 0.0, 9.81]), TURN))
    y = (h_markers(ekf.x, P_G, cfg.D_CB, cfg.r_B_CB)
         + np.random.default_rng(5).normal(0.0, 1e-3, (len(P_G), 3)))
    return ekf, MarkerFrame(ekf.t, tuple(MarkerObservation(i, y[i], np.eye(3) * 1e-6, P_G[i])
                                         for i in range(len(P_G))), -0.004)


def test_the_watchers_s_is_the_s_the_update_gated_each_marker_with():
    """position_innovations on the augmented prior with the update's motion gives measurement
    (7)'s nu and S exactly as Ekf.update computed them (t_d's column in H, its variance and cross
    covariance in P, the innovation shifted by t_d - s); on the 15 states alone S is an order
    of magnitude too small along the motion (the bug: false divergence for the monitor)."""
    ekf, frame = _turning_filter()
    x, P, td = ekf.x, ekf.P, ekf.time_offset
    motion = ekf.motion(frame, TURN)
    fu = ekf.update(frame, TURN)
    cfg = ekf.config
    nu, S, H = position_innovations(*augmented(x, P, td), frame.observations, cfg.D_CB,
                                    cfg.r_B_CB, motion)
    assert H.shape == (len(P_G), 3, N_STATE + 1)
    assert len(fu.results) == len(P_G) and all(r.dof == 3 for r in fu.results)
    for j, r in enumerate(fu.results):
        np.testing.assert_allclose(S[j], r.S, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(nu[j], r.innovation, rtol=1e-9, atol=1e-12)
    _, S15, _ = position_innovations(x, P, frame.observations, cfg.D_CB, cfg.r_B_CB)
    ratio = max(float(np.max(np.linalg.eigvals(np.linalg.solve(a, b)).real))
                for a, b in zip(S15, S))
    assert ratio > 10.0, ratio                   # 13 here: one axis of S 13x too small
    with pytest.raises(ValueError):              # t_d appended without its motion
        position_innovations(*augmented(x, P, td), frame.observations, cfg.D_CB, cfg.r_B_CB)


class _RecordingMonitor:
    """Stands in for the recovery monitor: records what the policy hands it, asks nothing."""

    def __init__(self):
        self.calls = []

    def check(self, frame, fu, prior=None, innovations=None):
        self.calls.append((fu, prior, innovations))

    def reset(self):
        pass


def test_the_estimator_hands_its_watchers_the_update_s_with_t_d():
    """Through FusionEstimator (the wiring: t_d's prior and the motion recorded beside x, P in
    _apply_frame): on a 20 ms late camera in aggressive flight, with the adaptation on (so that
    measurement (7)'s innovations are computed for every frame of two or more markers), the
    monitor and the adaptation get for every accepted marker the nu and S its update had, and a
    16-state prior. Before the fix they got the 15-state S."""
    run = simulate(ScenarioConfig(trajectory="aggressive", duration=3.0, seed=4,
                                  camera_delay=0.02))
    cfg = replace(run.estimator, camera_estimate_time_offset=True, adapt_process_noise=True,
                  update_measurement="position")
    est = FusionEstimator(cfg)
    est.policy.recovery = monitor = _RecordingMonitor()
    run_filter(replace(run, estimator=cfg), est)
    judged = [(fu, prior, inn) for fu, prior, inn in monitor.calls if inn is not None]
    assert len(judged) > 60
    for fu, prior, (nu, S, H) in judged:
        accepted = [r for r in fu.results if r.accepted]
        assert prior[0].shape == (N_STATE + 1,) and H.shape[2] == N_STATE + 1
        for j, r in enumerate(accepted):
            np.testing.assert_allclose(S[j], r.S, rtol=1e-9, atol=1e-15)
            np.testing.assert_allclose(nu[j], r.innovation, rtol=1e-9, atol=1e-12)
