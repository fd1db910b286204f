"""The corner noise of the camera, measured from the markers' own redundancy.

Four corners (8 pixel coordinates) over-determine the 6-dof pose of a square of known size: the
Gauss-Newton fit of :func:`~.measurement.solve_marker_positions` leaves a residual with 2
degrees of freedom per marker (the fit here always estimates all 6, also for markers whose
orientation the map gives). For independent Gaussian corner noise of standard deviation sigma
per coordinate, ``resid2 / sigma^2`` (resid2: the sum of the 8 squared reprojection errors
[px^2]) is chi-square with 2 dof: mean 2, median ``2 ln 2`` (so the median of resid2 / 2 is
``ln 2 sigma^2``, not sigma^2). The residuals measure the corner noise for free, on every frame,
with the camera's real optics, blur and lighting.

What is estimated: one scale factor ``k`` of the measurement's corner model,
``sigma(e) = k sqrt(sigma_px^2 + (sigma_edge_px / e)^2)`` (e the marker's mean edge [px]). The
model's shape (its fall with the edge length, calibrated on rendered images) is kept and the
camera's noise, blur and contrast scale it as a whole (an edge-line fit's error is proportional
to the image noise over the edge gradient, both terms alike). Each marker contributes
``z = resid2 / (f sigma(e))^2`` (sigma(e) the model sigma its R was computed with), which is
``k^2`` times a chi-square with 2 dof; :func:`robust_chi2_scale` estimates ``k^2`` from the last
``window`` markers (edge-refined markers only: raw contour corners are another noise class):

1. a median step, ``c0 = median(z) / (2 ln 2)`` (a misdetection or a blurred frame moves a
   median by its share of the window only);
2. the mean of the ``z`` under ``TRIM_CHI2 c0`` (chi-square 2 dof at 1 - 1e-6: only gross
   outliers are cut) over the chi-square's mean below that cut. The mean, not the median,
   because R is calibrated for the mean square corner error and real corner errors are a
   mixture of scales (markers of other sizes, orientations, sharpness): on rendered frames
   (FloorRenderer defaults) the median step alone gives a sigma 0.76 of the trimmed mean's,
   where a single chi-square would give 1.

``f`` (``residual_factor``, 0.85) relates the residual to the R that is consistent. Measured on
rendered frames (FloorRenderer, 100 frames per set, 2,200-6,400 refined markers, against the
true corners and the true r_C): the residual-based k^2 over the true mean square corner error
per model variance is 0.96-1.01 in sigma for 2 DN noise and 0.5 px blur (three seeds; per edge
class 12-20, 20-30, 30-50 px: 0.96-1.04), 1.12 at 6 DN, 1.21 at 1.2 px blur: the edge-line
corners' correlations (two corners share each edge line) hide little of their error from the
residual. But the R of (7) is not sigma^2 (J^T J)^-1 alone: its line-of-sight factors k_los,
k_lat were calibrated with the model's sigma, which is 1.15-1.25x the true RMS corner error of
today's renders, so the f that gives an r_C NEES of 3 on the default renders is 0.76-0.83 (three
seeds), 0.92-0.94 on noisier or blurrier ones and about 1.0 on the real tagslam_test_16 corners.
0.85 sits between them: r_C NEES in auto mode 2.4-3.5 on those renders (13.4 with the fixed
model on the blurred ones), 2.1 on tagslam_test_16 (8.5 fixed);
test/vision/test_corner_noise.py and test_real_data.py measure it again.

Until ``min_markers`` were seen the estimate is the prior (``k = 1``: the configured
``sigma_px``; R is scaled by ``start_scale`` meanwhile, below); after, the prior (the start
scale) counts as ``prior_markers`` markers in a weighted mean of ``log k^2``, and ``k sigma_px``
never goes below ``floor_px``. The estimate is recomputed every ``update_every`` markers, so it
depends only on the sequence of frames fed: the pipeline feeds it where frames are applied, in their
order, so the node (detection in a worker process) and the offline run (in workers or in
process) compute the same numbers. In the main process it costs about 70 us per image of 12
markers (0.04 ms per recomputation of a 1,000-marker window, every 10 markers).

``min_markers`` and ``update_every`` are 10 (they were 50): over a sparse map that is one marker
per frame, so 50 kept the prior for 1.7 s, and a camera with 1 px corners against the prior's
0.39 px had its first frames gated (with the corners measurement, 8 dof, a recovery at 0.17 s
in 2 of 10 dense hovers; none with 10, bench/bench_measurement.py). The prior weighs
``prior_markers`` (10) markers, so ten noisy residuals move the log scale by half of their say.

Until those first ``min_markers`` (mode ``auto``), R is scaled by ``start_scale`` (2.5: the
default model's 0.39 px at a 30 px edge becomes 0.98 px, the top of the 0.3-1 px that real
cameras give, issue 11), not left at the prior: a camera noisier than the prior had its second
and third images' single marker pull a hover start over a sparse map onto the mirrored planar
solution (NIS 34 and 21 of 8 dof, 10 deg and 0.35 m off at a sigma of 1.4 deg; a recovery at
0.6-0.8 s in 5 of 50 realistic sparse hovers). Discounting the first third of a second costs
little that the next images do not give back; trusting them too much lost the start. The
prior that the estimate then blends in (``prior_markers``) is that start scale too: blended
with scale 1, ten residuals of a 1 px camera gave k = 1.6 and the next images were gated (NIS
30-80 of 8 dof) until a recovery. The blend is geometric (of ``log k^2``), because k is a scale:
an arithmetic mean of k^2 let the start's 6.25 dominate a good camera's small k^2 for the whole
window (a camera at k = 0.1 read 0.36 after 500 markers, 0.27 with a full window; the package's
renders need 0.1). Geometric, a camera at the model's k = 1 reads 1.58 / 1.09 / 1.01 after 10 /
100 / 1000 markers, one at k = 0.1 reads 0.50 / 0.13 / 0.10.

No rclpy and no cv2 here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.measurements import MarkerFrame, replace_observation
from ..errors import ConfigError, InputRejected

#: R's scale in mode auto before the camera's corner noise was measured (module docstring)
START_SCALE = 2.5


__all__ = ["CORNER_NOISE_MODES", "CornerNoiseConfig", "CornerNoiseEstimator", "TRIM_CHI2",
           "robust_chi2_scale", "scaled_corner_variance"]

CORNER_NOISE_MODES = ("auto", "fixed")

MEDIAN_CHI2_2 = 2.0 * math.log(2.0)
"""Median of chi-square with 2 dof."""

TRIM_CHI2 = -2.0 * math.log(1e-6)
"""Chi-square 2 dof quantile at 1 - 1e-6 (27.6): beyond it a marker is a gross outlier."""

_TRUNC_MEAN = 2.0 - TRIM_CHI2 * 1e-6 / (1.0 - 1e-6)
"""E[chi2_2 | chi2_2 < TRIM_CHI2] (chi2_2 is exponential with mean 2)."""


@dataclass(frozen=True)
class CornerNoiseConfig:
    """mode: ``auto`` (R of (7) from the estimate) or ``fixed`` (R from ``prior_px``; the estimate
    is still made and reported); prior_px, prior_edge_px: the measurement's corner model
    sigma_px and sigma_edge_px [px] (what the scale multiplies: for reporting and for
    ``floor_px``); window: markers kept;
    min_markers: markers before the estimate replaces the prior; prior_markers: weight of the
    prior [markers]; floor_px: lowest corner noise floor [px]; residual_factor: residual sigma
    per consistent corner sigma (module docstring); update_every: markers between
    recomputations; start_scale: in mode ``auto``, the scale of R until ``min_markers`` were
    seen (the camera not measured yet: the top of real cameras' range, module docstring)."""

    mode: str = "auto"
    prior_px: float = 0.045
    prior_edge_px: float = 1.43
    window: int = 1000
    min_markers: int = 10
    prior_markers: float = 10.0
    floor_px: float = 0.01
    residual_factor: float = 0.85
    update_every: int = 10
    start_scale: float = START_SCALE

    def __post_init__(self) -> None:
        if self.mode not in CORNER_NOISE_MODES:
            raise ConfigError(f"corner noise mode must be one of {list(CORNER_NOISE_MODES)}, "
                              f"got {self.mode!r}")
        if not (self.prior_px > 0 and self.prior_edge_px >= 0 and self.window >= 10
                and self.min_markers >= 1 and self.prior_markers >= 0 and self.floor_px > 0
                and self.residual_factor > 0 and self.update_every >= 1
                and 0 < self.start_scale < math.inf):
            raise ConfigError("corner noise config: need prior_px > 0, prior_edge_px >= 0, "
                              "window >= 10, min_markers >= 1, prior_markers >= 0, "
                              "floor_px > 0, residual_factor > 0, update_every >= 1, "
                              f"0 < start_scale < inf; got {self}")


def robust_chi2_scale(z: np.ndarray) -> float:
    """The scale c of ``z`` (n,) when ``z / c`` is chi-square with 2 dof, robustly (module
    docstring): the median step ``c0 = median(z) / (2 ln 2)``, then the mean of the ``z`` under
    ``TRIM_CHI2 c0`` divided by the chi-square's mean below that cut. NaN without a finite
    ``z``."""
    z = np.asarray(z, float).ravel()
    z = z[np.isfinite(z) & (z >= 0)]
    if z.size == 0:
        return math.nan
    c0 = _median(z) / MEDIAN_CHI2_2
    if c0 <= 0.0:
        return float(z.mean()) / 2.0
    kept = z[z < TRIM_CHI2 * c0]
    return float(kept.mean()) / _TRUNC_MEAN


def _median(z: np.ndarray) -> float:
    """``float(np.median(z))`` of a 1-D array without NaN, the same number (the middle order
    statistic, or the two middle ones' sum over 2, as numpy's mean takes it) without
    np.median's Python machinery, half of :func:`robust_chi2_scale`'s cost (it runs every
    ``update_every`` markers)."""
    h = z.size // 2
    if z.size % 2:
        return float(np.partition(z, h)[h])
    p = np.partition(z, (h - 1, h))
    return float((p[h - 1] + p[h]) / 2.0)


def scaled_corner_variance(frame: MarkerFrame, k2: float, which: Any = None,
                           k2_corners: float | None = None) -> MarkerFrame:
    """``frame`` with the R (and the pose covariance) of its markers times ``k2``, the ratio of
    corner variances (R is linear in the corner variance), and the corners' own covariance
    (``update.measurement: corners``) times ``k2_corners`` (default ``k2``); ``which``: one flag
    per marker (default: all)."""
    kc2 = k2 if k2_corners is None else k2_corners
    if (k2 == 1.0 and kc2 == 1.0) or not frame.observations:
        return frame
    flags = which if which is not None else (True,) * len(frame.observations)
    return MarkerFrame(frame.t, tuple(
        replace_observation(o, R_C=o.R_C * k2,
                            pose_cov=None if o.pose_cov is None else o.pose_cov * k2,
                            corners_cov=None if o.corners_cov is None else o.corners_cov * kc2)
        if f else o
        for o, f in zip(frame.observations, flags)))


class CornerNoiseEstimator:
    """Running estimate of the corner noise of one camera (module docstring).

    :meth:`apply` feeds one image's refined markers and returns its :class:`MarkerFrame` with
    each refined marker's R scaled by ``scale^2`` (mode ``auto``, once ``min_markers`` were
    seen; else the frame unchanged). ``scale`` is the current estimate of true corner sigma /
    modelled corner sigma, ``sigma_px = scale * prior_px`` the corner noise floor it implies
    [px], ``n_markers`` the markers in the window it is based on (0 while it is the prior)."""

    def __init__(self, config: CornerNoiseConfig | None = None) -> None:
        self.config = config or CornerNoiseConfig()
        self._z = np.zeros(self.config.window)   # resid2 / (f sigma_model)^2, a ring
        self._next = 0
        self.n_seen = 0                 # markers fed in all
        self._since = 0                 # fed since the last recomputation
        self.scale = 1.0
        self.n_markers = 0

    @property
    def sigma_px(self) -> float:
        return self.scale * self.config.prior_px

    @property
    def active(self) -> bool:
        """R is rescaled to the estimate (mode auto and enough markers seen)."""
        return self.config.mode == "auto" and self.n_markers > 0

    def feed(self, resid2: np.ndarray, sigma_model_px: np.ndarray) -> None:
        """Add markers' squared fit residuals (n,) [px^2] with the corner sigma (n,) [px] their
        R was computed with; non-finite or non-positive ones are ignored."""
        r2 = np.asarray(resid2, float).ravel()
        sig = np.asarray(sigma_model_px, float).ravel() * self.config.residual_factor
        good = (sig > 0) & (r2 >= 0) & np.isfinite(r2) & np.isfinite(sig)
        z = r2 / np.where(good, sig * sig, 1.0)
        if not good.all():
            z = z[good]
        W = self.config.window
        n = min(z.size, W)
        if n == 0:
            return
        k = self._next
        if k + n <= W:
            self._z[k:k + n] = z[-n:]
        else:
            self._z[(k + np.arange(n)) % W] = z[-n:]
        self._next = (k + n) % W
        self.n_seen += z.size
        self._since += z.size
        if self.n_seen >= self.config.min_markers and (self._since >= self.config.update_every
                                                       or self.n_markers == 0):
            self._recompute()

    def _recompute(self) -> None:
        c = self.config
        m = min(self.n_seen, c.window)
        k2 = robust_chi2_scale(self._z[:m])
        self._since = 0
        if not math.isfinite(k2):
            return
        # blended with the prior, the start scale, as a scale: on the log (module docstring);
        # in both modes, so that they report the same estimate
        w = c.prior_markers
        k2 = math.exp((w * 2.0 * math.log(c.start_scale) + m * math.log(max(k2, 1e-300)))
                      / (w + m))
        self.scale = max(math.sqrt(k2), c.floor_px / c.prior_px)
        self.n_markers = m

    def apply(self, frame: MarkerFrame, report: Any) -> MarkerFrame:
        """Feed the refined, accepted markers of ``report`` (the
        :class:`~.measurement.FrameReport` of ``frame``) and return ``frame`` with their R
        scaled by ``scale^2`` when :attr:`active` (R is linear in the corner variance). The
        observations of ``frame`` are the results of ``report`` whose status is ``ok``, in
        order (as :class:`~.measurement.MarkerMeasurer` builds them); InputRejected if they are
        not."""
        ok = [r for r in report.results if r.status == "ok"]
        if len(ok) != len(frame.observations):
            raise InputRejected(f"the report has {len(ok)} accepted markers, the frame "
                                f"{len(frame.observations)}: not the report of this frame")
        refined = [r.refined for r in ok]
        if not any(refined):
            return frame
        fed = ok if all(refined) else [r for r in ok if r.refined]
        self.feed(np.array([r.resid2_px2 for r in fed]), np.array([r.sigma_px for r in fed]))
        if self.active:
            k2 = self.scale ** 2
        elif self.config.mode == "auto" and self.config.start_scale != 1.0:
            k2 = self.config.start_scale ** 2       # not measured yet (module docstring)
        else:
            return frame
        # the corners themselves (update.measurement corners) take the corner sigma the
        # residuals measure, k f sigma_model: f calibrates the R of (7) (module docstring)
        return scaled_corner_variance(frame, k2, refined, k2 * self.config.residual_factor ** 2)

    def diagnostics(self) -> dict[str, float | int | str]:
        """The /diagnostics values: ``vision.corner_sigma_px`` and ``vision.corner_sigma_edge_px``
        (the corner model the estimate implies: the values of ``vision.sigma_px`` and
        ``vision.sigma_edge_px`` that freeze it; the prior before ``min_markers``),
        ``vision.corner_sigma_scale`` (over the configured model; before ``min_markers`` R is
        the model's times ``start_scale``, which is not reported here),
        ``vision.corner_sigma_markers`` (markers it is based on) and ``vision.corner_noise``
        (the mode)."""
        return {"vision.corner_sigma_px": float(self.sigma_px),
                "vision.corner_sigma_edge_px": float(self.scale * self.config.prior_edge_px),
                "vision.corner_sigma_scale": float(self.scale),
                "vision.corner_sigma_markers": int(self.n_markers),
                "vision.corner_noise": self.config.mode}
