"""The predict step (core/predict_kernel.py, compiled when numba is there) against the textbook
reference: ``P = Phi P Phi^T + Qd`` with ``Qd`` from ``G Q G^T`` (test/core/filter_reference.py)."""
from __future__ import annotations

import math

import numpy as np

from filter_reference import predict as reference_predict
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import ImuSample


def _run(ekf, samples):
    """Feed ``samples`` to ``ekf`` and to the reference, comparing after every sample."""
    x, P = ekf.x.copy(), ekf.P.copy()
    c = ekf.config
    u_prev, t = None, ekf.t
    for s in samples:
        assert ekf.predict(s).accepted
        u = np.r_[c.D_BI @ s.accel, c.D_BI @ s.gyro]
        u0 = u if u_prev is None else u_prev
        n = max(1, int(math.ceil((s.t - t) / c.imu_max_dt - 1e-9)))
        for k in range(n):                      # a gap: bridged holding the previous reading
            x, P = reference_predict(x, P, u0, u0 if k < n - 1 else u, (s.t - t) / n, c)
        u_prev, t = u, s.t
        np.testing.assert_allclose(ekf.x, x, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(ekf.P, P, rtol=1e-9, atol=1e-18)
        assert np.array_equal(ekf.P, ekf.P.T)


def _started(x0, cfg=None):
    ekf = Ekf(cfg)
    ekf.initialize(0.0, x0)
    return ekf


def test_predict_equals_the_reference_on_random_motion():
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x0 = np.zeros(15)
        x0[0:3], x0[3:6] = rng.normal(0, 1, 3), rng.normal(0, 1, 3)
        x0[6:9], x0[9:15] = rng.uniform(-1, 1, 3), rng.normal(0, 0.02, 6)
        t = np.cumsum(rng.uniform(0.001, 0.01, 300))
        _run(_started(x0), [ImuSample(float(tk), np.array([0, 0, 9.8]) + rng.normal(0, 2, 3),
                                      rng.normal(0, 1.5, 3)) for tk in t])


def test_predict_equals_the_reference_across_a_gap_and_with_a_mounted_imu():
    cfg = EstimatorConfig.from_params({"imu.orientation_in_body_xyzw": [0.7071068, 0.7071068, 0.0, 0.0]})
    x0 = np.zeros(15)
    x0[6:9] = [0.2, 0.1, -2.0]
    ekf = _started(x0, cfg)
    samples = [ImuSample(0.005 * k, np.array([0.3, 0.1, -9.8]), np.array([0.1, 0.0, 0.4]))
               for k in range(1, 50)]
    samples.append(ImuSample(0.6, np.array([0.0, 0.0, -9.8]), np.zeros(3)))     # 0.35 s gap
    _run(ekf, samples)
    assert ekf.counters["imu_gap"] == 1


def test_predict_stays_finite_through_the_euler_singularity():
    x0 = np.zeros(15)
    x0[7] = math.radians(89.0)
    ekf = _started(x0)
    for k in range(1, 200):
        assert ekf.predict(ImuSample(0.005 * k, np.array([9.8, 0.0, 0.0]),
                                     np.array([0.0, 0.5, 0.05]))).accepted
    assert ekf.counters["near_euler_singularity"] > 0
    assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
    assert np.array_equal(ekf.P, ekf.P.T)


def test_predict_keeps_the_state_when_the_result_is_not_finite():
    x0 = np.zeros(15)
    ekf = _started(x0)
    ekf.P = ekf.P.copy()
    ekf.P[0, 0] = math.inf
    ekf.predict(ImuSample(0.005, np.array([0.0, 0.0, 9.8]), np.zeros(3)))
    assert ekf.counters["predict_non_finite"] == 1
    np.testing.assert_array_equal(ekf.x, x0)
