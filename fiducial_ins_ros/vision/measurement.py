"""From detected corners to the seed's measurement (7): r_C^{i/C} and its covariance R.

For each detected, mapped marker i the four corner pixels are turned into the position of the
marker's centre relative to the camera, in camera (optical) coordinates, ``r_C_iC`` (the
translation vector of the marker pose), with ``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)`` followed by
a Levenberg-Marquardt refinement (``solvePnPRefineLM``, the maximum-likelihood pose for
isotropic Gaussian corner noise), using the marker's own size from the map and the camera's
distortion: plumb_bob / rational_polynomial go to OpenCV directly; for equidistant the corners are
undistorted with ``cv2.fisheye.undistortPoints`` first and PnP runs with zero distortion.

Covariance (the R of (7)): the corner pixels are modelled as independent with standard
deviation ``sigma(e) = sqrt(sigma_px^2 + (sigma_edge_px / e)^2)`` per coordinate, e the marker's
mean edge length [px]: the edge-line fit averages more pixels on larger markers, so the corner
noise falls with size down to a floor. With J the 8 x 6 Jacobian of the four reprojected
(distorted) corners with respect to the pose (small rotation, translation), the Gauss-Newton
covariance of the pose is ``sigma^2 (J^T J)^-1``; its translation block is then rescaled along
and across the line of sight, ``R_C = S C S`` with ``S = k_los P + k_lat (I - P)``, P the
projector on the line of sight. The two factors are calibrated, because the corner errors of an
edge-line fit are correlated (two corners share each line): the quad's centre is better known
than independent corners imply (k_lat < 1) and its size a little worse (k_los > 1). J is computed
by central differences through :meth:`CameraModel.project`, for all markers of a frame at once,
so every distortion model is handled the same way. ``sigma_px`` was calibrated on rendered
images against the true corners: RMS corner error 0.10 px at 12-20 px edges, 0.071 at 20-30,
0.051 at 30-50, 0.048 above 50 (test/vision/test_measurement.py checks the resulting NEES).

Rejections (counted per reason in :class:`FrameReport`): ``unmapped`` id not in the map,
``duplicate`` the same id more than once in a frame (all copies rejected: one of them is a
misdetection or a second physical copy and there is no telling which), ``too_small`` marker
edge below ``min_edge_px``, ``too_far`` range beyond ``max_range_m`` (or behind the camera),
``too_oblique`` angle between the marker normal and the line of sight above
``max_view_angle_deg``, ``pnp_failed`` no finite pose or a singular Jacobian, ``bad_image`` the
image itself is unusable (wrong type, shape or size). No rclpy here.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import cv2
import numpy as np

from ..core.measurements import MarkerFrame, MarkerObservation
from ..errors import ConfigError, InputRejected
from .camera import CameraModel
from .detector import Detections, DetectorConfig, MarkerDetector, undistort_pixels
from .markers import MarkerMap

__all__ = ["MeasurementConfig", "MarkerResult", "FrameReport", "MarkerMeasurer",
           "REJECTION_REASONS", "marker_object_points", "solve_marker_positions"]

REJECTION_REASONS = ("bad_image", "unmapped", "duplicate", "too_small", "too_far",
                     "too_oblique", "pnp_failed")


@dataclass(frozen=True)
class MeasurementConfig:
    """sigma_px, sigma_edge_px: corner noise model ``sqrt(sigma_px^2 + (sigma_edge_px / e)^2)``
    per pixel coordinate [px], e the mean edge [px] (calibrated on rendered 640x480 images with
    2 DN noise and 0.5 px blur; real cameras need more, e.g. sigma_px 0.3); k_los, k_lat: scale
    of the standard deviation along and across the line of sight (calibrated: 1.04-1.2 and
    0.46-0.48 on two sets of 100 rendered frames, other than the test's); sigma_unrefined_px:
    corner noise of a marker whose edge refinement failed (raw contour corners); max_range_m: reject
    markers farther than this [m]; min_edge_px: reject markers whose shortest edge is shorter
    [px]; max_view_angle_deg: reject markers seen more obliquely [deg]."""

    sigma_px: float = 0.045
    sigma_edge_px: float = 1.43
    k_los: float = 0.9
    k_lat: float = 0.43
    sigma_unrefined_px: float = 1.0
    max_range_m: float = 15.0
    min_edge_px: float = 12.0
    max_view_angle_deg: float = 75.0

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


@dataclass(frozen=True)
class MarkerResult:
    """One detection and what became of it: status ``"ok"`` or a rejection reason."""

    marker_id: int
    corners: np.ndarray                 # (4, 2) px, OpenCV order
    status: str
    r_C_iC: np.ndarray | None = None    # (3,) [m]
    R_C: np.ndarray | None = None       # (3, 3) [m^2]


@dataclass(frozen=True)
class FrameReport:
    """What happened to one image: per-detection results, rejections counted by reason, timing."""

    t: float
    results: tuple[MarkerResult, ...]
    rejections: dict[str, int]
    unmapped_ids: tuple[int, ...] = ()
    error: str = ""                     # why the image was unusable (then rejections bad_image)
    detect_ms: float = 0.0
    measure_ms: float = 0.0

    @property
    def n_accepted(self) -> int:
        return sum(r.status == "ok" for r in self.results)


def marker_object_points(size: float) -> np.ndarray:
    """Corners (4, 3) in the marker frame in OpenCV order, as SOLVEPNP_IPPE_SQUARE requires."""
    s = size / 2.0
    return np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])


def solve_marker_positions(camera: CameraModel, corners: np.ndarray, sizes: np.ndarray,
                           sigma_px: float | np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement (7) for n markers: corners (n, 4, 2) [px], edge sizes (n,) [m] and corner
    noise sigma_px (scalar or (n,)) [px] ->
    ``(r_C_iC (n, 3), R_C (n, 3, 3), R_CM (n, 3, 3) marker attitudes, ok (n,) bool)``."""
    corners = np.ascontiguousarray(corners, np.float64).reshape(-1, 4, 2)
    n = corners.shape[0]
    sig = np.broadcast_to(np.asarray(sigma_px, float), (n,))
    r_C = np.full((n, 3), np.nan)
    R_CM = np.full((n, 3, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    ok = np.zeros(n, bool)
    if n == 0:
        return r_C, cov, R_CM, ok
    if camera.distortion_model == "equidistant" and camera.is_distorted:
        img_pts = undistort_pixels(camera, corners.reshape(-1, 2)).reshape(n, 4, 2)
        D = np.zeros(5)
    else:
        img_pts, D = corners, camera.D
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)
    for k in range(n):
        obj = marker_object_points(float(sizes[k]))
        pts = np.ascontiguousarray(img_pts[k], np.float64)
        if not np.all(np.isfinite(pts)):
            continue
        try:
            good, rvec, tvec = cv2.solvePnP(obj, pts, camera.K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if good:
                rvec, tvec = cv2.solvePnPRefineLM(obj, pts, camera.K, D, rvec, tvec, crit)
        except cv2.error:
            continue
        if not good or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        r_C[k] = tvec.ravel()
        R_CM[k] = cv2.Rodrigues(rvec)[0]
        ok[k] = True
    if np.any(ok):
        idx = np.nonzero(ok)[0]
        J = _pose_jacobians(camera, R_CM[idx], r_C[idx], sizes[idx])          # (m, 8, 6)
        JtJ = np.einsum("mki,mkj->mij", J, J)
        good_j = np.linalg.cond(JtJ) < 1e12
        for j, k in enumerate(idx):
            if good_j[j]:
                cov[k] = sig[k] ** 2 * np.linalg.inv(JtJ[j])[3:, 3:]
            else:
                ok[k] = False
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return r_C, cov, R_CM, ok


def _pose_jacobians(camera: CameraModel, R_CM: np.ndarray, t_C: np.ndarray, sizes: np.ndarray,
                    h: float = 1e-6) -> np.ndarray:
    """d(pixels of the 4 corners)/d(dtheta, t), (m, 8, 6), for poses ``p = exp(dtheta) R X + t``,
    by central differences through the full camera model (all markers in one project call)."""
    m = R_CM.shape[0]
    X = np.stack([marker_object_points(float(s)) for s in sizes])             # (m, 4, 3)
    P = np.einsum("mij,mkj->mki", R_CM, X) + t_C[:, None, :]                  # (m, 4, 3)
    RX = P - t_C[:, None, :]
    E = np.eye(3)
    # dP/dparam (m, 4, 3, 6): rotation columns e_k x RX, translation columns identity
    dP = np.empty((m, 4, 3, 6))
    for k in range(3):
        dP[..., k] = np.cross(E[k], RX)
    dP[..., 3:] = E
    # d pixel / dP by central differences on the projection
    offs = np.concatenate((np.eye(3) * h, -np.eye(3) * h))                    # (6, 3)
    Pp = (P[:, :, None, :] + offs).reshape(-1, 3)
    uv = camera.project(Pp).reshape(m, 4, 2, 3, 2)                             # +/-, axis, uv
    dpix = (uv[:, :, 0] - uv[:, :, 1]) / (2 * h)                               # (m, 4, 3, 2)
    J = np.einsum("mkai,mkap->mkip", dpix, dP)                                # (m, 4, 2, 6)
    return J.reshape(m, 8, 6)


class MarkerMeasurer:
    """Detector + measurement (7): the one entry point the nodes and the CLI call.

    ``process(t, image)`` returns the :class:`MarkerFrame` for the filter and a
    :class:`FrameReport` with every detection's fate.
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

    def process(self, t: float, image: np.ndarray) -> tuple[MarkerFrame, FrameReport]:
        """Detect and measure in one 8-bit mono image stamped ``t`` [s]. An unusable image gives
        an empty frame with a ``bad_image`` rejection and the reason in ``report.error``."""
        t0 = time.perf_counter()
        try:
            detections = self.detector.detect(image)
        except InputRejected as e:
            return (MarkerFrame(float(t), ()),
                    FrameReport(float(t), (), {"bad_image": 1}, error=str(e)))
        t1 = time.perf_counter()
        frame, report = self.measure(t, detections)
        t2 = time.perf_counter()
        return frame, FrameReport(report.t, report.results, report.rejections,
                                  report.unmapped_ids, "", (t1 - t0) * 1e3, (t2 - t1) * 1e3)

    def measure(self, t: float, detections: Detections) -> tuple[MarkerFrame, FrameReport]:
        """Measurement (7) for already detected markers (e.g. corners from another detector)."""
        cfg = self.config
        rej: Counter[str] = Counter()
        if detections.unmapped_ids:
            rej["unmapped"] += len(detections.unmapped_ids)
        ids = np.asarray(detections.ids, int).ravel()
        corners = np.asarray(detections.corners, float).reshape(-1, 4, 2)
        status = ["ok"] * ids.size
        dup = set(detections.duplicate_ids)
        edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).min(axis=1) \
            if ids.size else np.zeros(0)
        for k, mid in enumerate(ids):
            if int(mid) not in self.marker_map:
                status[k] = "unmapped"
            elif int(mid) in dup:
                status[k] = "duplicate"
            elif not np.all(np.isfinite(corners[k])) or not edges[k] >= cfg.min_edge_px:
                status[k] = "too_small"
        todo = [k for k in range(ids.size) if status[k] == "ok"]
        sizes = np.array([self.marker_map.markers[int(ids[k])].size for k in todo])
        mean_edge = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).mean(axis=1)
        sigma = cfg.corner_sigma(mean_edge)
        refined = np.asarray(detections.refined, bool).ravel()
        if refined.size == ids.size:
            sigma = np.where(refined, sigma, cfg.sigma_unrefined_px)
        r_C, R_C, R_CM, ok = solve_marker_positions(self.camera, corners[todo], sizes,
                                                    sigma[todo])
        if self._scale_los and len(todo):
            los = r_C / np.linalg.norm(r_C, axis=1, keepdims=True)
            P = los[:, :, None] * los[:, None, :]
            S = cfg.k_los * P + cfg.k_lat * (np.eye(3) - P)
            R_C = S @ R_C @ S
        results: list[MarkerResult] = []
        obs: list[MarkerObservation] = []
        sol = {k: j for j, k in enumerate(todo)}
        for k, mid in enumerate(ids):
            j = sol.get(k)
            st = status[k]
            if j is not None:
                rng = float(np.linalg.norm(r_C[j])) if ok[j] else math.nan
                if not ok[j]:
                    st = "pnp_failed"
                elif not (r_C[j, 2] > 0 and rng <= cfg.max_range_m):
                    st = "too_far"
                elif float(-R_CM[j][:, 2] @ r_C[j]) / rng < self._cos_max:
                    st = "too_oblique"
            if st != "ok":
                rej[st] += 1
                results.append(MarkerResult(int(mid), corners[k].copy(), st,
                                            None if j is None or not ok[j] else r_C[j].copy(),
                                            None if j is None or not ok[j] else R_C[j].copy()))
                continue
            marker = self.marker_map.markers[int(mid)]
            results.append(MarkerResult(int(mid), corners[k].copy(), "ok", r_C[j].copy(),
                                        R_C[j].copy()))
            obs.append(MarkerObservation(int(mid), r_C[j].copy(), R_C[j].copy(),
                                         np.asarray(marker.r_G_iG, float).copy()))
        return (MarkerFrame(float(t), tuple(obs)),
                FrameReport(float(t), tuple(results), dict(rej), tuple(detections.unmapped_ids)))
