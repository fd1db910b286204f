"""From detected corners to the seed's measurement (7): r_C^{i/C} and its covariance R.

For each detected, mapped marker i the four corner pixels are turned into the position of the
marker's centre relative to the camera, in camera (optical) coordinates, ``r_C_iC`` (the
translation vector of the marker pose), with IPPE for a square (the algorithm of
``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)``, closed form, here vectorised over the markers of a frame:
one solvePnP call per marker cost more than the rest of the measurement) followed by
Gauss-Newton steps on the reprojection error in the raw pixels (the maximum-likelihood pose for
isotropic Gaussian corner noise; vectorised over the markers of a frame, which is 5x cheaper
than one ``solvePnPRefineLM`` call per marker), using the marker's own size from the map and the
camera's distortion: the corners are undistorted (``cv2.undistortPoints``, or
``cv2.fisheye.undistortPoints`` for equidistant) for the IPPE start and the Gauss-Newton steps
use the full model. In a tracked frame the start is instead the frame's camera pose (SQPnP over
its verified quads, :func:`~.tracking.camera_pose`) composed with each marker's mapped pose:
within the corner noise of the marker's own optimum, and it saves IPPE (a third of the solve).

Covariance (the R of (7)): the corner pixels are modelled as independent with standard
deviation ``sigma(e) = sqrt(sigma_px^2 + (sigma_edge_px / e)^2)`` per coordinate, e the marker's
mean edge length [px]: the edge-line fit averages more pixels on larger markers, so the corner
noise falls with size down to a floor. With J the 8 x 6 Jacobian of the four reprojected
(distorted) corners with respect to the pose (small rotation, translation), the Gauss-Newton
covariance of the pose is ``sigma^2 (J^T J)^-1``; its translation block is then rescaled along
and across the line of sight, ``R_C = S C S`` with ``S = k_los P + k_lat (I - P)``, P the
projector on the line of sight. The two factors are calibrated, because the corner errors of an
edge-line fit are correlated (two corners share each line, and an edge's error is largely
common to all its profiles): both the quad's centre (k_lat < 1) and its size (k_los < 1) are
better known than independent corners imply. J is analytic for an undistorted camera and
otherwise computed by central differences through :meth:`CameraModel.project` (so every
distortion model is handled the same way), for all markers of a frame (or of a batch of frames,
:meth:`MarkerMeasurer.process_many`) at once. ``sigma_px`` was calibrated on rendered
images against the true corners: RMS corner error 0.10 px at 12-20 px edges, 0.071 at 20-30,
0.051 at 30-50, 0.048 above 50 (test/vision/test_measurement.py checks the resulting NEES).
Real cameras are noisier (0.07-0.5 px measured on the recordings in ../shared/real): the fit's
residual (2 dof per marker) measures it, and each result carries it (``resid2_px2``, with the
``sigma_px`` its R was computed with), so that :class:`~.corner_noise.CornerNoiseEstimator`
can scale R where the frames are applied (the pipeline does, with ``vision.corner_noise:
auto``).

Rejections (counted per reason in :class:`FrameReport`): ``unmapped`` id not in the map,
``duplicate`` the same id more than once in a frame (all copies rejected: one of them is a
misdetection or a second physical copy and there is no telling which), ``too_small`` marker
edge below ``min_edge_px``, ``too_far`` range beyond ``max_range_m`` (or behind the camera),
``too_oblique`` angle between the marker normal and the line of sight above
``max_view_angle_deg``, ``pnp_failed`` no finite pose or a singular Jacobian, ``bad_image`` the
image itself is unusable (wrong type, shape or size). No rclpy here.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Sequence

import numpy as np

try:                                # np.linalg.solve's and inv's own gufuncs (_solve, _inv)
    from numpy.linalg import _umath_linalg
except ImportError:                 # pragma: no cover - a numpy without the module
    _umath_linalg = None

from ..core.measurements import UNIT_CORNERS, MarkerFrame
from ..errors import ConfigError, InputRejected
from .camera import CameraModel
from .detector import (_all, _any, _max, _min, _sum, Detections, DetectorConfig, MarkerDetector,
                       check_mono_image, undistort_pixels, unit_square_homography)
from .markers import MarkerMap
from .packed import (_NO_CORNERS, ACCEPTED_ONLY, SOL, SOL_COLUMNS, FrameReport, MarkerResult,
                     PackedFrame, unpack_frame)
from .tracking import (MarkerTable, TrackInfo, TrackingConfig, TrackPrior, camera_pose,
                       predict_quads)

__all__ = ["MeasurementConfig", "MarkerResult", "FrameReport", "MarkerMeasurer",
           "MarkerSolutions", "PackedFrame", "REJECTION_REASONS", "marker_object_points",
           "solve_marker_positions", "unpack_frame"]

REJECTION_REASONS = ("bad_image", "unmapped", "duplicate", "too_small", "too_far",
                     "too_oblique", "pnp_failed")


@dataclass(frozen=True)
class MeasurementConfig:
    """sigma_px, sigma_edge_px: corner noise model ``sqrt(sigma_px^2 + (sigma_edge_px / e)^2)``
    per pixel coordinate [px], e the mean edge [px]. Defaults for real cameras (issue 11), the
    prior of the pipeline's estimate from the fit residuals (:mod:`.corner_noise`, which scales
    this shape): sigma_px 0.2, sigma_edge_px 10, i.e. 0.54 / 0.39 / 0.28 px at 20 / 30 / 50 px
    edges (real corner noise is 0.1-1 px: 0.05-0.24 px fit residuals on sharp real photographs,
    more for small tags, under motion and on fisheye lenses; on the real tagslam_test_16 corners
    a size-dependent prior lets the estimate reach r_C NEES 1.7 where a flat 0.5 px gives 1.1);
    the package's own renders need only 0.045 and 1.43 (calibrated on rendered 640x480 images
    with 2 DN noise and 0.5 px blur); k_los, k_lat: scale
    of the standard deviation along and across the line of sight (calibrated: 0.73-0.77 and
    0.56-0.62 on two sets of 100 rendered frames other than the test's, after the renderer's
    texture levels were made edge-aligned; a third set gives NEES mean 3.18. The NEES is
    heavier-tailed than chi-square: median about 0.55 against 2.37, i.e. most markers are
    better than R says and a few, mostly axis-aligned small ones, worse; with the fit-residual
    corner noise the same factors give an r_C NEES of 2.1 on the real tagslam_test_16 and
    fiducials_aruco corners, test/vision/test_real_data.py); sigma_unrefined_px:
    corner noise of a marker whose edge refinement failed (raw contour corners); max_range_m: reject
    markers farther than this [m]; min_edge_px: reject markers whose shortest edge is shorter
    [px]; max_view_angle_deg: reject markers seen more obliquely [deg]; tracking: measuring
    the markers where the previous frames predict them (:mod:`.tracking`)."""

    sigma_px: float = 0.2
    sigma_edge_px: float = 10.0
    k_los: float = 0.75
    k_lat: float = 0.59
    sigma_unrefined_px: float = 1.0
    max_range_m: float = 15.0
    min_edge_px: float = 12.0
    max_view_angle_deg: float = 75.0
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def corner_sigma(self, edge_px: np.ndarray) -> np.ndarray:
        """Corner noise standard deviation [px] for markers of mean edge ``edge_px``."""
        e = np.maximum(np.asarray(edge_px, float), 1.0)
        return np.sqrt(self.sigma_px ** 2 + (self.sigma_edge_px / e) ** 2)

    def __post_init__(self) -> None:
        if not (self.sigma_px > 0 and self.sigma_edge_px >= 0 and self.max_range_m > 0 and self.min_edge_px >= 0
                and 0 < self.max_view_angle_deg <= 90):
            raise ConfigError("measurement config: need sigma_px > 0, max_range_m > 0, "
                              "min_edge_px >= 0 and 0 < max_view_angle_deg <= 90; got "
                              f"{self}")


def marker_object_points(size: float) -> np.ndarray:
    """Corners (4, 3) in the marker frame in OpenCV order, as SOLVEPNP_IPPE_SQUARE requires."""
    return float(size) * UNIT_CORNERS


_GN_TOL_PX = 5e-2
"""Gauss-Newton stops for a marker once a step moved its corners by less than this [px]: a
sixth of the lowest real corner noise (0.3-1 px), and the step after one of under 0.05 px is
smaller still (the error falls quadratically from IPPE's start), so stopping there moves r_C
by a few thousandths of its sigma (bench_tracking's tracked markers: 99th percentile 0.002,
at most 0.05 of sigma_px 0.2's R_C, against fully converged; tagslam_test_16's 1471 real
detections at sigma_px 0.5: median 2.5e-5, 99th percentile 0.021, at most 0.053 of sigma,
against 0.0067 and 0.021 at 0.01 px); at 0.01 px one marker of a frame's ~5 nearly always
took a second step (1.9 steps a frame against 1.05)."""


class MarkerSolutions(NamedTuple):
    """What :func:`solve_marker_positions` found for n markers (NaN where ``ok`` is False).

    r_C_iC (n, 3) [m]; R_C (n, 3, 3) [m^2] for the given corner sigma; R_CM (n, 3, 3) marker
    attitudes; ok (n,) bool; resid2 (n,) [px^2]: the final sum of squared reprojection errors
    over the 8 corner coordinates. The fit has 6 parameters, so for independent Gaussian corner
    noise of sigma resid2 / sigma^2 is chi-square with 2 dof (:mod:`.corner_noise`); pose_cov
    (n, 6, 6): the full pose covariance ``sigma^2 (J^T J)^-1`` over ``[dphi, dt]``, a rotation
    ``R_CM <- exp([dphi x]) R_CM`` and a translation of r_C, both in C (the single-marker pose
    fix of the filter's start-up and the marker-yaw update read it)."""

    r_C_iC: np.ndarray
    R_C: np.ndarray
    R_CM: np.ndarray
    ok: np.ndarray
    resid2: np.ndarray
    pose_cov: np.ndarray


def solve_marker_positions(camera: CameraModel, corners: np.ndarray, sizes: np.ndarray,
                           sigma_px: float | np.ndarray, iterations: int = 5,
                           xn: np.ndarray | None = None,
                           start: tuple | None = None) -> MarkerSolutions:
    """Measurement (7) for n markers: corners (n, 4, 2) [px], edge sizes (n,) [m] and corner
    noise sigma_px (scalar or (n,)) [px] -> :class:`MarkerSolutions`
    ``(r_C_iC (n, 3), R_C (n, 3, 3), R_CM (n, 3, 3) marker attitudes, ok (n,) bool,
    resid2 (n,) px^2)``.

    IPPE_SQUARE (:func:`ippe_square`, all markers at once, the better of the two planar
    solutions) on the undistorted corners, then up to ``iterations``
    (on 1020 rendered detections one step brings the median difference to a converged
    solvePnPRefineLM to 1 um; markers stop iterating once a step moves their corners by
    under ``_GN_TOL_PX`` = 0.05 px, so nearly all stop after one)
    Gauss-Newton steps on the reprojection error in the *raw* (distorted) pixels through
    :meth:`CameraModel.project`, for all markers at once (a step that does not lower a marker's
    error is not taken); the Jacobian at the solution gives the covariance.

    The work is a fixed number of small numpy operations per call (whatever n), so the common
    case (every marker solvable, every step taken) skips the index bookkeeping. ``xn``: the
    corners' :func:`normalized_points` when the caller has them already. ``start``: ``(R_CM
    (n, 3, 3), r_C (n, 3), has (n,) bool)``, Gauss-Newton starts that replace IPPE's where
    ``has`` (a tracked frame's: its camera pose composed with the map; IPPE is a third of the
    solve); each marker's result depends only on its own start, never on the other rows
    (the start itself, a tracked frame's camera pose, comes from all of the frame's verified
    quads: through the 0.05 px stop a marker's last digits depend a little on that pose,
    deterministically)."""
    corners = np.ascontiguousarray(corners, np.float64).reshape(-1, 4, 2)
    sizes = np.asarray(sizes, float).reshape(-1)
    n = corners.shape[0]
    sig = np.asarray(sigma_px, float)
    if sig.shape != (n,):
        sig = np.broadcast_to(sig, (n,))
    every = start is not None and bool(_all(start[2], None))
    if n and _all(np.isfinite(corners), None) and _all(np.isfinite(sizes), None) \
            and _all(sizes > 0, None):
        # the common case (a tracked frame's): IPPE (or the given starts) on every marker, no
        # NaN fields to fill
        if every:                   # (the steps leave the starts as they are)
            return _refine_all(camera, corners, sizes, sig, iterations, start[0], start[1])
        R_CM, r_C, ok = ippe_square(normalized_points(camera, corners) if xn is None else xn,
                                    sizes)
        if start is not None:
            has = start[2]
            R_CM[has], r_C[has], ok[has] = start[0][has], start[1][has], True
        if _all(ok, None):
            return _refine_all(camera, corners, sizes, sig, iterations, R_CM, r_C)
    return _solve_some(camera, corners, sizes, sig, iterations, xn, start)


def _refine_all(camera: CameraModel, corners: np.ndarray, sizes: np.ndarray, sig: np.ndarray,
                iterations: int, R_CM: np.ndarray, r_C: np.ndarray) -> MarkerSolutions:
    """:func:`solve_marker_positions` where every marker has a start (R_CM, r_C: IPPE's or the
    given ones): the Gauss-Newton steps and the covariance without index bookkeeping."""
    n = corners.shape[0]
    R, t, J, err = _gauss_newton(camera, R_CM, r_C, _object_points(sizes),
                                 corners.reshape(-1, 8), iterations)
    cov_t, full, good = _pose_covariance(J, sig)
    if _all(good, None):
        return MarkerSolutions(t, cov_t, R, good, err, full)
    cov_t[~good] = np.nan
    if full is None:
        full = np.full((n, 6, 6), np.nan)
    err[~good] = np.nan
    return MarkerSolutions(t, cov_t, R, good, err, full)


def _solve_some(camera: CameraModel, corners: np.ndarray, sizes: np.ndarray, sig: np.ndarray,
                iterations: int, xn: np.ndarray | None, start: tuple | None = None
                ) -> MarkerSolutions:
    """:func:`solve_marker_positions` in general: only the markers IPPE could solve (or with a
    ``start`` and finite corners) refined, the others' fields NaN and ok False."""
    n = corners.shape[0]
    r_C, cov, R_CM, ok, resid2, pose_cov = _ippe_start(camera, corners, sizes, xn)
    if start is not None:
        has = start[2] & np.isfinite(corners).reshape(n, 8).all(1) & np.isfinite(sizes) \
            & (sizes > 0)
        R_CM[has], r_C[has], ok[has] = start[0][has], start[1][has], True
    # (ippe_square's ok includes a finite R and t)
    idx = np.nonzero(ok)[0]
    m = idx.size
    if m == 0:
        return MarkerSolutions(r_C, cov, R_CM, ok, resid2, pose_cov)
    every = m == n
    X = _object_points(sizes if every else sizes[idx])                       # (m, 4, 3)
    obs = (corners if every else corners[idx]).reshape(-1, 8)
    R, t = (R_CM.copy(), r_C.copy()) if every else (R_CM[idx], r_C[idx])
    R, t, J, err = _gauss_newton(camera, R, t, X, obs, iterations)
    if every:
        R_CM, r_C = R, t
    else:
        R_CM[idx], r_C[idx] = R, t
    cov_t, full, good = _pose_covariance(J, sig if every else sig[idx])
    if full is not None:
        pose_cov[idx] = full
    if every:
        cov = cov_t
        ok = good
        resid2 = err
    else:
        cov[idx] = cov_t
        ok[idx[~good]] = False
        resid2[idx] = err
    resid2[~ok] = np.nan
    return MarkerSolutions(r_C, cov, R_CM, ok, resid2, pose_cov)


def _ippe_start(camera: CameraModel, corners: np.ndarray, sizes: np.ndarray,
                xn: np.ndarray | None = None) -> MarkerSolutions:
    """:func:`ippe_square` of the markers with finite corners and a positive size: their r_C,
    R_CM and ok filled in, the other fields NaN (solve_marker_positions fills them). ``xn``:
    the corners' :func:`normalized_points` (computed when None)."""
    n = corners.shape[0]
    r_C = np.full((n, 3), np.nan)
    R_CM = np.full((n, 3, 3), np.nan)
    ok = np.zeros(n, bool)
    if n:
        finite = np.isfinite(corners).reshape(n, 8).all(1) & np.isfinite(sizes) & (sizes > 0)
        if finite.all():
            R_CM[:], r_C[:], ok[:] = ippe_square(
                normalized_points(camera, corners) if xn is None else xn, sizes)
        elif finite.any():
            k = np.nonzero(finite)[0]
            R_CM[k], r_C[k], ok[k] = ippe_square(
                normalized_points(camera, corners[k]) if xn is None else xn[k], sizes[k])
    return MarkerSolutions(r_C, np.full((n, 3, 3), np.nan), R_CM, ok, np.full(n, np.nan),
                           np.full((n, 6, 6), np.nan))


def _gauss_newton(camera: CameraModel, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                  obs: np.ndarray, iterations: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``iterations`` Gauss-Newton steps on the raw-pixel reprojection error of m markers
    from ``R`` (m, 3, 3), ``t`` (m, 3), object points
    X (m, 4, 3) and observed corners obs (m, 8): ``(R, t, J (m, 8, 6), err (m,))`` at the
    result (:func:`solve_marker_positions`)."""
    uv, J = _project_with_jacobian(camera, R, t, X)
    err = _sq_error(obs, uv)
    act = None                      # markers still moving (None: all of them)
    for _ in range(max(0, iterations)):
        # every marker's step, those that stopped moving included (each marker's numbers are
        # its own; computing and dropping theirs costs less than picking the others out)
        delta, good = _damped_step(J, obs - uv.reshape(-1, 8))
        R_new = _exp_so3(delta[:, :3]) @ R
        t_new = t + delta[:, 3:]
        uv_new, J_new = _project_with_jacobian(camera, R_new, t_new, X)
        err_new = _sq_error(obs, uv_new)
        take = good & (err_new <= err)
        if act is not None:
            take &= act
        # converged: the step moved the corners by under _GN_TOL_PX (or was not taken)
        moving = take & (_max(np.abs(J @ delta[..., None]).reshape(-1, 8), 1) > _GN_TOL_PX)
        if _all(take, None):
            R, t, uv, J, err = R_new, t_new, uv_new, J_new, err_new
        else:
            c = take[:, None, None]
            R, t, uv, J, err = (np.where(c, R_new, R), np.where(take[:, None], t_new, t),
                                np.where(c, uv_new, uv), np.where(c, J_new, J),
                                np.where(take, err_new, err))
        if not _any(moving, None):
            break
        act = None if _all(moving, None) else moving
    return R, t, J, err


def _damped_step(Ja: np.ndarray, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss-Newton step (a, 6) of a markers from their Jacobians Ja (a, 8, 6) and
    residuals (a, 8), and which are usable (finite, solvable)."""
    JaT = Ja.transpose(0, 2, 1)
    JtJ = JaT @ Ja
    Jtr = JaT @ residual[..., None]                                          # (a, 6, 1)
    # a whisker of Levenberg damping keeps every system solvable; a step that does not
    # lower the error (or is not finite) is dropped by the caller (a non-finite J gives a
    # non-finite JtJ, a non-finite residual a non-finite step)
    diag = JtJ.reshape(-1, 36)[:, ::7]                                       # (a, 6)
    good = _all(np.isfinite(JtJ).reshape(-1, 36), 1) & (_min(diag, 1) > 0)
    A = JtJ + diag[:, :, None] * _EYE6_DAMP
    if _all(good, None):
        delta = _solve(A, Jtr)[..., 0]
    else:
        delta = np.zeros((good.size, 6))
        if np.any(good):
            delta[good] = _solve(A[good], Jtr[good])[..., 0]
    good &= _all(np.isfinite(delta), 1)
    return delta, good


def _pose_covariance(J: np.ndarray, sig: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """From the Jacobians J (m, 8, 6) at the solutions and the corner sigmas sig (m,) [px]:
    the translation covariances (m, 3, 3), the full pose covariances ``sigma^2 (J^T J)^-1``
    (m, 6, 6; None when no J is finite) and which markers are well conditioned (m,)."""
    m = J.shape[0]
    JtJ = J.transpose(0, 2, 1) @ J
    good = _all(np.isfinite(JtJ).reshape(-1, 36), 1)
    cov_t = None
    full_sym = None
    A = JtJ if _all(good, None) else JtJ[good]
    if A.shape[0]:
        try:
            A_inv = _inv(A)
        except np.linalg.LinAlgError:                  # an exactly singular one: one by one
            A_inv = np.array([np.linalg.pinv(a) if np.linalg.cond(a) >= 1e12 else np.linalg.inv(a)
                              for a in A])
        # condition number in the 1-norm from the inverse (no SVD): singular or nearly so fails
        # (NaN and inf compare False: no isfinite needed)
        cond1 = _max(_sum(np.abs(A), 1), 1) * _max(_sum(np.abs(A_inv), 1), 1)
        well = cond1 < 1e12
        all_well = _all(well, None)
        if not all_well:
            good[good] = well
        s2 = sig ** 2
        if all_well and A.shape[0] == m:          # every marker (a tracked frame's case)
            full_sym = A_inv * s2[:, None, None]
        else:
            full_sym = np.full((m, 6, 6), np.nan)
            full_sym[good] = A_inv[well] * s2[good][:, None, None]
        full_sym = 0.5 * (full_sym + full_sym.transpose(0, 2, 1))
        # the translation block: the same numbers as symmetrising that block alone
        cov_t = full_sym[:, 3:, 3:].copy()
    else:
        cov_t = np.full((m, 3, 3), np.nan)
    return cov_t, full_sym, good


def _raise_singular(err: Any, flag: Any) -> None:
    raise np.linalg.LinAlgError("Singular matrix")


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve`` of stacked float64 systems A (a, k, k), b (a, k, 1): its gufunc
    under the same error state, without the wrapper's checks and conversions (their cost is
    most of the call at a tracked frame's few markers): the same numbers, and the same
    LinAlgError for a singular one."""
    if _umath_linalg is None:
        return np.linalg.solve(A, b)
    with np.errstate(call=_raise_singular, invalid="call", over="ignore", divide="ignore",
                     under="ignore"):
        return _umath_linalg.solve(A, b, signature="dd->d")


def _inv(A: np.ndarray) -> np.ndarray:
    """``np.linalg.inv`` of stacked float64 matrices A (a, k, k), as :func:`_solve`."""
    if _umath_linalg is None:
        return np.linalg.inv(A)
    with np.errstate(call=_raise_singular, invalid="call", over="ignore", divide="ignore",
                     under="ignore"):
        return _umath_linalg.inv(A, signature="d->d")


_EYE6_DAMP = 1e-9 * np.eye(6)
_CROSS_A, _CROSS_B = np.array([1, 2, 0]), np.array([2, 0, 1])   # a x b = a[A] b[B] - a[B] b[A]
_EYE2 = np.eye(2)
_UNIT_SQUARE = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
_UNIT_OBJECT = UNIT_CORNERS
# phi (m, 3) @ _SKEW_MAP -> [phi x] (m, 9), row-major
_SKEW_MAP = np.zeros((3, 9))
_SKEW_MAP[2, 1], _SKEW_MAP[1, 2], _SKEW_MAP[0, 5] = -1.0, 1.0, -1.0
_SKEW_MAP[2, 3], _SKEW_MAP[1, 6], _SKEW_MAP[0, 7] = 1.0, -1.0, 1.0


def normalized_points(camera: CameraModel, corners: np.ndarray) -> np.ndarray:
    """Raw corner pixels (n, 4, 2) -> undistorted normalised image coordinates (n, 4, 2)."""
    fx, fy, cx, cy, sk = camera.intrinsics
    uv = undistort_pixels(camera, corners.reshape(-1, 2)).reshape(-1, 4, 2) \
        if camera.is_distorted else corners
    out = np.empty(uv.shape)
    y = out[..., 1]
    np.divide(uv[..., 1] - cy, fy, out=y)
    out[..., 0] = ((uv[..., 0] - cx - sk * y) if sk else (uv[..., 0] - cx)) / fx
    return out


def normalized_corner_cov(camera: CameraModel, xn: np.ndarray, sigma_px) -> np.ndarray:
    """Covariance (n, 4, 2, 2) of undistorted normalised corners xn (n, 4, 2) whose pixels have
    independent noise ``sigma_px`` (scalar or (n,)) per coordinate: ``sigma^2 J^-1 J^-T`` per
    corner, J = d pixel / d normalised (K's focal lengths and skew, times the lens' distortion
    Jacobian there, by central differences through :meth:`CameraModel.project`)."""
    xn = np.asarray(xn, float).reshape(-1, 4, 2)
    n = xn.shape[0]
    fx, fy, _, _, sk = camera.intrinsics
    if camera.is_distorted:
        h = 1e-6
        offs = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
        p = (xn[:, :, None, :] + offs).reshape(-1, 2)
        uv = camera.project(np.column_stack((p, np.ones(len(p))))).reshape(n, 4, 4, 2)
        J = np.stack(((uv[:, :, 0] - uv[:, :, 1]), (uv[:, :, 2] - uv[:, :, 3])), axis=-1) / (2 * h)
    else:                                   # J is K's: one 2 x 2 for every corner
        s2 = np.asarray(sigma_px, float) ** 2
        if s2.ndim:
            s2 = s2.reshape(-1)[:, None, None, None]
        return np.multiply(s2, _pinhole_corner_cov(fx, fy, sk), out=np.empty((n, 4, 2, 2)))
    with np.errstate(invalid="ignore"):
        Ji = np.linalg.inv(np.where(np.isfinite(J), J, np.nan))
    s2 = np.broadcast_to(np.asarray(sigma_px, float) ** 2, (n,))[:, None, None, None]
    return s2 * np.broadcast_to(Ji @ np.swapaxes(Ji, -1, -2), (n, 4, 2, 2))


@functools.lru_cache(maxsize=8)
def _pinhole_corner_cov(fx: float, fy: float, sk: float) -> np.ndarray:
    """K^-1 K^-T of a pinhole's K (the normalised covariance of a pixel of unit noise), once
    per camera (:func:`normalized_corner_cov`)."""
    Ji = np.linalg.inv(np.array([[fx, sk], [0.0, fy]]))
    out = Ji @ Ji.T
    out.flags.writeable = False
    return out


def ippe_square(xn: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Infinitesimal plane-based pose (Collins & Bartoli 2014, the algorithm behind
    SOLVEPNP_IPPE_SQUARE) for n squares at once: normalised corners xn (n, 4, 2) in the order of
    :func:`marker_object_points`, edge sizes (n,) [m] -> ``(R_CM (n, 3, 3), t (n, 3), ok (n,))``.

    The homography H from the square to the image is exact for four points (closed form);
    the rotation follows in closed form from H's Jacobian at the square's centre
    (two solutions, mirror images about the line of sight), the translation of each by linear
    least squares, and the solution with the smaller reprojection error is kept. Same numbers
    as ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` (to 1e-13 m on random poses), without the
    per-marker call. ``ok`` includes a finite R and t in front of the camera."""
    xn = np.asarray(xn, float)
    n = xn.shape[0]
    finite = np.isfinite(xn).reshape(n, 8).all(1)
    if not finite.all():
        xn = np.where(finite[:, None, None], xn, 0.1 * _UNIT_SQUARE)  # placeholder, not ok
    with np.errstate(divide="ignore", invalid="ignore"):
        pq, jac, solvable = _square_homography(xn, finite)
        R2 = _ippe_rotations(pq, jac)                                       # (2, n, 3, 3)
        t2, e2, spread_ok = _ippe_translations(R2, xn, sizes)
        solvable &= spread_ok
    e2 = np.where(np.isfinite(e2), e2, np.inf)
    pick = e2[1] < e2[0]
    R = np.where(pick[:, None, None], R2[1], R2[0])
    t = np.where(pick[:, None], t2[1], t2[0])
    ok = (solvable & np.isfinite(np.minimum(e2[0], e2[1])) & np.isfinite(R).reshape(n, 9).all(1)
          & np.isfinite(t).all(1) & (t[:, 2] > 0))
    return R, t, ok


def _square_homography(xn: np.ndarray, finite: np.ndarray) -> tuple:
    """IPPE's first step for n squares with normalised corners xn (n, 4, 2): the image (p, q)
    (n, 2) of the square's centre, the Jacobian (n, 2, 2) of the homography H from the +-1
    square to the image there, and which squares have one (``finite`` and a regular H). The
    u and v halves of each step are one operation on (n, 2) columns (the same numbers as one
    per coordinate)."""
    # H from the unit square (s, t) in [0, 1]^2 to the four points
    # (:func:`~.detector.unit_square_homography`), then composed with (x, y) = (2 s - 1,
    # 1 - 2 t) for the +-1 square
    Hsq, solvable = unit_square_homography(xn, finite)
    c0 = xn[:, 0]
    g, h = Hsq[:, 2, 0], Hsq[:, 2, 1]
    hg, hh = Hsq[:, :2, 0], Hsq[:, :2, 1]                    # (h00, h10), (h01, h11)
    # H_sq @ [[1/2, 0, 1/2], [0, -1/2, 1/2], [0, 0, 1]], scaled to H[2, 2] = 1
    k = 1.0 / (0.5 * (g + h) + 1.0)
    kc = k[:, None]
    pq = (0.5 * (hg + hh) + c0) * kc                           # the centre's image (p, q)
    H0, H1 = 0.5 * hg * kc, -0.5 * hh * kc                    # (H00, H10), (H01, H11)
    H20, H21 = 0.5 * g * k, -0.5 * h * k
    solvable &= np.isfinite(k)
    jac = np.empty((xn.shape[0], 2, 2))
    jac[:, :, 0] = H0 - H20[:, None] * pq                     # (j00, j10)
    jac[:, :, 1] = H1 - H21[:, None] * pq                     # (j01, j11)
    return pq, jac, solvable


def _ippe_rotations(pq: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """IPPE's two rotations (2, n, 3, 3) (mirror images about the line of sight) from the
    centre's image pq (n, 2) and the homography's Jacobian jac (n, 2, 2) there
    (:func:`_square_homography`). Each step works on whole 2-vectors or 2 x 2 blocks, the
    same operations per element as written out per entry (Collins & Bartoli's equations)."""
    n = pq.shape[0]
    # Rv: rotation taking the z axis to the centre's line of sight a = (p, q, 1) / |.|
    nrm = np.sqrt(_sum(pq * pq, 1) + 1.0)
    a = pq / nrm[:, None]                                                 # (ax, ay)
    d = 1.0 / (1.0 + 1.0 / nrm)
    aa = a[:, :, None] * a[:, None, :]
    Rv = np.empty((n, 3, 3))
    Rv[:, :2, :2] = _EYE2 - aa * d[:, None, None]
    Rv[:, :2, 2] = a
    Rv[:, 2, :2] = -a
    Rv[:, 2, 2] = 1.0 - (aa[:, 0, 0] + aa[:, 1, 1]) * d
    # A = B^-1 jac with B = Rv's top rows minus (p, q) times its bottom row (2 x 2 blocks)
    B = Rv[:, :2, :2] - pq[:, :, None] * Rv[:, 2, None, :2]
    b00, b01, b10, b11 = B[:, 0, 0], B[:, 0, 1], B[:, 1, 0], B[:, 1, 1]
    det = (b00 * b11 - b01 * b10)[:, None]
    A = np.empty((n, 2, 2))
    A[:, 0] = (b11[:, None] * jac[:, 0] - b01[:, None] * jac[:, 1]) / det
    A[:, 1] = (b00[:, None] * jac[:, 1] - b10[:, None] * jac[:, 0]) / det
    s00, s11 = _sum(A * A, 2).T
    s01 = _sum(A[:, 0] * A[:, 1], 1)
    gamma = np.sqrt(0.5 * (s00 + s11 + np.sqrt((s00 - s11) ** 2 + 4.0 * s01 * s01)))
    r = A / gamma[:, None, None]                                          # (r00 r01; r10 r11)
    bb = np.sqrt(np.maximum(1.0 - r[:, 0] * r[:, 0] - r[:, 1] * r[:, 1], 0.0))   # (b0, b1)
    r00, r01, r10, r11 = r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1]
    bb[:, 1] = np.where(r00 * r01 + r10 * r11 > 0, -bb[:, 1], bb[:, 1])  # orthogonal columns
    b0, b1 = bb[:, 0], bb[:, 1]
    # both solutions at once along a leading axis of 2 (b -> -b): columns c0 = (r00, r10,
    # +-b0), c1 = (r01, r11, +-b1) and c2 = c0 x c1 of the rotation in Rv's frame
    C = np.empty((2, n, 3, 3))
    C[:, :, :2, :2] = r
    C[0, :, 2, :2] = bb
    C[1, :, 2, :2] = -bb
    cxy = np.empty((n, 2))
    cxy[:, 0], cxy[:, 1] = r10 * b1 - b0 * r11, b0 * r01 - r00 * b1
    C[0, :, :2, 2] = cxy
    C[1, :, :2, 2] = -cxy
    C[:, :, 2, 2] = r00 * r11 - r10 * r01
    return Rv @ C


def _ippe_translations(R2: np.ndarray, xn: np.ndarray, sizes: np.ndarray) -> tuple:
    """The translation (2, n, 3) of each of IPPE's rotations R2 (2, n, 3, 3) by linear least
    squares on the normalised corners xn (n, 4, 2), their squared reprojection errors (2, n)
    and which squares have a finite corner spread."""
    n = xn.shape[0]
    obj = _UNIT_SQUARE[None] * (0.5 * np.asarray(sizes, float))[:, None, None]  # (n, 4, 2)
    RX = obj @ R2[..., :2].transpose(0, 1, 3, 2)                          # (2, n, 4, 3)
    # translation: (R X + t)_xy - x (R X + t)_z = 0 in the least-squares sense, in closed
    # form (eliminating t_x, t_y leaves one equation in t_z)
    # (u and v as the last axis of 2: one operation for both, the same numbers)
    duv = xn - 0.25 * _sum(xn, 1)[:, None]                                # (du, dv)
    inv_spread = 1.0 / _sum(_sum(duv * duv, 2), 1)
    b = xn * RX[..., 2:] - RX[..., :2]                                    # (bx, by)
    tz = -_sum(_sum(duv * b, 3), 2) * inv_spread                          # (2, n)
    t2 = np.empty((2, n, 3))
    t2[..., :2] = 0.25 * _sum(b + xn * tz[..., None, None], 2)
    t2[..., 2] = tz
    P = RX + t2[..., None, :]
    e2 = ((P[..., :2] / P[..., 2:3] - xn) ** 2).sum(axis=(-2, -1))            # (2, n)
    return t2, e2, np.isfinite(inv_spread)


def _object_points(sizes: np.ndarray) -> np.ndarray:
    """Marker-frame corners (m, 4, 3) for edge sizes (m,), as :func:`marker_object_points`."""
    return np.asarray(sizes, float)[:, None, None] * _UNIT_OBJECT


def _sq_error(obs: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sum of squared reprojection errors per marker (NaN counts as infinite)."""
    e = _sum((obs - uv.reshape(obs.shape)) ** 2, 1)
    return np.where(np.isfinite(e), e, np.inf)


_EYE3 = np.eye(3)


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([phi x]) (m, 3, 3) for rotation vectors phi (m, 3) (Rodrigues)."""
    th = np.sqrt(_sum(phi * phi, 1))
    K = (phi @ _SKEW_MAP).reshape(-1, 3, 3)
    small = th < 1e-8
    if _any(small, None):
        ths = np.where(small, 1.0, th)
        a = np.where(small, 1.0, np.sin(ths) / ths)
        b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths ** 2)
    else:                                   # (the same numbers without the placeholders)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th ** 2
    return _EYE3 + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _project_with_jacobian(camera: CameraModel, R_CM: np.ndarray, t_C: np.ndarray,
                           X: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (m, 4, 2) of the corners X (m, 4, 3) at poses ``(R_CM, t_C)`` and their Jacobian
    d(pixels)/d(dtheta, t) (m, 8, 6) for poses ``p = exp(dtheta) R X + t``: analytic for an
    undistorted camera, else by central differences through the full camera model (all
    markers in one project call)."""
    m = R_CM.shape[0]
    RX = X @ R_CM.transpose(0, 2, 1)                                          # (m, 4, 3)
    P = RX + t_C[:, None, :]
    if not camera.is_distorted:
        return _pinhole_with_jacobian(camera, RX, P)
    # dP/dparam (m, 4, 3, 6): rotation columns e_k x RX, translation columns identity
    dP = np.zeros((m, 4, 3, 6))
    dP[..., 0, 1], dP[..., 0, 2] = RX[..., 2], -RX[..., 1]
    dP[..., 1, 0], dP[..., 1, 2] = -RX[..., 2], RX[..., 0]
    dP[..., 2, 0], dP[..., 2, 1] = RX[..., 1], -RX[..., 0]
    dP[..., 0, 3] = dP[..., 1, 4] = dP[..., 2, 5] = 1.0
    # the point itself and +/- h along each axis, in one projection
    offs = np.concatenate((np.zeros((1, 3)), np.eye(3) * h, -np.eye(3) * h))     # (7, 3)
    uv = camera.project((P[:, :, None, :] + offs).reshape(-1, 3)).reshape(m, 4, 7, 2)
    dpix = (uv[:, :, 1:4] - uv[:, :, 4:7]) / (2 * h)                           # (m, 4, 3, 2)
    J = np.swapaxes(dpix, 2, 3) @ dP                                          # (m, 4, 2, 6)
    return uv[:, :, 0], J.reshape(m, 8, 6)


def _pinhole_with_jacobian(camera: CameraModel, RX: np.ndarray, P: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_project_with_jacobian` for an undistorted camera, analytically: with a the
    gradient of one pixel coordinate with respect to the point P, the row is
    (RX x a, a) (a rotation exp(dtheta) moves P by dtheta x RX)."""
    m = P.shape[0]
    z = P[..., 2]
    iz = 1.0 / np.where(z > 1e-9, z, np.nan)            # (m, 4); NaN behind the camera
    fx, fy, cx, cy, sk = camera.intrinsics
    J = np.zeros((m, 4, 2, 6))
    a = J[..., 3:]                          # the translation columns: d(pixel)/dP
    if sk:
        x, y = P[..., 0] * iz, P[..., 1] * iz
        u = fx * x + sk * y
        uv = np.empty((m, 4, 2))
        uv[..., 0] = u + cx
        uv[..., 1] = fy * y + cy
        a[:, :, 0, 1] = sk * iz
        a[:, :, 0, 2] = -u * iz
        a[:, :, 1, 2] = -fy * y * iz
    else:                                   # (u, v) as one axis: the same numbers
        fxy = P[..., :2] * iz[..., None] * camera._focal                 # (fx x, fy y)
        uv = fxy + camera._centre
        a[..., 2] = -fxy * iz[..., None]
    a[:, :, 0, 0] = fx * iz
    a[:, :, 1, 1] = fy * iz
    # the rotation columns RX x a, the three components in one operation each (w[1] a[2] -
    # w[2] a[1], w[2] a[0] - w[0] a[2], w[0] a[1] - w[1] a[0]: the same numbers)
    w = RX[:, :, None, :]
    J[..., :3] = (w.take(_CROSS_A, axis=-1) * a.take(_CROSS_B, axis=-1)
                  - w.take(_CROSS_B, axis=-1) * a.take(_CROSS_A, axis=-1))
    return uv, J.reshape(m, 8, 6)


class MarkerMeasurer:
    """Detector + measurement (7): the one entry point the nodes and the CLI call.

    ``process(t, image)`` returns the :class:`MarkerFrame` for the filter and a
    :class:`FrameReport` with every detection's fate, and ``process_many`` the same for
    several images at once (the same results; the numpy steps of the refinement and the
    measurement cost about the same for one image's markers as for several images', so a
    batch of two costs about 0.3 ms less per image).
    """

    def __init__(self, marker_map: MarkerMap, camera: CameraModel,
                 config: MeasurementConfig | None = None,
                 detector_config: DetectorConfig | None = None) -> None:
        self.marker_map = marker_map
        self.camera = camera
        self.config = config or MeasurementConfig()
        self.detector = MarkerDetector(marker_map, camera, detector_config)
        self._cos_max = math.cos(math.radians(self.config.max_view_angle_deg))
        self._scale_los = self.config.k_los != 1.0 or self.config.k_lat != 1.0
        # per mapped id: (edge size [m], mapped position (3,) [m], mapped attitude R_GM (9,),
        # its row in _map_rows); _map_rows: per mapped id r_G and R_GM (M, 12), so that a
        # frame's accepted rows get theirs in one indexing step
        ids = list(marker_map.markers)
        self._mapped = {int(i): (float(marker_map.markers[i].size),
                                 np.array(marker_map.markers[i].r_G_iG, float).reshape(3),
                                 np.array(marker_map.markers[i].R_GM, float).reshape(9), j)
                        for j, i in enumerate(ids)}
        self._map_rows = np.array([np.concatenate(self._mapped[int(i)][1:3]) for i in ids],
                                  float).reshape(-1, 12)

    def process(self, t: float, image: np.ndarray, track: TrackPrior | None = None
                ) -> tuple[MarkerFrame, FrameReport]:
        """Detect and measure in one 8-bit mono image stamped ``t`` [s] (``track``: its
        tracking prior, :meth:`process_many_packed`). An unusable image gives an empty frame
        with a ``bad_image`` rejection and the reason in ``report.error``."""
        return unpack_frame(self.process_many_packed([(t, image)], [track])[0])

    def process_many(self, items: Sequence[tuple[float, np.ndarray]],
                     tracks: Sequence[TrackPrior | None] | None = None
                     ) -> list[tuple[MarkerFrame, FrameReport]]:
        """:meth:`process` of several ``(t, image)`` at once (:meth:`process_many_packed`,
        unpacked)."""
        return [unpack_frame(p) for p in self.process_many_packed(items, tracks)]

    def process_many_packed(self, items: Sequence[tuple[float, np.ndarray]],
                            tracks: Sequence[TrackPrior | None] | None = None
                            ) -> list[PackedFrame]:
        """:meth:`process` of several ``(t, image)`` at once, in their order, each as the
        :class:`~.packed.PackedFrame` the measurement wrote (what a detection worker sends;
        :func:`~.packed.unpack_frame` gives the objects). Each frame's detect_ms and
        measure_ms are the batch's times shared out equally. ``tracks``: per item None (a
        full-frame detection, no tracking) or its :class:`~.tracking.TrackPrior` (tracking,
        :meth:`_detect_tracked`; the result then carries a :class:`~.tracking.TrackInfo` in
        ``track``)."""
        t0 = time.perf_counter()
        if tracks is None or all(p is None for p in tracks):
            dets = self.detector.detect_many([image for _, image in items])
            infos: list[Any] = [None] * len(items)
            poses: list[Any] = infos
            xns: list[Any] = infos
        else:
            dets, infos, poses, xns = self._detect_tracked(items, tracks)
        t1 = time.perf_counter()
        good = [k for k, d in enumerate(dets) if not isinstance(d, InputRejected)]
        measured = self.measure_many_packed([items[k][0] for k in good],
                                            [dets[k] for k in good],  # type: ignore[misc]
                                            [poses[k] for k in good], [xns[k] for k in good])
        t2 = time.perf_counter()
        detect_ms, measure_ms = (t1 - t0) * 1e3 / len(items), (t2 - t1) * 1e3 / max(len(good), 1)
        out: list[PackedFrame] = []
        it = iter(measured)
        for k, ((t, _), d) in enumerate(zip(items, dets)):
            rejected = isinstance(d, InputRejected)
            p = PackedFrame(float(t), [], [], _NO_CORNERS, _NO_SOLUTIONS, [], {"bad_image": 1},
                            (), str(d)) if rejected else next(it)
            # the times and the tracking info in one _replace
            extra = {} if rejected else {"detect_ms": detect_ms, "measure_ms": measure_ms}
            if infos[k] is not None:
                extra["track"] = self._track_info(p, infos[k], tracks[k],  # type: ignore
                                                  poses[k])
            out.append(p._replace(**extra) if extra else p)
        return out

    # ---- tracking (.tracking) ------------------------------------------------------------------
    def _table(self) -> MarkerTable:
        table = getattr(self, "_marker_table", None)
        if table is None:
            table = self._marker_table = MarkerTable(self.marker_map)
        return table

    def _predict(self, t: float, poses: Sequence[Any], excused: Sequence[int] = ()) -> Any:
        cfg = self.config
        return predict_quads(self.camera, self._table(), poses, t, self.detector.cells,
                             cfg.min_edge_px, cfg.max_view_angle_deg,
                             cfg.tracking.motion_fraction, excused)

    def _detect_tracked(self, items: Sequence[tuple[float, np.ndarray]],
                        tracks: Sequence[TrackPrior | None]
                        ) -> tuple[list[Detections | InputRejected], list[str | None], list,
                                   list]:
        """Detections of ``items`` with tracking (:mod:`.tracking`): the frames with poses in
        their prior are tracked (their quads refined in at most two batches: with and without
        the coarse pass), those that fall back and the keyframes are detected in full (one
        batch). Returns the detections, each frame's mode (None: no tracking asked) and each
        tracked frame's camera pose from its verified quads (:func:`~.tracking.camera_pose`,
        else None: the measurement's Gauss-Newton starts, and the frame's pose) and those
        quads' normalised corners (:func:`normalized_points`, the measurement's too)."""
        n = len(items)
        dets: list[Any] = [None] * n
        poses: list[Any] = [None] * n
        xns: list[Any] = [None] * n
        modes: list[str | None] = [None if p is None else "keyframe" for p in tracks]
        tried = []                                  # (k, image, Prediction)
        limit = self.config.tracking.max_uncertainty_cells
        search = self.config.tracking.search_cells > 0
        for k, ((t, image), prior) in enumerate(zip(items, tracks)):
            if prior is None or not prior.poses:
                continue
            try:
                image = check_mono_image(image)
            except InputRejected as e:
                dets[k] = e
                continue
            modes[k] = "fallback"
            pred = self._predict(t, prior.poses, prior.excused)
            if pred.ids.size and search and _all(np.isnan(pred.uncertainty), None):
                found = self._searched(t, image, prior, pred)   # no velocity: search first
                if found is not None:               # else the prediction as it is decides
                    pred = found
            if pred.ids.size == 0 or _any(pred.required
                                          & (pred.uncertainty > limit * pred.cell_px), None):
                continue                            # nothing to track, or too uncertain
            tried.append((k, image, pred))
        quads, ok = self._refine_predicted(tried)
        for (k, _, pred), q, good in zip(tried, quads, ok):
            if _any(pred.required & ~good, None):
                continue                            # a marker predicted in view is not there
            modes[k] = "tracked"
            if not _all(good, None):
                q = q[good]
            dets[k] = Detections(pred.ids if q.shape[0] == good.size else pred.ids[good], q,
                                 np.ones(q.shape[0], bool))
            xns[k] = normalized_points(self.camera, q)
            poses[k] = camera_pose(self.camera, self._table(), items[k][0],
                                   dets[k].ids.tolist(), q, xns[k])
        full = [k for k in range(n) if dets[k] is None]
        if full:
            for k, d in zip(full, self.detector.detect_many([items[k][1] for k in full])):
                dets[k] = d
        return dets, modes, poses, xns

    def _refine_predicted(self, tried: list) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The predicted quads of ``tried`` ((k, image, Prediction) per frame) refined and
        verified: per frame the quads (q, 4, 2) and their ok flags (q,). The coarse pass is
        needed only where a prediction may lie outside the fine pass's window (0.7 cell, at
        most 5 px): skipped for the markers known to within 60 % of it. Decided per marker
        (each quad's refinement is independent of the others in its batch), so a frame's
        result does not depend on the frames batched with it."""
        split = []
        for _, image, pred in tried:
            fine = np.minimum(0.7 * pred.cell_px, 5.0)
            skip = pred.uncertainty <= 0.6 * fine                   # NaN (unknown): coarse
            split.append((skip.nonzero()[0], (~skip).nonzero()[0]))
        quads: list[Any] = [None] * len(tried)
        ok: list[Any] = [None] * len(tried)
        for g, coarse in ((0, 0.0), (1, 0.7)):
            batch = [(f, idx[g]) for f, idx in enumerate(split) if idx[g].size]
            if not batch:
                continue
            jobs = []
            for f, i in batch:
                p = tried[f][2]
                whole = i.size == p.ids.size    # the frame's quads in one batch: as they are
                jobs.append((tried[f][1], p.ids if whole else p.ids[i],
                             p.quads if whole else p.quads[i]))
            for (f, i), (q, good) in zip(batch, self.detector.track_many(jobs, coarse)):
                p = tried[f][2]
                if i.size == p.ids.size:
                    quads[f], ok[f] = q, good
                    continue
                if quads[f] is None:
                    quads[f], ok[f] = np.empty_like(p.quads), np.zeros(p.ids.size, bool)
                quads[f][i], ok[f][i] = q, good
        return quads, ok

    def _searched(self, t: float, image: np.ndarray, prior: TrackPrior, pred: Any) -> Any:
        """A prediction without a velocity (:mod:`.tracking`: the frame after a keyframe)
        corrected by searching: required markers, the largest first and then each the farthest
        from those found, are searched for (up to twice ``search_markers`` tries, until
        ``search_markers`` are found) within
        ``search_cells`` code cells (:meth:`~.detector.MarkerDetector.search_shift`), their
        shifted quads refined and verified as tracked quads are, and the camera pose of the
        verified ones (:func:`~.tracking.camera_pose`) predicts every marker again (still
        without a velocity: the refinement's symmetric coarse pass, and its verification,
        decide as for any tracked quad). None when no marker is found and verified, or the
        pose fails: the constant-position prediction then decides as before (tracked if
        certain enough, else a full-frame detection)."""
        cfg = self.config.tracking
        cand = np.flatnonzero(pred.required)
        cand = cand[np.argsort(-pred.cell_px[cand], kind="stable")]
        centres = pred.quads.mean(1)
        chosen, shifts = [], []
        tries = 0
        while cand.size and len(chosen) < cfg.search_markers and tries < 2 * cfg.search_markers:
            j = 0
            if chosen:
                d2 = ((centres[cand][:, None] - centres[chosen][None]) ** 2).sum(-1).min(1)
                j = int(np.argmax(d2))
            i, cand = int(cand[j]), np.delete(cand, j)
            tries += 1
            found = self.detector.search_shift(image, int(pred.ids[i]), pred.quads[i],
                                               cfg.search_cells)
            if found is not None and found[1] >= _MIN_SEARCH_SCORE:
                chosen.append(i)
                shifts.append(found[0])
        if not chosen:
            return None
        idx = np.array(chosen)
        q, good = self.detector.track_many([(image, pred.ids[idx],
                                             pred.quads[idx] + np.array(shifts)[:, None, :])],
                                           0.7)[0]
        if not good.any():
            return None
        pose = camera_pose(self.camera, self._table(), t, pred.ids[idx][good].tolist(), q[good],
                           normalized_points(self.camera, q[good]))
        if pose is None:
            return None
        return self._predict(t, (pose,), prior.excused)

    def _track_info(self, p: PackedFrame, mode: str, prior: TrackPrior,
                    tracked_pose: Any = None) -> TrackInfo:
        """The :class:`~.tracking.TrackInfo` of a measured frame: its camera pose from the
        markers measured ok (``tracked_pose``, a tracked frame's from all its verified quads,
        when every one was: the same numbers), and the markers predicted in view (from that
        pose, or for a tracked frame its prior's excused ones) that were not found."""
        ok = [k for k, st in enumerate(p.status) if st == "ok"]
        ids = set(p.ids)
        if tracked_pose is not None and len(ok) == len(p.status):
            pose = tracked_pose
        else:
            pose = camera_pose(self.camera, self._table(), p.t, [p.ids[k] for k in ok],
                               p.corners[ok], p.sol[ok, SOL["corners_n"]]) if ok else None
        if mode == "tracked":
            unseen = tuple(sorted(set(prior.excused) - ids))
        elif pose is not None:
            pred = self._predict(p.t, (pose,))
            unseen = tuple(sorted(set(pred.ids[pred.required].tolist()) - ids))
        else:
            unseen = ()
        return TrackInfo(pose, unseen, mode)

    def measure(self, t: float, detections: Detections) -> tuple[MarkerFrame, FrameReport]:
        """Measurement (7) for already detected markers (e.g. corners from another detector)."""
        return unpack_frame(self.measure_many_packed([t], [detections])[0])

    def measure_many(self, ts: Sequence[float], detections: Sequence[Detections]
                     ) -> list[tuple[MarkerFrame, FrameReport]]:
        """:meth:`measure` of several frames, their markers solved in one batch."""
        return [unpack_frame(p) for p in self.measure_many_packed(ts, detections)]

    def measure_many_packed(self, ts: Sequence[float], detections: Sequence[Detections],
                            poses: Sequence[Any] | None = None,
                            xns: Sequence[np.ndarray | None] | None = None) -> list[PackedFrame]:
        """:meth:`measure_many` as one :class:`~.packed.PackedFrame` per frame: the solutions
        are written straight into the rows of one array (each frame gets its rows).
        ``poses``: per frame None or its camera pose (a tracked frame's), whose composition
        with the map starts its markers' Gauss-Newton steps instead of IPPE. ``xns``: per frame
        None or its corners' :func:`normalized_points` (a tracked frame's, computed for its
        pose), used when every frame has them."""
        frames = []                   # per frame: id list, found, statuses, rows of the batch
        corner_list, unrefined = [], []
        start = 0
        for d in detections:
            id_list = np.asarray(d.ids, int).ravel().tolist()
            n = len(id_list)
            corners = np.asarray(d.corners, float).reshape(-1, 4, 2)
            corner_list.append(corners)
            refined = np.asarray(d.refined, bool).ravel()
            unrefined.append(~refined if refined.size == n else np.zeros(n, bool))
            frames.append((id_list, [self._mapped.get(i) for i in id_list],
                           set(d.duplicate_ids) if len(set(id_list)) < n else set(), start, n))
            start += n
        N = start
        # one copy of all the corners: each frame and result gets its own rows of it
        corners = (np.concatenate(corner_list) if len(corner_list) > 1
                   else np.array(corner_list[0], float)) if corner_list else _NO_CORNERS
        sol = np.full((N, SOL_COLUMNS), np.nan)
        status: list[str] = []
        has = [False] * N
        if N:
            edge, status, found_all = self._screen(corners, frames)
            todo = [k for k, st in enumerate(status) if st == "ok"]
            if todo:
                unref = np.concatenate(unrefined) if len(unrefined) > 1 else unrefined[0]
                starts = None
                if poses is not None and any(q is not None for q in poses):
                    starts = self._pose_starts(poses, frames, corners, edge)
                xn = None
                if xns is not None and xns and all(x is not None for x in xns):
                    xn = xns[0] if len(xns) == 1 else np.concatenate(xns)
                self._solve_rows(corners, edge, unref, todo, found_all, sol, status, has,
                                 starts, xn)
                if not all(has):
                    sol[~np.array(has)] = np.nan
                rejected = [k for k in todo if status[k] != "ok"]
                if rejected:
                    for name in ACCEPTED_ONLY:
                        sol[rejected, SOL[name]] = np.nan
        return [self._frame_packed(t, d, status, corners, sol, has, fr)
                for t, d, fr in zip(ts, detections, frames)]

    def _pose_starts(self, poses: Sequence[Any], frames: list, corners: np.ndarray,
                     edge: np.ndarray) -> tuple:
        """Gauss-Newton starts (R_CM (N, 3, 3), r_C (N, 3), has (N,)) of the batch's rows from
        their frame's camera pose (None: no start) composed with each mapped marker's pose
        (``edge`` (N,): the rows' mean edges [px]).
        A marker whose own corners the start reprojects worse than half a code cell (at most
        3 px) starts from IPPE instead: a misplaced map entry (the frame's pose fits the others)
        must be measured from its image, not from the map, or the filter's gate, predicting
        from the same wrong entry, could not see it."""
        N = corners.shape[0]
        starts = []                                 # per frame with a start: rows, R, t
        for pose, (_, found, _, s0, n) in zip(poses, frames):
            idx = [j for j in range(n) if found[j] is not None] if pose is not None else ()
            if not idx:
                continue
            mapped = self._map_rows[[found[j][3] for j in idx]]
            # every row mapped (a tracked frame's case): its rows as a slice
            rows = slice(s0, s0 + n) if len(idx) == n else np.array(idx) + s0
            R = pose.R_CG @ mapped[:, 3:].reshape(-1, 3, 3)
            t = mapped[:, :3] @ pose.R_CG.T + pose.t_C
            X = _object_points(np.array([found[j][0] for j in idx], float))       # (m, 4, 3)
            uv = self.camera.project((X @ R.transpose(0, 2, 1) + t[:, None]).reshape(-1, 3))
            # (the means as their sums over 4: np.mean's numbers)
            d2 = _sum(_sum((uv.reshape(-1, 4, 2) - corners[rows]) ** 2, -1), 1) / 4
            limit = np.minimum(3.0, 0.5 * edge[rows] / self.detector.cells)
            near = d2 <= limit * limit                                 # NaN (behind): IPPE
            if not _all(near, None):      # the batch's own rows (s0 on) of the near ones
                rows = (np.arange(s0, s0 + n) if isinstance(rows, slice) else rows)[near]
                R, t = R[near], t[near]
            starts.append((rows, R, t))
        if len(starts) == 1 and isinstance(starts[0][0], slice) and starts[0][0] == slice(0, N):
            return starts[0][1], starts[0][2], np.ones(N, bool)   # every row (a tracked frame)
        R0, t0, has = np.full((N, 3, 3), np.nan), np.full((N, 3), np.nan), np.zeros(N, bool)
        for rows, R, t in starts:
            R0[rows], t0[rows], has[rows] = R, t, True
        return R0, t0, has

    def _screen(self, corners: np.ndarray, frames: list) -> tuple[np.ndarray, list[str], list]:
        """Mean edge lengths (N,) [px] of the batch's corners, each detection's status before
        the solve (unmapped, duplicate, too_small or ok) and its map entry (None: unmapped)."""
        N = corners.shape[0]
        sides = corners - corners.take(_NEXT_CORNER, axis=1)
        edge_len = np.sqrt(_sum(sides * sides, -1))                              # (N, 4)
        small = (~(_all(np.isfinite(corners).reshape(N, 8), 1)
                   & (_min(edge_len, 1) >= self.config.min_edge_px))).tolist()
        status: list[str] = []
        for id_list, found, dup, s0, n in frames:
            status += ["unmapped" if f is None else "duplicate" if i in dup else
                       "too_small" if s else "ok"
                       for i, f, s in zip(id_list, found, small[s0:s0 + n])]
        # (the mean as the sum over 4 times 0.25: np.mean's numbers)
        return 0.25 * _sum(edge_len, 1), status, [f for fr in frames for f in fr[1]]

    def _solve_rows(self, corners: np.ndarray, edge: np.ndarray, unref: np.ndarray,
                    todo: list[int], found_all: list, sol: np.ndarray, status: list[str],
                    has: list[bool], start: tuple | None = None,
                    xn: np.ndarray | None = None) -> None:
        """Measurement (7) of the detections ``todo`` into their rows of ``sol`` (N,
        SOL_COLUMNS) (their ``status`` and ``has`` updated: pnp_failed, too_far, too_oblique
        or ok; the caller clears what a rejected row must not carry). ``xn``: every row's
        :func:`normalized_points` when the caller has them (a tracked frame's)."""
        cfg = self.config
        every = len(todo) == corners.shape[0]          # (a tracked frame's case: no copies)
        sizes = np.array([found_all[k][0] for k in todo], float)
        sigma = cfg.corner_sigma(edge)
        if _any(unref, None):
            sigma = np.where(unref, cfg.sigma_unrefined_px, sigma)
        if every:
            mine, rows, refined = corners, sol, ~unref
        else:
            sigma, mine, rows, refined = sigma[todo], corners[todo], sol[todo], ~unref[todo]
            if start is not None:
                start = tuple(a[todo] for a in start)
        if xn is None:                                  # once: IPPE's start and the rows
            xn = normalized_points(self.camera, mine)
        elif not every:
            xn = xn[todo]
        r_C, R_C, R_CM, ok, resid2, pose_cov = solve_marker_positions(self.camera, mine, sizes,
                                                                      sigma, xn=xn, start=start)
        rng = np.sqrt(_sum(r_C * r_C, 1))
        if self._scale_los:
            los = r_C / np.where(ok, rng, 1.0)[:, None]
            P = los[:, :, None] * los[:, None, :]
            S = cfg.k_los * P + cfg.k_lat * (_EYE3 - P)
            R_C = S @ R_C @ S
        with np.errstate(invalid="ignore"):
            far = ~((r_C[:, 2] > 0) & (rng <= cfg.max_range_m))
            oblique = -_sum(R_CM[:, :, 2] * r_C, 1) / rng < self._cos_max
        cols = (r_C, R_C.reshape(-1, 9), None, resid2[:, None], sigma[:, None], refined[:, None],
                R_CM.reshape(-1, 9), None, pose_cov.reshape(-1, 36), xn.reshape(-1, 8),
                normalized_corner_cov(self.camera, xn, sigma).reshape(-1, 16), sizes[:, None])
        if every and _all(ok, None) and not (_any(far, None) or _any(oblique, None)):
            # every row solved and accepted (a tracked frame's case): all the columns in
            # one step (in SOL's order, _SOL_ORDER), the lists in one each
            mapped = self._map_rows[[f[3] for f in found_all]]
            np.concatenate(cols[:2] + (mapped[:, :3],) + cols[3:7] + (mapped[:, 3:],) + cols[8:],
                           axis=1, out=sol)
            has[:], status[:] = [True] * len(todo), ["ok"] * len(todo)
            return
        self._write_rows(rows, cols, todo, (ok, far, oblique), found_all, status, has)
        if not every:
            sol[todo] = rows

    def _write_rows(self, rows: np.ndarray, cols: tuple, todo: list[int], fates: tuple,
                    found_all: list, status: list[str], has: list[bool]) -> None:
        """:meth:`_solve_rows`' general case: the solved columns ``cols`` (in _SOL_ORDER, None
        for the mapped ones) into ``rows`` (one per ``todo``), each detection's status from
        ``fates`` (ok, far, oblique: (len(todo),) each) and the mapped columns of the
        accepted ones."""
        for name, col in zip(_SOL_ORDER, cols):
            if col is not None:
                rows[:, SOL[name]] = col if col.shape[1] > 1 else col[:, 0]
        accepted, map_rows = [], []
        for j, (k, g, f, o) in enumerate(zip(todo, *(a.tolist() for a in fates))):
            has[k] = g
            status[k] = st = "pnp_failed" if not g else "too_far" if f else \
                "too_oblique" if o else "ok"
            if st == "ok":
                accepted.append(j)
                map_rows.append(found_all[k][3])
        if accepted:
            mapped = self._map_rows[map_rows]
            rows[accepted, SOL["r_G"]] = mapped[:, :3]
            rows[accepted, SOL["R_GM"]] = mapped[:, 3:]

    @staticmethod
    def _frame_packed(t: float, d: Detections, status: list[str], corners: np.ndarray,
                      sol: np.ndarray, has: list[bool], frame: tuple) -> PackedFrame:
        """One frame's rows of the batch as its PackedFrame, its rejections counted."""
        _, _, _, s0, n = frame
        rej: dict[str, int] = {}
        unmapped_ids = tuple(d.unmapped_ids)
        if unmapped_ids:
            rej["unmapped"] = len(unmapped_ids)
        mine = status[s0:s0 + n]
        for st in mine:
            if st != "ok":
                rej[st] = rej.get(st, 0) + 1
        return PackedFrame(float(t), frame[0], mine, corners[s0:s0 + n], sol[s0:s0 + n],
                           has[s0:s0 + n], rej, unmapped_ids)


_NO_SOLUTIONS = np.zeros((0, SOL_COLUMNS))
# SOL's fields in their column order (_solve_rows writes an accepted frame's rows in one step)
_SOL_ORDER = ("r_C", "R_C", "r_G", "resid2", "sigma", "refined", "R_CM", "R_GM", "pose_cov",
              "corners_n", "corners_cov", "size")


def _check_sol_order() -> None:
    """_SOL_ORDER against packed.SOL, at import."""
    col = 0
    for name in _SOL_ORDER:
        c = SOL[name]
        start, stop = (c, c + 1) if isinstance(c, int) else (c.start, c.stop)
        if start != col:
            raise RuntimeError(f"packed.SOL's layout changed at {name}: update _SOL_ORDER")
        col = stop
    if col != SOL_COLUMNS:
        raise RuntimeError("packed.SOL's layout changed: update _SOL_ORDER")


_check_sol_order()

# a search's correlation below this finds nothing (true markers: 0.7-0.8; another id's pattern or
# the quad turned: up to about 0.53, and the code check of the refined quad rejects those)
_MIN_SEARCH_SCORE = 0.6
_NEXT_CORNER = np.array([1, 2, 3, 0])
