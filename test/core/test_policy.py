"""Resets and the fault policy (core/policy.py): the IMU stamp verdicts, the biases kept
through a restart, and recovery switched off."""
from collections import Counter

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.policy import FaultPolicy, imu_stamp_verdict, with_biases_of
from fiducial_ins_ros.core.state import BIAS_ACC, BIAS_GYR, N_STATE, POS

CFG = EstimatorConfig.from_params({"time.max_backward_jump": 0.5, "time.max_imu_gap": 2.0})


@pytest.mark.parametrize("dt, reset, rejection", [
    (0.005, False, None), (0.0, False, "imu_duplicate_stamp"), (-0.1, False, "imu_out_of_order"),
    (-0.6, True, None), (1.9, False, None), (2.1, True, None)])
def test_imu_stamp_verdicts_follow_the_time_keys(dt, reset, rejection):
    why, rejected = imu_stamp_verdict(dt, CFG)
    assert (why is not None) == reset and rejected == rejection
    if reset:
        assert "estimator reset" in why


def test_with_biases_of_keeps_the_biases_and_inflates_on_request():
    ekf = Ekf(CFG)
    x = np.zeros(N_STATE)
    x[BIAS_ACC], x[BIAS_GYR] = [0.1, -0.1, 0.05], [0.01, 0.02, -0.03]
    P = np.diag(np.linspace(1e-4, 1e-2, N_STATE))
    ekf.initialize(0.0, x, P)
    x0, P0 = np.zeros(N_STATE), CFG.initial_covariance()
    kept, Pk = with_biases_of(ekf, x0, P0, inflate=False)
    b = np.r_[BIAS_ACC, BIAS_GYR]
    assert np.array_equal(kept[b], x[b]) and np.array_equal(Pk[np.ix_(b, b)], P[np.ix_(b, b)])
    assert np.array_equal(kept[POS], x0[POS]) and np.array_equal(x0, np.zeros(N_STATE))
    _, Pi = with_biases_of(ekf, x0, P0, inflate=True)
    np.testing.assert_allclose(np.diag(Pi)[b], np.diag(P)[b] + np.diag(P0)[b])


def test_recovery_off_has_no_monitor_and_no_action():
    policy = FaultPolicy(CFG, Counter(), recovery=False)
    assert policy.recovery is None and policy.adapter is None
    policy.restart(0.0)
    policy.forget()
    est = FusionEstimator(CFG, recovery=False)
    assert est.recovery is None
    est.reset("test")
    assert est.counters["resets"] == 1
