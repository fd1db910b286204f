"""The start-up (core/startup.py): the start waits for the IMU to pass the fix, a still window
gives the gyro bias (and the tilt at the start), its keys come from the config."""
import numpy as np

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.history import FilterHistory
from fiducial_ins_ros.core.initialization import STILL_GYRO_FLOOR, PoseFix
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.core.startup import Startup, describe_start
from fiducial_ins_ros.core.state import BIAS_GYR

GYRO_BIAS = np.array([0.02, -0.01, 0.015])


def still_imu(cfg, t_end=2.0, rate=200.0):
    rng = np.random.default_rng(1)
    ekf = Ekf(cfg)
    h = FilterHistory(ekf, 5.0, 64)
    s = Startup(cfg, h)
    for k in range(int(t_end * rate) + 1):
        t = k / rate
        h.add_sample(ImuSample(t, np.array([0.0, 0.0, cfg.gravity]) + 0.01 * rng.standard_normal(3),
                               GYRO_BIAS + 1e-3 * rng.standard_normal(3)))
        s.watch_still(t)
    return s


def fix_at(t):
    cov = np.diag([1e-4] * 3 + [1e-3] * 3)
    return PoseFix(t, np.array([0.0, 0.0, 1.5]), np.array([0.05, -0.03, 0.2]), cov, 4, 0.0)


def test_the_start_waits_for_the_imu_and_uses_the_still_window():
    cfg = EstimatorConfig.default()
    s = still_imu(cfg)
    assert s.last_still is not None
    s.pending = fix_at(2.5)
    assert s.take(2.0) is None and s.pending is not None      # the IMU has not passed it
    fix = s.take(2.5)
    assert fix is not None and s.pending is None
    x0, _, note = s.initial_state(fix)
    # the window's mean (sigma: its floor, STILL_GYRO_FLOOR) fused with the prior of mean zero
    s0 = cfg.initial_sigmas[BIAS_GYR][0]
    np.testing.assert_allclose(x0[BIAS_GYR], GYRO_BIAS * s0 ** 2 / (s0 ** 2 + STILL_GYRO_FLOOR ** 2),
                               atol=1.5e-4)
    assert "gyro bias" in note and "roll/pitch" not in note     # ended 0.5 s before: no tilt
    x1, _, note1 = s.initial_state(fix_at(2.0))
    assert "roll/pitch" in note1 and abs(x1[3]) < 0.01 and abs(x1[4]) < 0.01
    assert "4 markers" in describe_start(fix, note)


def test_a_stale_still_window_is_not_used():
    cfg = EstimatorConfig.from_params({"init.still_max_age": 0.1})
    s = still_imu(cfg)
    x0, _, note = s.initial_state(fix_at(2.5))
    assert note == "" and np.array_equal(x0[BIAS_GYR], np.zeros(3))
