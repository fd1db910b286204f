"""The EKF: stacked = sequential, gating, rejection of bad input, covariance health."""
import math

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.sim.profiles import matched_config
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.state import N_STATE, POS

RNG = np.random.default_rng(3)


def started(cfg=None, x0=None, P0=None):
    ekf = Ekf(cfg or EstimatorConfig.default())
    x = np.zeros(N_STATE)
    x[POS] = [0.2, -0.1, 1.5]
    x[6:9] = [0.05, -0.03, 0.4]
    ekf.initialize(0.0, x if x0 is None else x0, P0)
    return ekf


def frame_from(ekf_true_x, cfg, r_G, sigma=0.005, t=0.0, rng=RNG):
    y = h_markers(ekf_true_x, r_G, cfg.D_CB, cfg.r_B_CB)
    R = np.eye(3) * sigma ** 2
    return MarkerFrame(t, tuple(MarkerObservation(i, y[i] + rng.normal(0, sigma, 3), R, r_G[i])
                                for i in range(len(r_G))))


def test_stacked_and_sequential_updates_agree():
    cfg_s = EstimatorConfig.default()
    cfg_q = EstimatorConfig.from_params({"update.mode": "sequential"})
    for trial in range(5):
        x_true = np.zeros(N_STATE)
        x_true[POS] = RNG.normal(size=3) * 0.5 + [0, 0, 1.5]
        x_true[6:9] = RNG.normal(size=3) * 0.1
        r_G = np.c_[RNG.uniform(-1.5, 1.5, (6, 2)), np.zeros(6)]
        frame = frame_from(x_true, cfg_s, r_G, sigma=0.01)
        x0 = x_true + RNG.normal(size=N_STATE) * 0.01
        a, b = started(cfg_s, x0), started(cfg_q, x0)
        ra, rb = a.update(frame), b.update(frame)
        np.testing.assert_allclose(a.x, b.x, atol=1e-12)
        np.testing.assert_allclose(a.P, b.P, atol=1e-12)
        assert [r.nis for r in ra.results] == pytest.approx([r.nis for r in rb.results], rel=1e-12)


def test_update_result_reports_innovation_S_and_nis():
    ekf = started()
    cfg = ekf.config
    r_G = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    frame = frame_from(ekf.x, cfg, r_G)
    fu = ekf.update(frame)
    assert fu.n_accepted == 3 and fu.n_rejected == 0
    for r in fu.results:
        assert r.innovation.shape == (3,) and r.S.shape == (3, 3)
        assert r.nis == pytest.approx(float(r.innovation @ np.linalg.solve(r.S, r.innovation)))
    with pytest.raises(AttributeError):
        fu.results[0].nis = 0.0            # frozen


def test_gate_rejects_a_1m_outlier_and_keeps_the_nominal_markers():
    ekf = started(P0=np.diag(np.repeat([0.01, 0.1, 0.01, 0.05, 0.005], 3) ** 2))
    cfg = ekf.config
    r_G = np.c_[RNG.uniform(-1.5, 1.5, (6, 2)), np.zeros(6)]
    frame = frame_from(ekf.x, cfg, r_G)
    bad = frame.observations[2]
    obs = list(frame.observations)
    obs[2] = MarkerObservation(bad.marker_id, bad.r_C_iC + [1.0, 0.0, 0.0], bad.R_C, bad.r_G_iG)
    x_before = ekf.x.copy()
    fu = ekf.update(MarkerFrame(0.0, tuple(obs)))
    assert [r.accepted for r in fu.results] == [True, True, False, True, True, True]
    assert fu.results[2].reason == "marker_gated" and fu.results[2].nis > 1000
    assert ekf.counters["marker_gated"] == 1
    # the outlier did not drag the estimate: it moved by less than the nominal noise
    assert np.linalg.norm(ekf.x[POS] - x_before[POS]) < 0.01


def test_bad_observations_are_rejected_by_reason_and_leave_the_state():
    ekf = started()
    good = frame_from(ekf.x, ekf.config, np.zeros((1, 3))).observations[0]
    cases = {
        "marker_non_finite": MarkerObservation(1, np.array([np.nan, 0, 1.0]), good.R_C, good.r_G_iG),
        "marker_covariance_not_positive": MarkerObservation(2, good.r_C_iC, -np.eye(3), good.r_G_iG),
        "marker_bad_shape": MarkerObservation(3, np.zeros(2), good.R_C, good.r_G_iG),
    }
    for reason, obs in cases.items():
        x, P = ekf.x.copy(), ekf.P.copy()
        fu = ekf.update(MarkerFrame(0.0, (obs,)))
        assert fu.results[0].reason == reason and not fu.results[0].accepted
        np.testing.assert_array_equal(ekf.x, x)
        np.testing.assert_array_equal(ekf.P, P)
        assert ekf.counters[reason] == 1
    # a good one beside a bad one is still used
    fu = ekf.update(MarkerFrame(0.0, (cases["marker_non_finite"], good)))
    assert [r.accepted for r in fu.results] == [False, True]


@pytest.mark.parametrize("accel,gyro,reason", [
    ([np.nan, 0, 9.8], [0, 0, 0], "imu_non_finite"),
    ([0, 0, 9.8], [np.inf, 0, 0], "imu_non_finite"),
    ([0, 0, 600.0], [0, 0, 0], "imu_accel_out_of_range"),
    ([0, 0, 9.8], [0, 40.0, 0], "imu_gyro_out_of_range"),
])
def test_bad_imu_input_leaves_the_state_untouched(accel, gyro, reason):
    ekf = started()
    x, P, t = ekf.x.copy(), ekf.P.copy(), ekf.t
    res = ekf.predict(ImuSample(0.005, np.array(accel, float), np.array(gyro, float)))
    assert not res.accepted and res.reason == reason
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    assert ekf.t == t and ekf.counters[reason] == 1


def test_imu_time_rules():
    ekf = started()
    g = np.array([0, 0, 9.80665])
    assert ekf.predict(ImuSample(0.005, g, np.zeros(3))).accepted
    assert ekf.predict(ImuSample(0.005, g, np.zeros(3))).reason == "imu_duplicate_stamp"
    assert ekf.predict(ImuSample(0.001, g, np.zeros(3))).reason == "imu_out_of_order"
    res = ekf.predict(ImuSample(0.505, g, np.zeros(3)))      # 0.5 s gap: bridged, counted
    assert res.accepted and res.reason == "imu_gap" and ekf.t == 0.505
    assert ekf.counters["imu_gap"] == 1


def test_P_stays_symmetric_positive_definite_over_1e5_steps():
    ekf = started(matched_config())
    cfg = ekf.config
    rng = np.random.default_rng(11)
    r_G = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [-0.5, 1.0, 0.0], [0.3, -1.0, 0.0]])
    t = 0.0
    for k in range(100_000):
        t += 0.005
        a = np.array([0.0, 0.0, 9.80665]) + rng.normal(0, 0.5, 3)
        w = rng.normal(0, 0.2, 3)
        assert ekf.predict(ImuSample(t, a, w)).accepted
        if k % 500 == 0:
            ekf.update(frame_from(ekf.x, cfg, r_G, t=t, rng=rng))
            P = ekf.P
            np.testing.assert_array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0
    P = ekf.P
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0 and np.all(np.isfinite(ekf.x))


def test_imu_mounting_is_a_full_rotation_applied_to_both_readings():
    """A rotated IMU whose readings are rotated accordingly gives the same filter."""
    from scipy.spatial.transform import Rotation
    R_BI = Rotation.from_euler("xyz", [30, -50, 120], degrees=True)
    cfg_rot = EstimatorConfig.from_params({"imu.orientation_in_body_xyzw": list(R_BI.as_quat())})
    a, b = started(), started(cfg_rot)
    rng = np.random.default_rng(1)
    for k in range(1, 200):
        acc = np.array([0.3, -0.2, 9.8]) + rng.normal(0, 0.1, 3)
        gyr = rng.normal(0, 0.3, 3)
        a.predict(ImuSample(0.005 * k, acc, gyr))
        b.predict(ImuSample(0.005 * k, R_BI.inv().apply(acc), R_BI.inv().apply(gyr)))
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)


def test_snapshot_and_restore_round_trip():
    ekf = started()
    snap = ekf.snapshot()
    ekf.predict(ImuSample(0.01, np.array([0, 0, 9.8]), np.array([0.1, 0, 0])))
    assert ekf.t != snap.t
    ekf.restore(snap)
    assert ekf.t == snap.t and np.array_equal(ekf.x, snap.x) and np.array_equal(ekf.P, snap.P)


def test_uninitialised_filter_rejects_everything():
    ekf = Ekf()
    assert ekf.predict(ImuSample(0.0, np.zeros(3), np.zeros(3))).reason == "not_initialized"
    obs = MarkerObservation(0, np.ones(3), np.eye(3), np.zeros(3))
    assert ekf.update(MarkerFrame(0.0, (obs,))).results[0].reason == "not_initialized"
    with pytest.raises(ValueError):
        ekf.initialize(0.0, np.full(N_STATE, math.nan))
