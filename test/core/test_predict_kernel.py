"""The compiled predict step (core/predict_kernel.py) against the numpy step of Ekf."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fiducial_ins_ros.core import predict_kernel
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import ImuSample

pytestmark = pytest.mark.skipif(not predict_kernel.AVAILABLE, reason="numba is not installed")


def _pair(x0, cfg=None):
    fast, ref = Ekf(cfg), Ekf(cfg)
    ref._step = ref._step_numpy
    for f in (fast, ref):
        f.initialize(0.0, x0)
    return fast, ref


def _run(fast, ref, samples):
    for s in samples:
        a, b = fast.predict(s), ref.predict(s)
        assert a == b
    np.testing.assert_allclose(fast.x, ref.x, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(fast.P, ref.P, rtol=1e-9, atol=1e-18)
    assert np.array_equal(fast.P, fast.P.T)
    assert +fast.counters == +ref.counters


@pytest.mark.parametrize("seed", range(4))
def test_kernel_equals_numpy_on_random_motion(seed):
    rng = np.random.default_rng(seed)
    x0 = np.zeros(15)
    x0[0:3], x0[3:6] = rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    x0[6:9], x0[9:15] = rng.uniform(-1, 1, 3), rng.normal(0, 0.02, 6)
    fast, ref = _pair(x0)
    t = np.cumsum(rng.uniform(0.001, 0.01, 1500))
    samples = [ImuSample(float(tk), np.array([0, 0, 9.8]) + rng.normal(0, 2, 3), rng.normal(0, 1.5, 3))
               for tk in t]
    _run(fast, ref, samples)


def test_kernel_equals_numpy_across_a_gap_and_with_a_mounted_imu():
    cfg = EstimatorConfig.from_params({"imu.orientation_in_body_xyzw": [0.7071068, 0.7071068, 0.0, 0.0]})
    x0 = np.zeros(15)
    x0[6:9] = [0.2, 0.1, -2.0]
    fast, ref = _pair(x0, cfg)
    samples = [ImuSample(0.005 * k, np.array([0.3, 0.1, -9.8]), np.array([0.1, 0.0, 0.4]))
               for k in range(1, 50)]
    samples.append(ImuSample(0.6, np.array([0.0, 0.0, -9.8]), np.zeros(3)))     # 0.35 s gap
    _run(fast, ref, samples)
    assert fast.counters["imu_gap"] == 1


def test_kernel_equals_numpy_through_the_euler_singularity():
    x0 = np.zeros(15)
    x0[7] = math.radians(89.0)
    fast, ref = _pair(x0)
    samples = [ImuSample(0.005 * k, np.array([9.8, 0.0, 0.0]), np.array([0.0, 0.5, 0.05]))
               for k in range(1, 200)]
    _run(fast, ref, samples)
    assert fast.counters["near_euler_singularity"] > 0
    assert np.all(np.isfinite(fast.x)) and np.all(np.isfinite(fast.P))


def test_kernel_keeps_the_state_when_the_result_is_not_finite():
    x0 = np.zeros(15)
    fast, ref = _pair(x0)
    for f in (fast, ref):
        f.P = f.P.copy()
        f.P[0, 0] = math.inf
    s = ImuSample(0.005, np.array([0.0, 0.0, 9.8]), np.zeros(3))
    fast.predict(s)
    ref.predict(s)
    assert fast.counters["predict_non_finite"] == ref.counters["predict_non_finite"] == 1
    np.testing.assert_array_equal(fast.x, x0)
