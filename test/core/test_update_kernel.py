"""The compiled marker update (core/update_kernel.py) against the numpy reference steps of Ekf.

Two filters from the same state: one with the kernel, one forced onto the numpy path
(``_use_kernel = False``); every update must give the same state, covariance, per-marker
innovation, S, NIS, decision and counters.
"""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.core import update_kernel
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers

pytestmark = pytest.mark.skipif(not update_kernel.AVAILABLE, reason="numba is not installed")


def _pair(x0, P0, **overrides):
    cfg = EstimatorConfig.from_params(overrides) if overrides else EstimatorConfig.default()
    fast, ref = Ekf(cfg), Ekf(cfg)
    ref._use_kernel = False
    assert fast._use_kernel
    for f in (fast, ref):
        f.initialize(0.0, x0, P0)
    return fast, ref


def _frame(ekf, rng, q, noise=1e-3, outlier=None):
    r_G = np.c_[rng.uniform(-1.5, 1.5, (q, 2)) + ekf.x[0:2], rng.uniform(-0.1, 0.1, q)]
    y = h_markers(ekf.x, r_G, ekf.config.D_CB, ekf.config.r_B_CB) + rng.normal(0, noise, (q, 3))
    if outlier is not None:
        y[outlier] += 1.0
    obs = []
    for i in range(q):
        A = rng.normal(size=(3, 3)) * 1e-3
        obs.append(MarkerObservation(i, y[i], A @ A.T + np.diag([1e-6, 1e-6, 1e-5]), r_G[i]))
    return MarkerFrame(0.0, tuple(obs))


def _same(fast, ref, frame, rtol=1e-9):
    a, b = fast.update(frame), ref.update(frame)
    assert len(a.results) == len(b.results)
    for ra, rb in zip(a.results, b.results):
        assert (ra.marker_id, ra.accepted, ra.reason) == (rb.marker_id, rb.accepted, rb.reason)
        np.testing.assert_allclose(ra.innovation, rb.innovation, rtol=rtol, atol=1e-15)
        np.testing.assert_allclose(ra.S, rb.S, rtol=rtol, atol=1e-18)
        if np.isfinite(rb.nis):
            assert ra.nis == pytest.approx(rb.nis, rel=1e-7)
        else:
            assert not np.isfinite(ra.nis)
    np.testing.assert_allclose(fast.x, ref.x, rtol=rtol, atol=1e-14)
    np.testing.assert_allclose(fast.P, ref.P, rtol=1e-7, atol=1e-16)
    assert np.array_equal(fast.P, fast.P.T)
    assert +fast.counters == +ref.counters
    return a


def _state(rng):
    x0 = np.zeros(15)
    x0[0:3] = rng.uniform(-2, 2, 3) + [0, 0, 1.5]
    x0[3:6] = rng.normal(0, 0.5, 3)
    x0[6:9] = rng.uniform(-0.4, 0.4, 3) + [0, 0, rng.uniform(-3, 3)]
    x0[9:15] = rng.normal(0, 0.01, 6)
    A = rng.normal(size=(15, 15)) * 3e-3
    return x0, A @ A.T + np.eye(15) * 1e-6


@pytest.mark.parametrize("q", [1, 2, 4, 9, 16])
def test_kernel_equals_reference_on_random_updates(q):
    rng = np.random.default_rng(q)
    for _ in range(5):
        fast, ref = _pair(*_state(rng))
        for _ in range(3):                       # chained: each starts where both ended
            _same(fast, ref, _frame(fast, rng, q))


def test_kernel_gates_the_same_outlier():
    rng = np.random.default_rng(11)
    fast, ref = _pair(*_state(rng))
    fu = _same(fast, ref, _frame(fast, rng, 6, outlier=2))
    assert [r.accepted for r in fu.results] == [True, True, False, True, True, True]
    assert fast.counters["marker_gated"] == 1


def test_kernel_iterates_like_the_reference_after_a_large_correction():
    rng = np.random.default_rng(5)
    x0, _ = _state(rng)
    P0 = np.diag([0.3] * 3 + [0.5] * 3 + [0.2] * 3 + [0.01] * 6) ** 2
    fast, ref = _pair(x0, P0)
    truth = x0.copy()
    truth[0:3] += [0.25, -0.2, 0.1]
    truth[6:9] += [0.1, -0.08, 0.15]
    probe = Ekf(fast.config)
    probe.initialize(0.0, truth)
    frame = _frame(probe, rng, 8, noise=1e-4)
    _same(fast, ref, frame, rtol=1e-7)
    assert fast.counters["update_iterated"] == 1


def test_kernel_reports_unusable_observations_like_the_reference():
    rng = np.random.default_rng(3)
    fast, ref = _pair(*_state(rng))
    f = _frame(fast, rng, 4)
    o = list(f.observations)
    o[1] = MarkerObservation(1, np.array([np.nan, 0.0, 1.0]), o[1].R_C, o[1].r_G_iG)
    o[3] = MarkerObservation(3, o[3].r_C_iC, -np.eye(3), o[3].r_G_iG)
    fu = _same(fast, ref, MarkerFrame(0.0, tuple(o)))
    assert [r.reason for r in fu.results] == [None, "marker_non_finite", None,
                                               "marker_covariance_not_positive"]


def test_kernel_keeps_the_prior_when_the_covariance_is_not_positive():
    rng = np.random.default_rng(8)
    x0, P0 = _state(rng)
    fast, ref = _pair(x0, P0)
    for f in (fast, ref):
        f.P = -1e-2 * np.eye(15)               # S negative definite: the Cholesky factor fails
        f._gate = np.inf                       # (the gate would otherwise refuse every marker)
    frame = _frame(fast, rng, 3, noise=0.0)
    a = fast.update(frame)
    b = ref.update(frame)
    assert [r.reason for r in a.results] == [r.reason for r in b.results] == ["update_non_finite"] * 3
    assert fast.counters == ref.counters and fast.counters["update_non_finite"] == 1
    np.testing.assert_array_equal(fast.x, x0)
    np.testing.assert_array_equal(fast.P, -1e-2 * np.eye(15))


def test_sequential_mode_stays_on_the_numpy_steps():
    ekf = Ekf(EstimatorConfig.from_params({"update.mode": "sequential"}))
    assert not ekf._use_kernel


def test_a_new_filter_has_compiled_what_its_steps_will_call():
    """Ekf's warm-up uses the real argument types and layouts: a first image or IMU sample must
    not compile anything (compiling holds the GIL: seconds of stalled IMU thread in the node)."""
    from fiducial_ins_ros.core import predict_kernel
    from fiducial_ins_ros.core.measurements import ImuSample

    rng = np.random.default_rng(9)
    ekf = Ekf()
    n_upd = len(update_kernel.frame_update.signatures)
    n_pred = len(predict_kernel.predict_step.signatures)
    ekf.initialize(0.0, _state(rng)[0])
    ekf.predict(ImuSample(0.005, np.array([0.0, 0.0, 9.8]), np.zeros(3)))
    ekf.update(_frame(ekf, rng, 3))
    assert len(update_kernel.frame_update.signatures) == n_upd
    assert len(predict_kernel.predict_step.signatures) == n_pred
