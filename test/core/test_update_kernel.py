"""The one update implementation (core/update_kernel.py) against textbook references: its
linear algebra against numpy, and whole image updates of Ekf (stacked and sequential, gated,
iterated) against the update written out in test/core/filter_reference.py."""
from __future__ import annotations

import numpy as np
import pytest

from filter_reference import joseph_update, marker_update
from fiducial_ins_ros.core import predict_kernel, update_kernel
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf, linear_update
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.update_kernel import (block_nis, cholesky, gain_step, kalman_update,
                                                 positive_definite, sequential_update)


def _spd(rng, m, scale=1.0):
    A = rng.normal(size=(m, m)) * scale
    return A @ A.T + np.eye(m) * 1e-3 * scale ** 2


def test_cholesky_and_positivity_match_numpy():
    rng = np.random.default_rng(0)
    for m in (1, 3, 8, 12):
        S = _spd(rng, m)
        ok, L = cholesky(S)
        assert ok
        np.testing.assert_allclose(L, np.linalg.cholesky(S), rtol=1e-10, atol=1e-12)
    assert not positive_definite(-np.eye(3))
    assert not positive_definite(np.array([[1.0, 2.0], [2.0, 1.0]]))        # indefinite
    assert not positive_definite(np.array([[np.nan, 0.0], [0.0, 1.0]]))
    assert positive_definite(np.array([[1.0, 0.3], [0.1, 1.0]]))            # symmetric part used


def test_block_nis_is_nu_S_inverse_nu_and_inf_where_S_is_not_positive():
    rng = np.random.default_rng(1)
    for m in (1, 3, 8):
        S = np.array([_spd(rng, m) for _ in range(5)])
        nu = rng.normal(size=(5, m))
        want = [float(n @ np.linalg.solve(s, n)) for s, n in zip(S, nu)]
        np.testing.assert_allclose(block_nis(S, nu), want, rtol=1e-10)
        S[2] = -S[2]
        nu[4, 0] = np.nan
        got = block_nis(S, nu)
        assert got[2] == np.inf and got[4] == np.inf
        np.testing.assert_allclose(got[[0, 1, 3]], np.array(want)[[0, 1, 3]], rtol=1e-10)


def test_gain_step_is_the_textbook_joseph_update():
    rng = np.random.default_rng(2)
    for m in (1, 3, 12):
        x, P = rng.normal(size=15), _spd(rng, 15, 0.1)
        H, R, nu = rng.normal(size=(m, 15)), _spd(rng, m, 0.05), rng.normal(size=m) * 0.1
        step = kalman_update(x, P, H, nu, R, 15)
        x_ref, P_ref = joseph_update(x, P, H, nu, R)
        assert step.ok
        np.testing.assert_allclose(step.x, x_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(step.P, P_ref, rtol=1e-8, atol=1e-13)
        assert np.array_equal(step.P, step.P.T)
        np.testing.assert_allclose(linear_update(x, P, nu, H, R)[1], step.P, rtol=1e-12, atol=1e-15)
    bad = gain_step(x, P, H, H @ P, -np.eye(m), nu, 15)
    assert not bad.ok and bad.x is x and bad.P is P
    with pytest.raises(np.linalg.LinAlgError):
        linear_update(x, P, nu, H, -np.eye(m) * 1e3)


def test_sequential_blocks_equal_the_stacked_update():
    rng = np.random.default_rng(3)
    x, P = rng.normal(size=15), _spd(rng, 15, 0.1)
    for m in (1, 3, 8):
        q = 4
        H, nu = rng.normal(size=(q * m, 15)), rng.normal(size=q * m) * 0.1
        Rb = np.array([_spd(rng, m, 0.05) for _ in range(q)])
        R = np.zeros((q * m, q * m))
        for j in range(q):
            R[m * j:m * j + m, m * j:m * j + m] = Rb[j]
        seq, stacked = sequential_update(x, P, H, nu, Rb, 15), kalman_update(x, P, H, nu, R, 15)
        np.testing.assert_allclose(seq.x, stacked.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(seq.P, stacked.P, rtol=1e-7, atol=1e-12)


def _started(x0, P0, **overrides):
    cfg = EstimatorConfig.from_params(overrides) if overrides else EstimatorConfig.default()
    ekf = Ekf(cfg)
    ekf.initialize(0.0, x0, P0)
    return ekf


def _frame(x, cfg, rng, q, noise=1e-3, outlier=None):
    r_G = np.c_[rng.uniform(-1.5, 1.5, (q, 2)) + x[0:2], rng.uniform(-0.1, 0.1, q)]
    y = h_markers(x, r_G, cfg.D_CB, cfg.r_B_CB) + rng.normal(0, noise, (q, 3))
    if outlier is not None:
        y[outlier] += 1.0
    obs = []
    for i in range(q):
        A = rng.normal(size=(3, 3)) * 1e-3
        obs.append(MarkerObservation(i, y[i], A @ A.T + np.diag([1e-6, 1e-6, 1e-5]), r_G[i]))
    return MarkerFrame(0.0, tuple(obs))


def _state(rng):
    x0 = np.zeros(15)
    x0[0:3] = rng.uniform(-2, 2, 3) + [0, 0, 1.5]
    x0[3:6] = rng.normal(0, 0.5, 3)
    x0[6:9] = rng.uniform(-0.4, 0.4, 3) + [0, 0, rng.uniform(-3, 3)]
    x0[9:15] = rng.normal(0, 0.01, 6)
    A = rng.normal(size=(15, 15)) * 3e-3
    return x0, A @ A.T + np.eye(15) * 1e-6


def _same_as_reference(ekf, frame, rtol=1e-9):
    x, P = ekf.x.copy(), ekf.P.copy()
    before = ekf.counters["update_iterated"]
    fu = ekf.update(frame)
    x_ref, P_ref, nu, S, nis, keep, iterations = marker_update(x, P, frame.observations, ekf.config)
    assert [r.accepted for r in fu.results] == keep.tolist()
    for j, r in enumerate(fu.results):
        np.testing.assert_allclose(r.innovation, nu[j], rtol=rtol, atol=1e-15)
        np.testing.assert_allclose(r.S, S[j], rtol=rtol, atol=1e-18)
        assert r.nis == pytest.approx(nis[j], rel=1e-7)
    x_ref = x_ref.copy()
    x_ref[[6, 8]] = (x_ref[[6, 8]] + np.pi) % (2 * np.pi) - np.pi    # the filter wraps phi, psi
    np.testing.assert_allclose(ekf.x, x_ref, rtol=rtol, atol=1e-13)
    np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-7, atol=1e-15)
    assert np.array_equal(ekf.P, ekf.P.T)
    assert ekf.counters["update_iterated"] - before == int(iterations > 1)
    return fu


@pytest.mark.parametrize("mode", ["stacked", "sequential"])
@pytest.mark.parametrize("q", [1, 4, 9, 16])
def test_frame_update_equals_the_reference_on_random_updates(q, mode):
    rng = np.random.default_rng(q)
    for _ in range(4):
        ekf = _started(*_state(rng), **{"update.mode": mode})
        for _ in range(3):                       # chained: each starts where the last ended
            _same_as_reference(ekf, _frame(ekf.x, ekf.config, rng, q))


def test_the_gate_refuses_the_same_outlier_as_the_reference():
    rng = np.random.default_rng(11)
    ekf = _started(*_state(rng))
    fu = _same_as_reference(ekf, _frame(ekf.x, ekf.config, rng, 6, outlier=2))
    assert [r.accepted for r in fu.results] == [True, True, False, True, True, True]
    assert ekf.counters["marker_gated"] == 1


@pytest.mark.parametrize("mode", ["stacked", "sequential"])
def test_the_update_iterates_like_the_reference_after_a_large_correction(mode):
    rng = np.random.default_rng(5)
    x0, _ = _state(rng)
    P0 = np.diag([0.3] * 3 + [0.5] * 3 + [0.2] * 3 + [0.01] * 6) ** 2
    ekf = _started(x0, P0, **{"update.mode": mode})
    truth = x0.copy()
    truth[0:3] += [0.25, -0.2, 0.1]
    truth[6:9] += [0.1, -0.08, 0.15]
    _same_as_reference(ekf, _frame(truth, ekf.config, rng, 8, noise=1e-4), rtol=1e-7)
    assert ekf.counters["update_iterated"] == 1


def test_unusable_observations_are_named_and_the_rest_used():
    rng = np.random.default_rng(3)
    ekf = _started(*_state(rng))
    f = _frame(ekf.x, ekf.config, rng, 4)
    o = list(f.observations)
    o[1] = MarkerObservation(1, np.array([np.nan, 0.0, 1.0]), o[1].R_C, o[1].r_G_iG)
    o[3] = MarkerObservation(3, o[3].r_C_iC, -np.eye(3), o[3].r_G_iG)
    x, P = ekf.x.copy(), ekf.P.copy()
    fu = ekf.update(MarkerFrame(0.0, tuple(o)))
    assert [r.reason for r in fu.results] == [None, "marker_non_finite", None,
                                               "marker_covariance_not_positive"]
    x_ref, P_ref, *_ = marker_update(x, P, (o[0], o[2]), ekf.config)
    np.testing.assert_allclose(ekf.x, x_ref, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-7, atol=1e-15)


def test_the_prior_is_kept_when_S_is_not_positive():
    rng = np.random.default_rng(8)
    x0, P0 = _state(rng)
    ekf = _started(x0, P0)
    ekf.P = -1e-2 * np.eye(15)               # S negative definite: the Cholesky factor fails
    ekf._gate = np.inf                       # (the gate would otherwise refuse every marker)
    fu = ekf.update(_frame(ekf.x, ekf.config, rng, 3, noise=0.0))
    assert [r.reason for r in fu.results] == ["update_non_finite"] * 3
    assert ekf.counters["update_non_finite"] == 1
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, -1e-2 * np.eye(15))


@pytest.mark.skipif(not update_kernel.AVAILABLE, reason="numba is not installed")
def test_a_new_filter_has_compiled_what_its_steps_will_call():
    """Ekf's warm-up uses the real argument types and layouts: a first image or IMU sample must
    not compile anything (compiling holds the GIL: seconds of stalled IMU thread in the node)."""
    rng = np.random.default_rng(9)
    ekf = Ekf()
    n_upd = len(update_kernel.frame_update.signatures)
    n_pred = len(predict_kernel.predict_step.signatures)
    ekf.initialize(0.0, _state(rng)[0])
    ekf.predict(ImuSample(0.005, np.array([0.0, 0.0, 9.8]), np.zeros(3)))
    ekf.update(_frame(ekf.x, ekf.config, rng, 3))
    assert len(update_kernel.frame_update.signatures) == n_upd
    assert len(predict_kernel.predict_step.signatures) == n_pred


def test_finite_state_sees_any_non_finite_entry():
    from fiducial_ins_ros.core.update_kernel import finite_state, finite_state_c

    x, P = np.zeros(4), np.eye(4)
    for f in (finite_state, finite_state_c):
        assert f(x, P)
        for bad in (np.nan, np.inf, -np.inf):
            y = x.copy()
            y[2] = bad
            Q = P.copy()
            Q[3, 3] = bad
            assert not f(y, P) and not f(x, Q)


def test_innovation_and_positivity_blocks_match_numpy():
    from fiducial_ins_ros.core.update_kernel import (innovation_blocks, innovation_blocks_c,
                                                     positive_definite_blocks,
                                                     positive_definite_blocks_c)

    rng = np.random.default_rng(12)
    P = _spd(rng, 15, 0.1)
    for m in (3, 8):
        H, R = rng.normal(size=(4, m, 15)), np.array([_spd(rng, m, 0.05) for _ in range(4)])
        bad = R.copy()
        bad[2] = -bad[2]
        bad[3, 0, 0] = np.nan
        for f, g in ((innovation_blocks, positive_definite_blocks),
                     (innovation_blocks_c, positive_definite_blocks_c)):
            np.testing.assert_allclose(f(H, P, R), H @ P @ H.transpose(0, 2, 1) + R, rtol=1e-12)
            assert g(R).tolist() == [True] * 4
            assert g(bad).tolist() == [True, True, False, False]
