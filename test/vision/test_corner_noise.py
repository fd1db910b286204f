"""The corner noise from the four-corner fits' residuals (vision/corner_noise.py): the chi-square
statistics on synthetic corners, the running estimator, rendered images, the pipeline."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.pipeline import Pipeline, PipelineConfig
from fiducial_ins_ros.sim.profiles import RENDER_MEASUREMENT
from fiducial_ins_ros.sim.render import true_corners_px
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.corner_noise import (MEDIAN_CHI2_2, CornerNoiseConfig,
                                                  CornerNoiseEstimator, robust_chi2_scale)
from fiducial_ins_ros.vision.detector import Detections
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, solve_marker_positions


def _synthetic_corners(cam: CameraModel, n: int, rng: np.random.Generator,
                       z_range: tuple[float, float] = (0.6, 1.5)) -> np.ndarray:
    """Exact corners (n, 4, 2) [px] of 0.2 m squares at random poses ``z_range`` [m] in front
    of ``cam`` (0.6-1.5 m: edges of 40-110 px on the default camera), tilted up to 40 deg,
    projected through its full model."""
    from fiducial_ins_ros.vision.measurement import _exp_so3, marker_object_points

    X = marker_object_points(0.2)                                             # (4, 3)
    axis = rng.normal(size=(n, 3))
    axis[:, 2] = 0.0
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R = _exp_so3(axis * rng.uniform(0.0, math.radians(40.0), (n, 1)))
    z = rng.uniform(*z_range, n)
    t = np.column_stack((rng.uniform(-0.4, 0.4, n) * z, rng.uniform(-0.3, 0.3, n) * z, z))
    P = np.einsum("nij,kj->nki", R, X) + t[:, None, :]
    return cam.project(P.reshape(-1, 3)).reshape(n, 4, 2)


@pytest.mark.parametrize("cam", [CameraModel.from_fov(),
                                 CameraModel.from_fov(D=[-0.25, 0.07, 0.001, -0.0005, 0.0])],
                         ids=["pinhole", "plumb_bob"])
@pytest.mark.parametrize("sigma", [0.1, 0.3, 1.0])
def test_residuals_recover_the_corner_sigma_with_and_without_gross_outliers(cam, sigma):
    """Squares projected exactly, Gaussian corner noise of known sigma, the package's own fit:
    resid2 / sigma^2 is chi-square with 2 dof, so the estimate (with residual_factor 1: the
    corners here are independent) is within 3 % of sigma over 3,000 markers (the estimator's own
    standard error there: about 1.3 %), and within 4 % when 5 % of the markers are gross outliers
    (one corner 40 sigma off, a misdetection). Without the chi-square correction the median of
    resid2 / 2 says ln 2 sigma^2: 17 % low in sigma. Markers of 40-110 px, 70-130 px for 1 px
    noise: with 1 px on markers under 50 px the fit is no longer linear (and the planar pose
    ambiguity lets it pick the better of two minima), the residual falls below chi-square
    (measured mean 1.73 instead of 2 under 50 px, 1.81 at 50-70 px, 1.95-1.98 above 70 px)
    and the estimate is 4 % low over 40-110 px."""
    rng = np.random.default_rng(int(sigma * 100) + cam.is_distorted)
    n = 3000
    exact = _synthetic_corners(cam, n, rng, (0.5, 0.9) if sigma >= 1.0 else (0.6, 1.5))
    noisy = exact + rng.normal(0.0, sigma, exact.shape)
    sol = solve_marker_positions(cam, noisy, np.full(n, 0.2), sigma)
    assert sol.ok.mean() > 0.99
    r2 = sol.resid2[sol.ok]
    # the distribution: chi-square 2 dof (mean 2, median 2 ln 2) in units of sigma^2
    assert np.mean(r2) / sigma ** 2 == pytest.approx(2.0, rel=0.06)
    assert np.median(r2) / sigma ** 2 == pytest.approx(MEDIAN_CHI2_2, rel=0.06)
    s_hat = math.sqrt(robust_chi2_scale(r2))
    naive = math.sqrt(np.median(r2) / 2.0)
    print(f"sigma {sigma}: estimate {s_hat:.4f} ({s_hat / sigma - 1:+.1%}); median(resid2)/2: "
          f"{naive:.4f} ({naive / sigma - 1:+.1%})")
    assert s_hat == pytest.approx(sigma, rel=0.03)
    assert naive / sigma == pytest.approx(math.sqrt(math.log(2.0)), rel=0.04)
    # 5 % gross outliers: one corner of each moved by 40 sigma in a random direction
    bad = rng.random(n) < 0.05
    phi = rng.uniform(0, 2 * np.pi, bad.sum())
    noisy[bad, 0] += 40 * sigma * np.column_stack((np.cos(phi), np.sin(phi)))
    sol = solve_marker_positions(cam, noisy, np.full(n, 0.2), sigma)
    r2 = sol.resid2[sol.ok]
    s_out = math.sqrt(robust_chi2_scale(r2))
    plain = math.sqrt(np.mean(r2) / 2.0)
    print(f"  with 5 % outliers: estimate {s_out:.4f} ({s_out / sigma - 1:+.1%}); plain mean "
          f"{plain:.4f} ({plain / sigma - 1:+.1%})")
    assert s_out == pytest.approx(sigma, rel=0.04)
    assert plain > 2 * sigma                         # what the trimming saves


def _feed_chi2(est: CornerNoiseEstimator, k: float, n: int, rng, sigma_model: float = 0.05
               ) -> None:
    """n markers whose residuals say the true corner sigma is k times the model's (with the
    estimator's residual factor applied as a real camera would show it)."""
    f = est.config.residual_factor
    r2 = (k * f * sigma_model) ** 2 * rng.chisquare(2, n)
    est.feed(r2, np.full(n, sigma_model))


def test_estimator_prior_window_floor_and_robustness():
    """The estimate's blend with its prior, window, floor and robustness, with a prior at the
    model's own scale (start_scale 1; the default's start scale: the next test)."""
    rng = np.random.default_rng(3)
    cfg = CornerNoiseConfig(window=400, min_markers=50, prior_markers=20, update_every=50,
                            start_scale=1.0)
    est = CornerNoiseEstimator(cfg)
    assert est.scale == 1.0 and not est.active and est.sigma_px == cfg.prior_px
    _feed_chi2(est, 6.0, 49, rng)
    assert not est.active and est.scale == 1.0           # the prior until min_markers
    _feed_chi2(est, 6.0, 1, rng)
    assert est.active and est.n_markers == 50
    # the prior weighs as 20 markers of log k^2: log k^2 = (20 * 0 + 50 log 36) / 70 (up to
    # the sampling error)
    assert est.scale == pytest.approx(math.exp(50 * math.log(36) / 70) ** 0.5, rel=0.15)
    _feed_chi2(est, 6.0, 400, rng)
    assert est.n_markers == 400 and est.scale == pytest.approx(6.0, rel=0.08)
    # a window later the old noise is forgotten
    _feed_chi2(est, 2.0, 400, rng)
    assert est.scale == pytest.approx(2.0, rel=0.08)
    # one frame of misdetections (50 markers with 100x residuals) barely moves it
    before = est.scale
    _feed_chi2(est, 200.0, 50, rng)
    assert est.scale == pytest.approx(before, rel=0.1)
    # a camera far better than the model stops at the floor
    for _ in range(3):
        _feed_chi2(est, 1e-4, 400, rng)
    assert est.sigma_px == pytest.approx(cfg.floor_px)
    # non-finite input is ignored
    n0 = est.n_seen
    est.feed(np.array([np.nan, np.inf, -1.0]), np.array([0.05, 0.05, 0.05]))
    est.feed(np.array([1.0]), np.array([0.0]))
    assert est.n_seen == n0
    with pytest.raises(ConfigError):
        CornerNoiseConfig(mode="manual")


def test_until_measured_R_takes_the_start_scale_and_the_estimate_blends_from_it(
        measured_frames):
    """Mode auto, before min_markers: each refined marker's R (and its corners' covariance) is
    scaled by start_scale^2, the camera not measured yet; fixed: untouched. Once measured, the
    prior blended in is the start scale, geometrically: ten residuals of a camera at the model's
    scale give log k^2 = (10 log 2.5^2 + 10 log 1) / 20, a camera at k = 0.5 reads 0.5 after a
    window."""
    frame, report, _, _ = measured_frames[0]
    waiting = CornerNoiseEstimator(CornerNoiseConfig(min_markers=10 ** 6))
    assert waiting.config.start_scale == 2.5
    scaled = waiting.apply(frame, report)
    assert not waiting.active and len(frame.observations) > 0
    for a, b in zip(scaled.observations, frame.observations):
        np.testing.assert_allclose(a.R_C, b.R_C * 6.25, rtol=1e-12)
        if b.corners_cov is not None:
            f2 = waiting.config.residual_factor ** 2
            np.testing.assert_allclose(a.corners_cov, b.corners_cov * 6.25 * f2, rtol=1e-12)
    fixed = CornerNoiseEstimator(CornerNoiseConfig(mode="fixed", min_markers=10 ** 6))
    assert fixed.apply(frame, report) is frame
    rng = np.random.default_rng(5)
    est = CornerNoiseEstimator(CornerNoiseConfig(min_markers=10, update_every=10))
    _feed_chi2(est, 0.5, 1000, rng)             # better than the model: not held up by the prior
    expected = math.exp((10 * math.log(6.25) + 1000 * math.log(0.25)) / 1010 / 2)
    assert est.active and est.scale == pytest.approx(expected, rel=0.05)
    log_k2 = []
    for seed in range(40):                      # ten markers: the blend, over sampling noise
        e = CornerNoiseEstimator(CornerNoiseConfig(min_markers=10, update_every=10))
        _feed_chi2(e, 1.0, 10, np.random.default_rng(100 + seed))
        log_k2.append(math.log(e.scale ** 2))
    assert np.mean(log_k2) == pytest.approx(math.log(6.25) / 2, abs=0.15)


def test_estimate_depends_only_on_the_sequence_fed():
    """The same frames in the same order give the same numbers, bit for bit (what lets the node
    and the offline run agree); split into other frames the recomputations fall elsewhere, and
    the estimate differs by its drift within ``update_every`` markers only."""
    rng = np.random.default_rng(8)
    r2 = (0.3 * rng.normal(size=900)) ** 2 + (0.3 * rng.normal(size=900)) ** 2
    sig = np.full(900, 0.05)
    a, b, c = CornerNoiseEstimator(), CornerNoiseEstimator(), CornerNoiseEstimator()
    for k in range(0, 900, 9):
        a.feed(r2[k:k + 9], sig[k:k + 9])
        b.feed(r2[k:k + 9], sig[k:k + 9])
    for k in range(0, 900, 3):
        c.feed(r2[k:k + 3], sig[k:k + 3])
    assert a.scale == b.scale and a.n_markers == b.n_markers
    assert c.scale == pytest.approx(a.scale, rel=0.01)


@pytest.fixture(scope="module")
def measured_frames(dense_map, camera, rendered_frames):
    """Each rendered frame measured with the corner model calibrated on these renders (its shape
    is what the estimator scales): (frame, report, true corners by id, true r_C by id)."""
    m = MarkerMeasurer(dense_map, camera, RENDER_MEASUREMENT)
    out = []
    for image, D_CG, r in rendered_frames:
        ids, uv, r_C = true_corners_px(dense_map, camera, D_CG, r)
        frame, report = m.process(0.0, image)
        out.append((frame, report, dict(zip(ids.tolist(), uv)), dict(zip(ids.tolist(), r_C))))
    return out


def test_on_rendered_images_residuals_match_the_true_corner_error_and_r_C_stays_honest(
        measured_frames):
    """Rendered frames (another set than the calibration's): (a) the residual-based scale of
    the corner model against the true corner errors (mean square error per model variance):
    the ratio of the two sigmas, what the edge fit's correlated corner errors do to the
    residual, is measured at 0.96-1.01 on the calibration sets; (b) the r_C NEES with the
    self-estimated corner noise (auto, as the pipeline runs it) stays near 3, as the fixed
    model's does on these renders."""
    z, true = [], []
    est = CornerNoiseEstimator(CornerNoiseConfig(prior_px=RENDER_MEASUREMENT.sigma_px))
    nees_auto, nees_fixed = [], []
    for frame, report, uv, r_C in measured_frames:
        for r in report.results:
            if r.status == "ok" and r.refined:
                z.append(r.resid2_px2 / r.sigma_px ** 2)
                true.append(np.mean((r.corners - uv[r.marker_id]) ** 2) / r.sigma_px ** 2)
        scaled = est.apply(frame, report)
        for o, oa in zip(frame.observations, scaled.observations):
            e = o.r_C_iC - r_C[o.marker_id]
            nees_fixed.append(float(e @ np.linalg.solve(o.R_C, e)))
            if est.active:
                nees_auto.append(float(e @ np.linalg.solve(oa.R_C, e)))
    z, true = np.array(z), np.array(true)
    ratio = math.sqrt(robust_chi2_scale(z) / true.mean())
    median_only = math.sqrt(np.median(z) / MEDIAN_CHI2_2 / robust_chi2_scale(z))
    print(f"rendered: {z.size} markers; residual sigma / true RMS corner error {ratio:.3f}; "
          f"median step alone / trimmed mean {median_only:.2f}; model sigma / true RMS "
          f"{1 / math.sqrt(true.mean()):.2f}; estimate {est.sigma_px:.4f} px (x{est.scale:.3f});"
          f" r_C NEES auto {np.mean(nees_auto):.2f} fixed {np.mean(nees_fixed):.2f} "
          f"over {len(nees_auto)} / {len(nees_fixed)}")
    assert z.size >= 500
    assert 0.85 <= ratio <= 1.15
    assert 2.3 <= np.mean(nees_auto) <= 3.7
    assert 0.8 <= est.scale <= 1.2


def _pipeline_with_frames(mode: str):
    mm = MarkerMap.grid(5, 5, 0.5, 0.2)
    cam = CameraModel.from_fov()
    # the render-calibrated 0.045 px as the prior: the estimate must find the 0.5 px
    opts = PipelineConfig(corner_noise=CornerNoiseConfig(mode=mode, min_markers=50),
                          measurement=RENDER_MEASUREMENT)
    pipe = Pipeline(opts, mm, camera=cam)
    m = MarkerMeasurer(mm, cam, RENDER_MEASUREMENT)
    rng = np.random.default_rng(2)
    D = np.diag([1.0, -1.0, -1.0])
    applied = []
    for k in range(12):
        ids = np.arange(25)
        _, uv, _ = true_corners_px(mm, cam, D, np.array([0.01 * k, 0.0, 2.0]), ids=ids)
        keep = [i for i in range(len(ids)) if np.isfinite(uv[i]).all()]
        corners = uv[keep] + rng.normal(0.0, 0.5, uv[keep].shape)   # a real camera's 0.5 px
        frame, report = m.measure(0.1 * k, Detections(ids[keep], corners,
                                                      np.ones(len(keep), bool)))
        applied.append((frame, report))
        pipe.add_frame(frame, report)
    return pipe, applied


def test_pipeline_scales_R_in_auto_mode_and_reports_the_estimate_in_both_modes():
    pipe, frames = _pipeline_with_frames("auto")
    _, _, v = pipe.status()
    assert v["vision.corner_noise"] == "auto"
    assert v["vision.corner_sigma_markers"] >= 50
    # 0.5 px corner noise on exact squares (independent: the residual is 1/0.85 of the
    # consistent value's) -> about 0.5 * 0.85 = 0.43 px
    assert v["vision.corner_sigma_px"] == pytest.approx(0.5 * 0.85, rel=0.15)
    assert v["vision.corner_sigma_edge_px"] == pytest.approx(pipe.corner_noise.scale * 1.43)
    last_frame, last_report = frames[-1]
    applied = pipe.corner_noise.apply(last_frame, last_report)       # what add_frame did
    k2 = pipe.corner_noise.scale ** 2
    for a, b in zip(applied.observations, last_frame.observations):
        np.testing.assert_allclose(a.R_C, b.R_C * k2)
    fixed, _ = _pipeline_with_frames("fixed")
    _, _, vf = fixed.status()
    assert vf["vision.corner_noise"] == "fixed"
    assert vf["vision.corner_sigma_px"] == pytest.approx(v["vision.corner_sigma_px"], rel=1e-9)
    assert fixed.corner_noise.apply(last_frame, last_report) is last_frame   # R untouched


def test_params_select_the_mode_and_window():
    o = PipelineConfig.from_params({"vision.corner_noise": "fixed", "vision.sigma_px": 0.3,
                                    "vision.sigma_edge_px": 2.0,
                                    "vision.corner_noise_window": 500})
    assert o.corner_noise.mode == "fixed" and o.corner_noise.window == 500
    pipe = Pipeline(o, MarkerMap.grid(2, 2, 1.0, 0.2))
    _, _, v = pipe.status()          # the prior: the measurement's model
    assert (v["vision.corner_sigma_px"], v["vision.corner_sigma_edge_px"]) == (0.3, 2.0)
    assert v["vision.corner_sigma_markers"] == 0
    assert PipelineConfig.from_params({}).corner_noise.mode == "auto"


def test_the_estimate_is_the_same_whether_detection_runs_in_a_worker_or_in_process(
        dense_map, camera, rendered_frames):
    """The residuals travel back in the PackedFrame, and the estimator runs where frames are
    applied: a worker process and in-process measurement give the same residuals, the same
    estimate and the same scaled R, bit for bit."""
    from fiducial_ins_ros.detection_worker import DetectorProcess
    from fiducial_ins_ros.vision.measurement import MeasurementConfig

    images = [image for image, _, _ in rendered_frames[:12]]
    local = MarkerMeasurer(dense_map, camera)
    w = DetectorProcess(dense_map, MeasurementConfig(), slots=2)
    try:
        got = {}
        for k, image in enumerate(images):          # one at a time: each answer in turn
            assert w.submit(k, 0.1 * k, image, camera)
            kind, job, *result = w.recv()
            assert kind == "ok" and job == k, result
            got[k] = result
    finally:
        w.close()
    a, b = CornerNoiseEstimator(), CornerNoiseEstimator()
    for i, image in enumerate(images):
        f_w, r_w = got[i]
        f_l, r_l = local.process(0.1 * i, image)
        for x, y in zip(r_w.results, r_l.results):
            assert (x.resid2_px2, x.sigma_px, x.refined) == (y.resid2_px2, y.sigma_px, y.refined) \
                or (x.status == y.status != "ok" and math.isnan(x.resid2_px2))
        s_w, s_l = a.apply(f_w, r_w), b.apply(f_l, r_l)
        for x, y in zip(s_w.observations, s_l.observations):
            assert np.array_equal(x.R_C, y.R_C)
    assert a.active and a.scale == b.scale and a.n_markers == b.n_markers


def test_a_report_that_is_not_the_frames_is_refused(measured_frames):
    from fiducial_ins_ros.errors import InputRejected

    frame, report = next((f, r) for f, r, _, _ in measured_frames if len(f.observations) >= 3)
    one = type(report)(report.t, report.results[:1], {})        # another frame's report
    est = CornerNoiseEstimator()
    with pytest.raises(InputRejected, match="not the report of this frame"):
        est.apply(frame, one)
    assert est.n_seen == 0
