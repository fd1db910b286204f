"""Pose from one image's markers: accurate, and its covariance reflects the geometry."""
import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.initialization import initial_state, pose_from_markers
from fiducial_ins_ros.core.measurements import MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.state import N_STATE
from fiducial_ins_ros.sim.fiducials import MarkerNoiseModel

CFG = EstimatorConfig.from_params({"camera.position_in_body": [0.05, 0.0, -0.03]})


def frame(x, r_G, rng, noise=MarkerNoiseModel()):
    y = h_markers(x, r_G, CFG.D_CB, CFG.r_B_CB)
    obs = []
    for i, (yi, ri) in enumerate(zip(y, r_G)):
        R = noise.covariance(yi)
        obs.append(MarkerObservation(i, yi + np.linalg.cholesky(R) @ rng.standard_normal(3), R, ri))
    return MarkerFrame(0.0, tuple(obs))


def truth(rng):
    x = np.zeros(N_STATE)
    x[0:3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.0, 2.0)]
    x[6:9] = [rng.normal(0, 0.2), rng.normal(0, 0.2), rng.uniform(-3, 3)]
    return x


def test_pose_error_is_consistent_with_its_covariance():
    rng = np.random.default_rng(5)
    nees = []
    for _ in range(300):
        x = truth(rng)
        r_G = np.c_[x[0:2] + rng.uniform(-1.2, 1.2, (6, 2)), np.zeros(6)]
        fix = pose_from_markers(frame(x, r_G, rng), CFG)
        assert fix is not None and fix.n_markers == 6
        e = np.r_[fix.r_G_BG - x[0:3], (fix.alpha - x[6:9] + np.pi) % (2 * np.pi) - np.pi]
        nees.append(e @ np.linalg.solve(fix.cov, e))
    # 6 dof; mean of 300 chi2(6) is 6 +- 0.4 (2 sigma)
    assert 5.4 < np.mean(nees) < 6.6


def test_collinear_or_too_few_markers_give_no_fix():
    rng = np.random.default_rng(1)
    x = truth(rng)
    line = np.c_[np.linspace(-1, 1, 5), np.zeros(5), np.zeros(5)]
    assert pose_from_markers(frame(x, line, rng), CFG) is None
    two = np.array([[0.0, 0.0, 0.0], [0.5, 0.3, 0.0]])
    assert pose_from_markers(frame(x, two, rng), CFG) is None


def test_fewer_or_farther_markers_give_larger_covariance():
    rng = np.random.default_rng(2)
    x = truth(rng)
    near = np.c_[x[0:2] + rng.uniform(-0.6, 0.6, (8, 2)), np.zeros(8)]
    few = near[:3]
    a = pose_from_markers(frame(x, near, rng), CFG)
    b = pose_from_markers(frame(x, few, rng), CFG)
    assert np.trace(b.cov[:3, :3]) > np.trace(a.cov[:3, :3])


def test_initial_state_takes_the_pose_block_from_the_fix():
    rng = np.random.default_rng(3)
    x = truth(rng)
    r_G = np.c_[x[0:2] + rng.uniform(-1, 1, (5, 2)), np.zeros(5)]
    fix = pose_from_markers(frame(x, r_G, rng), CFG)
    x0, P0 = initial_state(fix, CFG)
    pose = np.r_[0:3, 6:9]
    np.testing.assert_allclose(P0[np.ix_(pose, pose)], fix.cov)
    assert x0[3:6] == pytest.approx(np.zeros(3))
    np.testing.assert_allclose(np.diag(P0)[9:15], CFG.initial_sigmas[9:15] ** 2)


def test_a_wrong_map_entry_is_dropped_from_the_fix():
    rng = np.random.default_rng(9)
    x = truth(rng)
    r_G = np.c_[x[0:2] + rng.uniform(-1.2, 1.2, (7, 2)), np.zeros(7)]
    f = frame(x, r_G, rng)
    obs = list(f.observations)
    o = obs[3]
    obs[3] = MarkerObservation(o.marker_id, o.r_C_iC, o.R_C, o.r_G_iG + [0.5, 0.0, 0.0])
    fix = pose_from_markers(MarkerFrame(0.0, tuple(obs)), CFG)
    assert fix is not None and fix.rejected_ids == (3,) and fix.n_markers == 6
    assert np.linalg.norm(fix.r_G_BG - x[0:3]) < 0.01


def test_a_slow_turn_is_not_taken_for_a_still_imu_but_a_vibrating_still_one_is():
    """The still test's drift check (STILL_DRIFT_CHI2): the simulator's figure-eight between 1
    and 2 s passes the spread and mean tests (its turn would become a 0.1 rad/s 'bias');
    realistic-profile IMUs standing still, with their vibration, pass it in every 1 s window."""
    from fiducial_ins_ros.core.initialization import still_window
    from fiducial_ins_ros.sim.imu import ImuNoiseModel, simulate_imu
    from fiducial_ins_ros.sim.profiles import get_profile
    from fiducial_ins_ros.sim.trajectory import make_trajectory
    from fiducial_ins_ros.vision.camera import CameraModel

    g = 9.80665
    moving = simulate_imu(make_trajectory("figure8"), 2.0, 200.0, ImuNoiseModel(), seed=0)
    k = (moving.t >= 1.0) & (moving.t < 2.0)
    w = moving.gyro[k]
    assert w.std(axis=0, ddof=1).max() < 0.1 and 0.05 < np.linalg.norm(w.mean(axis=0)) < 0.2
    assert still_window(moving.t[k], w, moving.accel[k], g, 0.1, 0.3,
                        max_drift_chi2=np.inf) is not None        # what the old test said
    assert still_window(moving.t[k], w, moving.accel[k], g, 0.1, 0.3) is None
    still = make_trajectory("figure8", still_s=10.0)
    for seed in range(4):
        noise = get_profile("realistic").draw(seed, CameraModel.from_fov()).imu_noise
        imu = simulate_imu(still, 10.0, 200.0, noise, seed=seed)
        for t0 in np.arange(0.0, 9.0, 0.5):
            k = (imu.t >= t0) & (imu.t < t0 + 1.0)
            # spread bounds opened: their vibration (0.5 m/s^2) is above the default's 0.3; only
            # the mean and drift tests decide here
            assert still_window(imu.t[k], imu.gyro[k], imu.accel[k], g, 1.0, 3.0) is not None, \
                (seed, t0)
