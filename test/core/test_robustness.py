"""Property tests over the filter API and the Euler singularity (issue: it keeps working)."""
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.state import N_STATE

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
small = st.floats(-5.0, 5.0, allow_nan=False)
imu_step = st.tuples(st.floats(1e-4, 0.2), st.tuples(small, small, st.floats(0.0, 20.0)).map(np.array),
                     st.tuples(small, small, small).map(np.array))
marker = st.tuples(st.integers(0, 50),
                   st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.2, 6.0)).map(np.array),
                   st.floats(1e-6, 1.0), st.floats(1e-6, 1.0),
                   st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-0.5, 0.5)).map(np.array))
event = st.one_of(imu_step, st.lists(marker, min_size=1, max_size=6))


def healthy(ekf: Ekf) -> None:
    assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    assert np.linalg.eigvalsh(ekf.P).min() > 0.0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(event, min_size=1, max_size=60))
def test_random_finite_sequences_keep_the_state_finite_and_P_spd(events):
    ekf = Ekf(EstimatorConfig.default())
    x0 = np.zeros(N_STATE)
    x0[2] = 1.5
    ekf.initialize(0.0, x0)
    t = 0.0
    for ev in events:
        if isinstance(ev, tuple):
            dt, a, w = ev
            t += dt
            ekf.predict(ImuSample(t, a, w))
        else:
            obs = tuple(MarkerObservation(i, y, np.diag([s1, s1, s2]), r) for i, y, s1, s2, r in ev)
            ekf.update(MarkerFrame(t, obs))
        healthy(ekf)


@settings(max_examples=100, deadline=None)
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite),
       st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(0, 5))
def test_any_non_finite_imu_component_is_rejected(a, w, bad, k):
    ekf = Ekf(EstimatorConfig.default())
    ekf.initialize(0.0, np.zeros(N_STATE))
    vals = list(a) + list(w)
    vals[k] = bad
    x, P = ekf.x, ekf.P
    res = ekf.predict(ImuSample(0.01, np.array(vals[:3]), np.array(vals[3:])))
    assert not res.accepted and res.reason == "imu_non_finite"
    assert ekf.x is x and ekf.P is P


def test_through_the_euler_singularity_there_is_no_nan_and_it_is_reported():
    """Pitch up through theta = 90 deg on the IMU alone: the mean (integrated on rotation
    matrices) stays exact, the covariance stays finite (clamped 1/cos theta), and every step
    near the singularity is counted for the diagnostics."""
    ekf = Ekf(EstimatorConfig.default())
    ekf.initialize(0.0, np.zeros(N_STATE))
    rate = 1.0                                   # rad/s about body y
    g = 9.80665
    D_true = np.eye(3)
    from fiducial_ins_ros.core.rotations import D_to_euler, euler_to_D, rotvec_to_frame_rotation
    for k in range(1, 401):                      # 2 s: theta goes 0 -> 90 deg -> back over
        t = 0.005 * k
        D_true = rotvec_to_frame_rotation(0.0, rate * 0.005, 0.0) @ D_true
        f_B = D_true @ np.array([0.0, 0.0, g])   # at rest: specific force is -g_G in B
        assert ekf.predict(ImuSample(t, f_B, np.array([0.0, rate, 0.0]))).accepted
        assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
    assert ekf.counters["near_euler_singularity"] > 0
    np.testing.assert_allclose(euler_to_D(ekf.x[6:9]), D_true, atol=1e-6)
    assert abs(D_to_euler(D_true)[1]) < math.pi / 2
