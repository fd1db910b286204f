"""The corners measurement (``update.measurement: corners``, core/corners.py): the prediction
equals what the vision measures from exact corners (through a distorted lens too), the analytic
Jacobians equal central differences, the 8-dof NIS is chi-square, one marker observes yaw, the
gate, the iterated update, bad input, and no marker-yaw term beside the corners."""
import math

import numpy as np
import pytest
from filter_reference import D1

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.corners import corner_noise, corners_G, has_corners, linearize_corners
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.fusion import marker_update
from fiducial_ins_ros.core.jit import AVAILABLE as JIT_AVAILABLE
from fiducial_ins_ros.core.measurements import MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.rotations import euler_to_D
from fiducial_ins_ros.core.state import ATT, N_STATE, POS
from fiducial_ins_ros.core.update_kernel import block_nis

D_CB = D1(np.pi)
R_B_CB = np.array([0.02, -0.01, -0.03])
C_C = D_CB @ R_B_CB
SIZE = 0.2


def _state(rng, height=1.5):
    x = np.zeros(N_STATE)
    x[POS] = rng.normal(0.0, 0.3, 3) + [0.0, 0.0, height]
    x[ATT] = rng.normal(0.0, 0.15, 3)
    return x


def _marker(rng):
    """A marker below the camera, tilted a little off the floor."""
    return rng.normal(0.0, 0.3, 3) * [1, 1, 0.1], euler_to_D(rng.normal(0.0, 0.2, 3)).T


def _h(x, r, R, s=SIZE):
    return linearize_corners(x, r[None], R[None], np.array([s]), D_CB, R_B_CB)[0][0]


def test_the_prediction_is_what_the_vision_measures_from_exact_corners():
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.detector import Detections
    from fiducial_ins_ros.vision.markers import Marker, MarkerMap
    from fiducial_ins_ros.vision.measurement import MarkerMeasurer

    rng = np.random.default_rng(1)
    cameras = [CameraModel.from_fov(),
               CameraModel.from_fov(D=[-0.28, 0.09, 1e-3, -5e-4, -0.012]),
               CameraModel.from_fov(D=[0.05, -0.01, 0.002, -0.001], distortion_model="equidistant")]
    for camera in cameras:
        for _ in range(5):
            x = _state(rng)
            r, R = _marker(rng)
            m = Marker(7, r, SIZE, R)
            mmap = MarkerMap("DICT_APRILTAG_36h11", SIZE, {7: m})
            D_CG = D_CB @ euler_to_D(x[ATT])
            p_C = (m.corners_G() - x[POS]) @ D_CG.T - C_C
            uv = camera.project(p_C)
            frame, report = MarkerMeasurer(mmap, camera).measure(
                0.0, Detections(np.array([7]), uv[None], np.ones(1, bool)))
            assert report.results[0].status == "ok"
            o = frame.observations[0]
            assert has_corners(o) and o.size == SIZE
            np.testing.assert_allclose(o.corners_n.ravel(), _h(x, r, R), atol=1e-9)
            np.testing.assert_allclose(o.corners_cov, o.corners_cov.T)
            assert np.all(np.linalg.eigvalsh(o.corners_cov) > 0)


def test_the_corner_covariance_is_the_pixel_noise_through_the_lens():
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.measurement import normalized_corner_cov, normalized_points

    plain = CameraModel.from_fov()
    xn = np.array([[[0.1, -0.2], [0.3, 0.1], [-0.4, 0.3], [0.0, 0.0]]])
    np.testing.assert_allclose(normalized_corner_cov(plain, xn, 0.5)[0, 1],
                               np.eye(2) * (0.5 / plain.fx) ** 2, rtol=1e-12)
    fish = CameraModel.from_fov(D=[0.05, -0.01, 0.002, -0.001], distortion_model="equidistant")
    uv = fish.project(np.column_stack((xn.reshape(-1, 2), np.ones(4)))).reshape(1, 4, 2)
    cov = normalized_corner_cov(fish, xn, 1.0)
    # first order: a pixel step dp moves the normalised corner by J^-1 dp, so cov = J^-1 J^-T
    for k in range(4):
        Jinv = np.zeros((2, 2))
        for a in range(2):
            d = np.zeros((1, 4, 2))
            d[0, k, a] = 1e-3
            Jinv[:, a] = (normalized_points(fish, uv + d) - normalized_points(fish, uv - d))[0, k] / 2e-3
        np.testing.assert_allclose(cov[0, k], Jinv @ Jinv.T, rtol=1e-5)


def test_the_jacobians_are_the_derivatives():
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = _state(rng)
        r, R = _marker(rng)
        h, H, J_m = linearize_corners(x, r[None], R[None], np.array([SIZE]), D_CB, R_B_CB)
        num = np.zeros((8, N_STATE))
        for k in range(N_STATE):
            d = np.zeros(N_STATE)
            d[k] = 1e-6
            num[:, k] = (_h(x + d, r, R) - _h(x - d, r, R)) / 2e-6
        np.testing.assert_allclose(H[0], num, atol=1e-7)
        assert not H[0][:, 3:6].any() and not H[0][:, 9:].any()
        num_m = np.zeros((8, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-6
            num_m[:, k] = (_h(x, r + d, R) - _h(x, r - d, R)) / 2e-6
        np.testing.assert_allclose(J_m[0], num_m, atol=1e-7)
        np.testing.assert_allclose(corners_G(r[None], R[None], [SIZE])[0].mean(0), r, atol=1e-15)


def test_block_nis_and_map_noise():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 8, 8))
    S = A @ A.transpose(0, 2, 1) + np.eye(8)
    nu = rng.normal(size=(4, 8))
    want = [float(n @ np.linalg.solve(s, n)) for s, n in zip(S, nu)]
    np.testing.assert_allclose(block_nis(S, nu), want, rtol=1e-12)
    S[2] = -S[2]                                   # not positive definite: inf, the rest kept
    got = block_nis(S, nu)
    assert got[2] == math.inf and np.allclose(got[[0, 1, 3]], np.array(want)[[0, 1, 3]])
    J = rng.normal(size=(1, 8, 3))
    R = corner_noise(np.eye(8)[None] * 1e-6, J, 0.003)
    np.testing.assert_allclose(R[0], np.eye(8) * 1e-6 + 9e-6 * J[0] @ J[0].T, rtol=1e-12)


def _obs(x, r, R, rng, sigma_n=1e-3, marker_id=1, r_map=None):
    """Corners of marker (r, R) seen from x with N(0, sigma_n^2) noise per coordinate."""
    y = _h(x, r, R) + rng.normal(0.0, sigma_n, 8)
    r_map = r if r_map is None else r_map
    return MarkerObservation(marker_id, np.zeros(3), np.eye(3), r_map, None, R, None,
                             y.reshape(4, 2), np.eye(8) * sigma_n ** 2, SIZE)


def _corner_config(**extra):
    return EstimatorConfig.from_params({"update.measurement": "corners", "map.position_sigma": 0.0,
                                        "camera.position_in_body": R_B_CB.tolist(), **extra})


def test_the_8_dof_nis_is_chi_square_and_the_update_is_consistent():
    rng = np.random.default_rng(4)
    x_true = np.zeros(N_STATE)
    x_true[POS] = [0.1, -0.2, 1.5]
    x_true[ATT] = [0.05, -0.03, 0.4]
    r, R = np.array([0.3, 0.1, 0.0]), np.eye(3)
    P = np.diag(np.r_[np.full(3, 0.01), np.full(3, 0.1), np.full(3, 0.01), np.full(6, 0.01)] ** 2)
    L = np.linalg.cholesky(P)
    ekf = Ekf(_corner_config())
    nis, nees = [], []
    for _ in range(400):
        x0 = x_true + L @ rng.standard_normal(N_STATE)
        ekf.initialize(0.0, x0, P)
        fu = ekf.update(MarkerFrame(0.0, (_obs(x_true, r, R, rng, 2e-3),)))
        res = fu.results[0]
        assert res.dof == 8 and res.innovation.shape == (8,) and res.S.shape == (8, 8)
        nis.append(res.nis)
        if not res.accepted:                       # the gate's 0.1 %
            continue
        assert fu.dof_accepted == 8
        e = (ekf.x - x_true)[np.r_[POS, ATT]]
        nees.append(float(e @ np.linalg.solve(ekf.P[np.ix_(np.r_[POS, ATT], np.r_[POS, ATT])], e)))
    # chi-square 8: mean 8, sd of the mean sqrt(16 / 400) = 0.2; pose NEES 6 dof: sd 0.17
    assert abs(np.mean(nis) - 8.0) < 0.7 and len(nees) >= 395
    assert abs(np.mean(nees) - 6.0) < 0.6


def test_one_marker_observes_yaw_where_its_position_alone_does_not():
    rng = np.random.default_rng(5)
    x_true = np.zeros(N_STATE)
    x_true[POS] = [0.0, 0.0, 1.2]
    x_true[ATT] = [0.0, 0.0, 0.3]
    r, R = np.array([0.2, 0.1, 0.0]), np.eye(3)
    P0 = np.diag(np.r_[np.full(3, 0.05), np.full(3, 0.1), [0.02, 0.02, 0.2], np.full(6, 0.01)] ** 2)
    x0 = x_true.copy()
    x0[8] += 0.15                                  # 8.6 deg of yaw error
    x0[POS] += [0.03, -0.02, 0.01]
    sig = {}
    for mode in ("corners", "position"):
        ekf = Ekf(_corner_config(**{"update.measurement": mode, "update.marker_yaw": False}))
        ekf.initialize(0.0, x0, P0)
        for _ in range(30):
            o = _obs(x_true, r, R, rng, 1e-3)
            p_C = D_CB @ (euler_to_D(x_true[ATT]) @ (r - x_true[POS])) - C_C
            o = MarkerObservation(1, p_C + rng.normal(0, 1e-3, 3), np.eye(3) * 1e-6, r, None, R,
                                  None, o.corners_n, o.corners_cov, SIZE)
            assert ekf.update(MarkerFrame(0.0, (o,))).results[0].accepted
        sig[mode] = math.degrees(math.sqrt(ekf.P[8, 8]))
        if mode == "corners":
            assert abs(math.degrees(ekf.x[8] - x_true[8])) < 0.2
            assert abs(ekf.x[8] - x_true[8]) < 3.0 * math.sqrt(ekf.P[8, 8])
            assert ekf.counters["update_iterated"] >= 1        # the first, large correction
    assert sig["corners"] < 0.1 and sig["position"] > 20.0 * sig["corners"]  # only the prior


def test_a_wrong_map_entry_and_bad_input_are_rejected_and_leave_the_state():
    rng = np.random.default_rng(6)
    x = _state(rng)
    r, R = np.array([0.2, 0.1, 0.0]), np.eye(3)
    ekf = Ekf(_corner_config())
    P = np.eye(N_STATE) * 1e-4
    ekf.initialize(0.0, x, P)
    wrong = _obs(x, r, R, rng, 1e-3, marker_id=3, r_map=r + [0.5, 0.0, 0.0])
    fu = ekf.update(MarkerFrame(0.0, (wrong,)))
    assert fu.results[0].reason == "marker_gated" and fu.results[0].dof == 8
    assert ekf.counters["marker_gated"] == 1 and np.array_equal(ekf.x, x)
    good = _obs(x, r, R, rng, 1e-3)
    bad_y = good.corners_n.copy()
    bad_y[1, 0] = np.nan
    nan_obs = MarkerObservation(4, good.r_C_iC, good.R_C, r, None, R, None, bad_y,
                                good.corners_cov, SIZE)
    neg_obs = MarkerObservation(5, good.r_C_iC, good.R_C, r, None, R, None, good.corners_n,
                                -good.corners_cov, SIZE)
    flat_map = MarkerObservation(6, good.r_C_iC, good.R_C, r[:2], None, R, None, good.corners_n,
                                 good.corners_cov, SIZE)          # a mapped position of 2 numbers
    inf_size = MarkerObservation(7, good.r_C_iC, good.R_C, r, None, R, None, good.corners_n,
                                 good.corners_cov, math.inf)
    fu = ekf.update(MarkerFrame(0.0, (nan_obs, neg_obs, flat_map, inf_size)))
    assert [r_.reason for r_ in fu.results] == ["marker_non_finite", "marker_covariance_not_positive",
                                                "marker_bad_shape", "marker_non_finite"]
    # good corners, broken position measurement (7) (which the monitor and the adaptation read
    # for every accepted marker): rejected by reason, not accepted (a missing R_C raised
    # ValueError in the monitor, a NaN one filled its window with inf)
    nan_R = MarkerObservation(8, good.r_C_iC, good.R_C * np.nan, r, None, R, None,
                              good.corners_n, good.corners_cov, SIZE)
    neg_R = MarkerObservation(9, good.r_C_iC, -good.R_C, r, None, R, None, good.corners_n,
                              good.corners_cov, SIZE)
    no_R = MarkerObservation(10, good.r_C_iC, None, r, None, R, None, good.corners_n,
                             good.corners_cov, SIZE)
    fu = ekf.update(MarkerFrame(0.0, (nan_R, neg_R, no_R)))
    assert [r_.reason for r_ in fu.results] == ["marker_non_finite", "marker_covariance_not_positive",
                                                "marker_bad_shape"]
    assert not any(r_.accepted for r_ in fu.results)
    assert np.array_equal(ekf.x, x) and np.array_equal(ekf.P, P)
    # a marker the state puts behind the camera cannot be predicted: gated, no NaN anywhere
    below = x.copy()
    below[2] = -1.0                                # the camera under the floor, looking down
    ekf.initialize(0.0, below, P)
    fu = ekf.update(MarkerFrame(0.0, (good,)))
    assert not fu.results[0].accepted and np.all(np.isfinite(ekf.x))


def test_observations_without_corners_keep_measurement_7_and_its_yaw_term(monkeypatch):
    rng = np.random.default_rng(7)
    x = _state(rng)
    r, R = np.array([0.2, 0.1, 0.0]), np.eye(3)
    ekf = Ekf(_corner_config(**{"update.marker_yaw": True}))
    ekf.initialize(0.0, x, np.eye(N_STATE) * 1e-4)
    calls = []
    monkeypatch.setattr(Ekf, "update_marker_yaw", lambda self, obs: calls.append(len(obs)) or 0)
    with_c = _obs(x, r, R, rng, 1e-3, marker_id=1)
    p_C = D_CB @ (euler_to_D(x[ATT]) @ (r - x[POS])) - C_C
    plain = MarkerObservation(2, p_C, np.eye(3) * 1e-6, r, None, R, None)
    fu = marker_update(ekf, MarkerFrame(0.0, (with_c,)))
    assert fu.results[0].dof == 8 and calls == []          # the corners carry the yaw already
    fu = marker_update(ekf, MarkerFrame(0.0, (plain, with_c)))
    assert [r_.dof for r_ in fu.results] == [3, 8] and all(r_.accepted for r_ in fu.results)
    assert fu.dof_accepted == 11 and calls == [1]          # the position-only marker's yaw


def test_corner_noise_scaling_scales_the_corner_covariance_to_the_residuals_sigma():
    from fiducial_ins_ros.vision.corner_noise import CornerNoiseConfig, CornerNoiseEstimator
    from fiducial_ins_ros.vision.measurement import MarkerResult

    rng = np.random.default_rng(8)
    x = _state(rng)
    r, R = _marker(rng)
    o = _obs(x, r, R, rng)
    o = MarkerObservation(1, o.r_C_iC, o.R_C, r, np.eye(3), R, np.eye(6), o.corners_n,
                          o.corners_cov, SIZE)
    est = CornerNoiseEstimator(CornerNoiseConfig(min_markers=1, prior_markers=0, update_every=1))
    report = type("Report", (), {"results": (MarkerResult(1, np.zeros((4, 2)), "ok", o.r_C_iC,
                                                          o.R_C, 8.0, 1.0, True),)})()
    out = est.apply(MarkerFrame(0.0, (o,)), report).observations[0]
    k2 = est.scale ** 2
    assert k2 != pytest.approx(1.0)
    np.testing.assert_allclose(out.corners_cov, o.corners_cov * k2 * est.config.residual_factor ** 2)
    np.testing.assert_allclose(out.R_C, o.R_C * k2)
    assert out.size == SIZE and out.corners_n is o.corners_n


def test_the_recovery_monitor_counts_8_dof_per_marker_measured_by_its_corners():
    """15 frames of one accepted marker with NIS 40: 5 per dof for corners (8 dof: not above
    the monitor's 6 per dof, but above the chi-square tail over the window: the bias
    covariance is inflated); counted as 3 dof it would read 13 per dof and seek a recovery."""
    from fiducial_ins_ros.core.ekf import FrameUpdate, UpdateResult
    from fiducial_ins_ros.core.recovery import RecoveryMonitor

    rng = np.random.default_rng(9)
    x = _state(rng)
    r, R = np.array([0.2, 0.1, 0.0]), np.eye(3)
    monitor = RecoveryMonitor(_corner_config())
    actions = []
    for k in range(15):
        frame = MarkerFrame(k / 30.0, (_obs(x, r, R, rng),))
        fu = FrameUpdate(frame.t, (UpdateResult(1, np.zeros(8), np.eye(8), 40.0, True, None, 8),))
        actions.append(monitor.check(frame, fu))
    assert all(a is None for a in actions[:-1]) and actions[-1].kind == "inflate"


def test_the_compiled_corner_kernels_equal_their_plain_source_and_the_numpy_forms():
    """issue 15: the corners' linearisation, noise and finiteness checks run compiled (numba)
    from the same source the plain path runs; both equal the vectorised numpy forms they
    replaced (Pi_k dp_C/dx by broadcasting, C + sigma^2 J J^T, np.isfinite)."""
    from fiducial_ins_ros.core import corners
    from fiducial_ins_ros.core.model import linearize_markers

    rng = np.random.default_rng(11)
    for q in (1, 3, 7):
        x = _state(rng)
        r, R = zip(*(_marker(rng) for _ in range(q)))
        r, R, s = np.array(r), np.array(R), rng.uniform(0.1, 0.3, q)
        local = s.reshape(-1, 1, 1) * corners.UNIT_CORNERS
        P_G = (r[:, None, :] + local @ R.transpose(0, 2, 1)).reshape(-1, 3)
        p_C, Hp = linearize_markers(x, P_G, D_CB, R_B_CB)
        Hp = Hp.reshape(-1, 3, N_STATE)
        iz = 1.0 / p_C[:, 2]
        Pi = np.zeros((4 * q, 2, 3))
        Pi[:, 0, 0] = Pi[:, 1, 1] = iz
        Pi[:, 0, 2], Pi[:, 1, 2] = -p_C[:, 0] * iz * iz, -p_C[:, 1] * iz * iz
        want = ((p_C[:, :2] * iz[:, None]).reshape(q, 8), (Pi @ Hp).reshape(q, 8, N_STATE),
                -(Pi @ Hp[:, :, POS]).reshape(q, 8, 3))
        args = (x, r, R, s, D_CB, C_C)
        for got in (corners.project_corners(*args), corners._project_corners(*args)):
            for g, w in zip(got, want):
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(corners_G(r, R, s).reshape(-1, 3), P_G, rtol=0, atol=1e-15)
        J, C = want[2], np.repeat(np.eye(8)[None], q, axis=0) * 1e-6
        R8 = C + 9e-6 * J @ J.transpose(0, 2, 1)
        for f in (corners.corner_noise_blocks, corners._corner_noise_blocks):
            np.testing.assert_allclose(f(C, J, 0.003), 0.5 * (R8 + R8.transpose(0, 2, 1)),
                                       rtol=1e-13, atol=1e-20)
            np.testing.assert_array_equal(f(C, J, 0.0), C)
    arrays = [np.ones((4, 8)), np.repeat(np.eye(8)[None], 4, axis=0), np.zeros((4, 3)),
              np.repeat(np.eye(3)[None], 4, axis=0), np.full(4, SIZE)]
    for f in (corners.finite_markers, corners.finite_markers_c):
        assert f(*arrays).tolist() == [True] * 4
        for k, bad in enumerate((np.nan, np.inf, -np.inf, np.nan, np.inf)):
            a = [v.copy() for v in arrays]
            a[k].reshape(4, -1)[k % 4, -1] = bad
            assert f(*a).tolist() == [i != k % 4 for i in range(4)]


@pytest.mark.skipif(not JIT_AVAILABLE, reason="numba is not installed")
def test_a_corners_filter_with_adaptation_has_compiled_what_its_first_frame_calls():
    """The warm-up of Ekf and of the adaptation covers the corner kernels with the layouts the
    update passes them: the first frame compiles nothing (that would hold the GIL)."""
    from dataclasses import replace

    from fiducial_ins_ros.core import adaptation, corners, update_kernel
    from fiducial_ins_ros.core.fusion import FusionEstimator
    from test_pinned_run import run

    kernels = [corners._project_corners, corners._corner_noise_blocks, corners.finite_markers_c,
               update_kernel.innovation_blocks_c, update_kernel.positive_definite_blocks_c,
               update_kernel.gate_blocks_c, update_kernel.sequential_update_c,
               adaptation._cross_terms_c, adaptation._window_ratio_c]
    FusionEstimator(replace(EstimatorConfig.default(), adapt_process_noise=True))  # warm-ups
    before = [len(k.signatures) for k in kernels]
    est, _, _ = run(1.5)
    assert est.adapter.updates > 0
    assert [len(k.signatures) for k in kernels] == before
