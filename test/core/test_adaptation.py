"""Process-noise adaptation (core/adaptation.py): the cross-covariance statistic, the bounded slow
integrator, its robustness, and its wiring into the fusion."""
import math
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.adaptation import MAX_STEP_FACTOR, ProcessNoiseAdapter
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf, FrameUpdate, UpdateResult
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import H_markers, h_markers
from fiducial_ins_ros.core.state import N_STATE

CFG = EstimatorConfig.default()
X = np.zeros(N_STATE)
X[2] = 1.5                                   # 1.5 m over the floor, level, camera looking down
P = np.diag(np.r_[[2e-3] * 3, [0.05] * 3, [4e-3] * 3, [0.05] * 3, [0.01] * 3] ** 2)
MARKERS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, -0.5, 0.0]])
R = np.diag([1.5e-3, 1.5e-3, 4e-3]) ** 2


def adapter(**kw) -> ProcessNoiseAdapter:
    """An adapter with the adapt.* settings ``kw`` (EstimatorConfig field names), no map error."""
    return ProcessNoiseAdapter(replace(CFG, map_position_sigma=0.0, **kw))


def frame_and_update(t, rng, k_true, markers=MARKERS, outlier=None):
    """A frame whose prior error is drawn from k_true P and its update result (all accepted):
    each marker measured ``nu`` off its prediction at the prior."""
    H = H_markers(X, markers, CFG.D_CB).reshape(len(markers), 3, N_STATE)
    h = h_markers(X, markers, CFG.D_CB, CFG.r_B_CB)
    e = np.linalg.cholesky(k_true * P) @ rng.standard_normal(N_STATE)
    obs, res = [], []
    for i, (r_G, Hi) in enumerate(zip(markers, H)):
        nu = -Hi @ e + np.linalg.cholesky(R) @ rng.standard_normal(3)
        if outlier is not None and i == 0:
            nu = nu + outlier
        S = Hi @ P @ Hi.T + R
        obs.append(MarkerObservation(i, h[i] + nu, R, r_G))     # measured: nu off the prior
        res.append(UpdateResult(i, nu, S, float(nu @ np.linalg.solve(S, nu)), True))
    return MarkerFrame(t, tuple(obs)), FrameUpdate(t, tuple(res))


def feed(adapter, n, k_true, seed=0, t0=0.0, rate=30.0, **kw):
    rng = np.random.default_rng(seed)
    moved = 0
    for j in range(n):
        frame, fu = frame_and_update(t0 + j / rate, rng, k_true, **kw)
        moved += adapter.observe(frame, fu, X, P, CFG.D_CB)
    return moved


@pytest.mark.parametrize("k_true", [0.25, 1.0, 4.0])
def test_the_cross_covariance_ratio_measures_the_prior_error_and_ignores_R(k_true):
    # a window of 20 s (600 frames): the ratio alone, the scale frozen by a huge time constant
    a = adapter(adapt_window=20.0, adapt_time_constant=1e9, adapt_settle=0.0)
    feed(a, 600, k_true)
    assert a.last_ratio == pytest.approx(k_true, rel=0.15)
    assert a.scale == pytest.approx(1.0, abs=1e-6)


def test_the_scale_follows_slowly_towards_more_noise_and_stays_bounded():
    a = adapter(adapt_window=2.0, adapt_time_constant=3.0, adapt_scale_bounds=(0.05, 2.0),
                adapt_settle=0.0)
    feed(a, 30, 25.0)                                  # 1 s of a prior 25x worse than P
    # at most dt / tau * log(MAX_STEP_FACTOR) per frame: slow
    assert 1.0 < a.scale <= math.exp(1.0 / 3.0 * math.log(MAX_STEP_FACTOR)) + 1e-9
    feed(a, 900, 25.0, t0=1.0)                         # 30 s more: at the bound, not beyond
    assert a.density_scale == pytest.approx(2.0)
    feed(a, 900, 1e-4, t0=31.0)
    assert a.density_scale == pytest.approx(0.05)


def test_one_wild_frame_barely_moves_the_scale():
    a = adapter(adapt_settle=0.0)
    feed(a, 120, 1.0, seed=3)
    before = a.scale
    feed(a, 1, 1.0, seed=4, t0=4.0, outlier=np.array([0.05, -0.05, 0.2]))
    b = adapter(adapt_settle=0.0)
    feed(b, 120, 1.0, seed=3)
    feed(b, 1, 1.0, seed=4, t0=4.0)
    # the outlier frame is clipped to 20x its expectation within a window of ~120 frames
    assert abs(math.log(a.scale / before)) < 0.05
    assert abs(math.log(a.scale / b.scale)) < 0.05


def test_settle_hold_and_single_markers():
    a = adapter(adapt_settle=2.0)
    a.restart(0.0)
    assert feed(a, 59, 25.0) == 0 and a.scale == 1.0          # within the settle time
    assert feed(a, 60, 25.0, t0=2.0) > 0 and a.scale > 1.0
    a.hold()
    moved = a.scale
    assert feed(a, 9, 25.0, t0=4.0) == 0 and a.scale == moved  # refilling the window
    # one marker per frame: no cross term, nothing to learn
    c = adapter(adapt_settle=0.0)
    assert feed(c, 300, 25.0, markers=MARKERS[:1]) == 0 and c.scale == 1.0


def test_the_ekf_scale_multiplies_every_psd_and_one_is_the_configuration():
    u = ImuSample(0.005, np.array([0.1, -0.2, 9.9]), np.array([0.01, 0.02, -0.03]))
    x0 = np.zeros(N_STATE)
    runs = []
    for scale in (1.0, 2.0, 4.0):
        ekf = Ekf(CFG)
        ekf.set_process_noise_scale(scale)
        ekf.initialize(0.0, x0, np.eye(N_STATE) * 1e-12)
        ekf.predict(u)
        runs.append(ekf.P)
    ref = Ekf(CFG)
    ref.initialize(0.0, x0, np.eye(N_STATE) * 1e-12)
    ref.predict(u)
    assert np.array_equal(runs[0], ref.P)
    # P = Phi P0 Phi^T + scale Qd: linear in the scale
    assert np.allclose(runs[2] - runs[1], 2.0 * (runs[1] - runs[0]), rtol=1e-6, atol=1e-22)
    assert np.trace(runs[1] - runs[0]) > 0


def test_the_fusion_builds_it_from_the_configuration():
    assert FusionEstimator(CFG).adapter is None
    on = EstimatorConfig.from_params({"adapt.process_noise": True, "adapt.window": 3.0,
                                      "adapt.max_scale": 5.0})
    f = FusionEstimator(on)
    assert f.adapter is not None and f.adapter.config.adapt_window == 3.0
    assert f.adapter.config.adapt_scale_bounds[1] == 5.0
    assert f.adapter.map_sigma == on.map_position_sigma


def test_the_compiled_cross_terms_equal_their_plain_source_and_the_matrix_form():
    """issue 15: the frame's cross terms and the window's ratio run compiled from the same
    source as the plain path, and equal the matrix form of the module docstring (whitening by
    inv(cholesky(S)), einsum, the upper triangle of the marker pairs)."""
    from fiducial_ins_ros.core.adaptation import (_cross_terms_c, _window_ratio_c, cross_terms,
                                                  window_ratio)

    rng = np.random.default_rng(5)
    for q in (2, 3, 7):
        H = rng.normal(size=(q, 3, N_STATE))
        S = np.einsum("qab,qcb->qac", H, H) @ np.eye(3) * 1e-4 + np.eye(3) * 1e-5
        nu = rng.normal(size=(q, 3)) * 1e-2
        Li = np.linalg.inv(np.linalg.cholesky(S))
        w = np.einsum("qab,qb->qa", Li, nu)
        Hw = np.einsum("qab,qbn->qan", Li, H).reshape(3 * q, -1)
        blocks = np.trace((Hw @ P @ Hw.T).reshape(q, 3, q, 3), axis1=1, axis2=3)
        iu = np.triu_indices(q, 1)
        LL = np.trace(np.einsum("iab,jcb->ijac", Li, Li), axis1=2, axis2=3)
        want_a, want_e = float((w @ w.T)[iu].sum()), float(blocks[iu].sum())
        for f in (cross_terms, _cross_terms_c):
            ok, a, e = f(nu, S, H, P, 0.003)
            assert ok
            assert a == pytest.approx(want_a + 0.003 ** 2 / q * float(LL[iu].sum()), rel=1e-12)
            assert e == pytest.approx(want_e, rel=1e-12)
            assert f(nu, S, H, P, 0.0)[1] == pytest.approx(want_a, rel=1e-12)
            S_bad = S.copy()
            S_bad[1] = -S_bad[1]
            assert not f(nu, S_bad, H, P, 0.003)[0]
    a, e = rng.normal(size=50), rng.uniform(0.5, 2.0, 50)
    k = a.sum() / e.sum()
    for f in (window_ratio, _window_ratio_c):
        ratio, var = f(a, e)
        assert ratio == pytest.approx(k, rel=1e-12)
        assert var == pytest.approx(np.sum((a - k * e) ** 2) / e.sum() ** 2, rel=1e-12)



@pytest.mark.parametrize("k_true", [1.0, 3.0])
def test_the_lag_term_of_one_marker_has_expectation_k_minus_1_times_e(k_true):
    """The lag statistic of one marker (module docstring), Monte Carlo on the linear model
    through the adapter itself: 1000 independent tracks of 5 frames, the true prior error k P
    at every frame (the truth's process noise over an interval ``k Qd + (k - 1) Phi K R K^T
    Phi^T`` keeps it so), R white and right, the filter's gains; a constant map error b. The
    window's pairs (frames 3-5: the running mean of 1, 2 and 3 earlier innovations) have mean a
    = (k - 1) e: the window holds a + e against e, so its k is k_true."""
    from fiducial_ins_ros.core.adaptation import interval_transition
    from fiducial_ins_ros.core.rotations import A_matrix

    dt, n_frames, n = 1 / 30, 5, 1000
    A = A_matrix(X[6:9])
    Phi = interval_transition(np.eye(N_STATE), A, dt)
    Qd = np.diag(np.r_[[1e-8] * 3, [1e-5] * 3, [1e-7] * 3, [1e-8] * 3, [1e-9] * 3])
    Hm = H_markers(X, MARKERS[:1], CFG.D_CB).reshape(3, N_STATE)
    h = h_markers(X, MARKERS[:1], CFG.D_CB, CFG.r_B_CB)[0]
    Pm, Pp, S, K = [], [], [], []              # the filter's priors, posteriors, S, gains
    P0 = P.copy()
    for _ in range(n_frames):
        Si = Hm @ P0 @ Hm.T + R
        Ki = P0 @ Hm.T @ np.linalg.inv(Si)
        Pm.append(P0), S.append(Si), K.append(Ki)
        Pp.append((np.eye(N_STATE) - Ki @ Hm) @ P0)
        P0 = Phi @ Pp[-1] @ Phi.T + Qd
    rng = np.random.default_rng(1)
    LR = np.linalg.cholesky(R)
    e = np.linalg.cholesky(k_true * Pm[0]) @ rng.standard_normal((N_STATE, n))
    b = 2e-3 * rng.standard_normal((3, n))                      # the marker's map error
    nus = []
    for i in range(n_frames):
        nu = Hm @ e + LR @ rng.standard_normal((3, n)) + b
        nus.append(nu)
        Lq = np.linalg.cholesky(k_true * Qd + (k_true - 1) * Phi @ K[i] @ R @ K[i].T @ Phi.T
                                + 1e-30 * np.eye(N_STATE))
        e = Phi @ (e - K[i] @ nu) + Lq @ rng.standard_normal((N_STATE, n))
    ad = adapter(adapt_settle=0.0, adapt_window=1e6, adapt_time_constant=1e9)
    a_win, e_win = [], []
    for s in range(n):
        ad.hold()
        t0 = 10.0 * s
        for i in range(n_frames):
            t = t0 + i * dt
            nu = nus[i][:, s]
            frame = MarkerFrame(t, (MarkerObservation(0, h + nu, R, MARKERS[0]),))
            fu = FrameUpdate(t, (UpdateResult(0, nu, S[i], 0.0, True),))
            ad.observe(frame, fu, X, Pm[i], CFG.D_CB, None, Pp[i])
        a_win.extend(ad._a)
        e_win.extend(ad._e)
    assert ad.lag_pairs == 3 * n and len(a_win) == 3 * n
    a, ee = np.array(a_win) - np.array(e_win), np.array(e_win)      # the pairs' a and e
    assert np.all(ee > 0.0) and np.ptp(ee) > 0.0
    sigma = a.std() / math.sqrt(len(a))
    # b cancels up to the filter's response to it (order K H; a few % of e here)
    assert abs(a.mean() - (k_true - 1.0) * ee.mean()) < 4 * sigma + 0.05 * ee.mean(), \
        (a.mean(), ee.mean(), sigma)
