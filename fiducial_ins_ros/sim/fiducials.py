"""Signal-level marker measurements per seed (7)/(9): what a perfect detector plus PnP would
return, with noise that grows with range. No images (those come from :mod:`.render`).

Noise model (stated once): in camera coordinates, with ``d = |r_C^{i/C}|`` and ``u`` the line of
sight, the error has standard deviation ``lateral_sigma_per_m * d`` across the line of sight and
``range_sigma_per_m2 * d^2`` along it:
``R = (lat d)^2 (I - u u^T) + (rng d^2)^2 u u^T``. This is the shape PnP on a square of fixed
size gives: lateral error ~ d sigma_px / f, depth error ~ d^2 sigma_px / (f s). Defaults fit a
0.2 m tag seen by a 640 px, 90 degree camera with 0.3 px corner noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.measurements import MarkerFrame, MarkerObservation
from ..core.rotations import euler_to_D, rotvec_to_matrix
from ..vision.camera import CameraModel
from ..vision.markers import MarkerMap


@dataclass(frozen=True)
class MarkerNoiseModel:
    """Position noise (module docstring) and the marker attitude's: rotation about the marker's
    normal ``inplane_sigma_per_m * d``, about the axes in its plane ``tilt_sigma_per_m * d``
    [rad] (what the corner fit gives for 0.3 px corners on that 0.2 m tag: the in-plane angle
    from the corners' spread, the tilt from the small perspective of a distant square)."""

    lateral_sigma_per_m: float = 1.0e-3     # [m per m of range]
    range_sigma_per_m2: float = 4.0e-3      # [m per m^2 of range]
    inplane_sigma_per_m: float = 4.0e-3     # [rad per m of range]
    tilt_sigma_per_m: float = 2.0e-2        # [rad per m of range]

    def covariance(self, r_C: np.ndarray) -> np.ndarray:
        """R (..., 3, 3) of the positions ``r_C`` (..., 3) (module docstring)."""
        r_C = np.asarray(r_C, float)
        d = np.linalg.norm(r_C, axis=-1)[..., None, None]
        u = r_C[..., :, None] / d
        uu = u * np.swapaxes(u, -1, -2)
        return (self.lateral_sigma_per_m * d) ** 2 * (np.eye(3) - uu) + \
            (self.range_sigma_per_m2 * d * d) ** 2 * uu

    def rotation_covariance(self, d, n_C: np.ndarray) -> np.ndarray:
        """Covariance (..., 3, 3) of the marker attitude's rotation vector in C at the ranges
        ``d`` (...), ``n_C`` (..., 3) its normal."""
        n_C = np.asarray(n_C, float)
        d = np.asarray(d, float)[..., None, None]
        nn = n_C[..., :, None] * n_C[..., None, :]
        return (self.inplane_sigma_per_m * d) ** 2 * nn + \
            (self.tilt_sigma_per_m * d) ** 2 * (np.eye(3) - nn)


class MarkerSimulator:
    """Noisy r_C^{i/C} of every mapped marker fully in the camera's view."""

    def __init__(self, marker_map: MarkerMap, camera: CameraModel, D_CB: np.ndarray,
                 r_B_CB: np.ndarray, noise: MarkerNoiseModel | None = None, seed: int = 0,
                 edge_margin_px: float = 2.0, min_edge_px: float = 10.0):
        self.map = marker_map
        self.camera = camera
        self.D_CB = np.asarray(D_CB, float)
        self.r_B_CB = np.asarray(r_B_CB, float)
        self.noise = noise or MarkerNoiseModel()
        self.rng = np.random.default_rng(seed)
        self.rng_attitude = np.random.default_rng([seed, 0xA77])   # apart from the positions'
        self.margin = edge_margin_px
        self.min_edge_px = min_edge_px
        self._ids = list(marker_map.markers)
        self._centres = marker_map.positions()
        self._corners = np.array([marker_map.markers[i].corners_G() for i in self._ids])  # (n,4,3)
        self._normals = np.array([marker_map.markers[i].R_GM[:, 2] for i in self._ids])
        self._R_GM = np.array([marker_map.markers[i].R_GM for i in self._ids]).reshape(-1, 3, 3)

    def visible(self, r_G_BG: np.ndarray, alpha: np.ndarray) -> list[int]:
        """Indices (into the map's order) of markers whose four corners are all in the image."""
        D_BG = euler_to_D(alpha)
        D_CG = self.D_CB @ D_BG
        r_G_CG = r_G_BG + D_BG.T @ self.r_B_CB
        # facing the camera and in front of it
        to_cam = r_G_CG - self._centres
        facing = np.einsum("ij,ij->i", to_cam, self._normals) > 0
        c_C = (self._corners - r_G_CG) @ D_CG.T                       # (n, 4, 3)
        ahead = (c_C[:, :, 2] > 0.05).all(axis=1)
        cand = np.flatnonzero(facing & ahead)
        if cand.size == 0:
            return []
        uv = self.camera.project(c_C[cand].reshape(-1, 3)).reshape(-1, 4, 2)
        inside = np.isfinite(uv).all(axis=(1, 2)) & \
            self.camera.in_image(uv.reshape(-1, 2), self.margin).reshape(-1, 4).all(axis=1)
        edges = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).min(axis=1)
        return [int(i) for i in cand[inside & (edges >= self.min_edge_px)]]

    def measure(self, t: float, r_G_BG: np.ndarray, alpha: np.ndarray) -> MarkerFrame:
        """One camera frame at time t from the true body pose: seed (9) plus noise (7), and the
        marker's attitude in C with its noise (for the single-marker fix and the marker yaw)."""
        D_BG = euler_to_D(alpha)
        D_CG = self.D_CB @ D_BG
        idx = self.visible(r_G_BG, alpha)
        n = len(idx)
        r_G = self._centres[idx].reshape(n, 3)
        r_C = ((r_G - r_G_BG) @ D_BG.T - self.r_B_CB) @ self.D_CB.T         # seed (9)
        R = self.noise.covariance(r_C)
        # every marker's draws in turn, as one marker at a time would take them
        y = r_C + np.einsum("nij,nj->ni", np.linalg.cholesky(R),
                            self.rng.standard_normal((n, 3)))                # seed (7)
        R_CM_true = D_CG @ self._R_GM[idx].reshape(n, 3, 3)
        C_rot = self.noise.rotation_covariance(np.linalg.norm(r_C, axis=1), R_CM_true[:, :, 2])
        phi = np.einsum("nij,nj->ni", np.linalg.cholesky(C_rot),
                        self.rng_attitude.standard_normal((n, 3)))
        pose_cov = np.zeros((n, 6, 6))
        pose_cov[:, :3, :3], pose_cov[:, 3:, 3:] = C_rot, R
        obs = [MarkerObservation(self._ids[i], y[k], R[k], r_G[k].copy(),
                                 rotvec_to_matrix(phi[k]) @ R_CM_true[k], self._R_GM[i].copy(),
                                 pose_cov[k])
               for k, i in enumerate(idx)]
        return MarkerFrame(float(t), tuple(obs))


class CornerSimulator:
    """Marker frames through the vision's own measurement: the four corners of every marker in
    view are projected through the (possibly distorted) camera from the true pose and the *true*
    marker positions, disturbed as an edge-line detector disturbs them (:func:`edge_line_noise`:
    each of the four edge lines shifted and turned, the corners where the disturbed lines meet;
    ``corner_sigma_px`` per corner coordinate for a 30 px edge, more for smaller markers and less
    for larger ones, :func:`corner_noise_shape`), and handed as detections to :class:`~fiducial_ins_ros.vision.measurement.MarkerMeasurer`,
    which solves measurement (7) and its covariance against the *mapped* positions, as it does
    for a real detector's corners; ``corner_noise`` (a
    :class:`~fiducial_ins_ros.vision.corner_noise.CornerNoiseEstimator`, as the pipeline holds
    one) then scales R to the corner noise the fit residuals measure. Frames are dropped with
    ``drop_probability``.

    This is the realistic profile's camera at signal level (no images): what an image-based run
    adds beyond it, blur and lighting, is the renderer's (:mod:`.render`).
    """

    def __init__(self, true_map: MarkerMap, measurer, camera: CameraModel, D_CB: np.ndarray,
                 r_B_CB: np.ndarray, corner_sigma_px: float, seed: int = 0,
                 drop_probability: float = 0.0, min_edge_px: float = 10.0, corner_noise=None):
        from ..vision.detector import Detections

        self._Detections = Detections
        self.geometry = MarkerSimulator(true_map, camera, D_CB, r_B_CB, seed=seed,
                                        min_edge_px=min_edge_px)
        self.measurer = measurer
        self.corner_sigma_px = float(corner_sigma_px)
        self.drop_probability = float(drop_probability)
        self.corner_noise = corner_noise
        self.rng = np.random.default_rng(seed)

    def dropped(self) -> bool:
        """Whether the next frame is lost (drawn once per frame, whatever is in view)."""
        from .render import drop_frame

        return drop_frame(self.rng, self.drop_probability)

    def measure(self, t: float, r_G_BG: np.ndarray, alpha: np.ndarray) -> MarkerFrame:
        g = self.geometry
        vis = g.visible(r_G_BG, alpha)
        if not vis:
            return MarkerFrame(float(t), ())
        D_CG = g.D_CB @ euler_to_D(alpha)
        r_G_CG = r_G_BG + euler_to_D(alpha).T @ g.r_B_CB
        c_C = (g._corners[vis] - r_G_CG) @ D_CG.T                         # (m, 4, 3)
        uv = g.camera.project(c_C.reshape(-1, 3)).reshape(-1, 4, 2)
        edge = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).mean(axis=1)
        uv = edge_line_noise(uv, self.corner_sigma_px * corner_noise_shape(edge), self.rng)
        det = self._Detections(np.array([g._ids[i] for i in vis]), uv, np.ones(len(vis), bool))
        frame, report = self.measurer.measure(float(t), det)
        if self.corner_noise is not None:
            frame = self.corner_noise.apply(frame, report)
        return frame


def corner_noise_shape(edge_px: np.ndarray) -> np.ndarray:
    """How corner noise grows as markers get smaller: ``sqrt(0.2^2 + (10 / e)^2)`` relative to a
    30 px edge e (the vision's default corner model: an edge-line fit averages the pixels along
    the edge, so its noise falls with the edge's length down to a floor); 1.39 at 20 px, 0.72 at
    50 px, 0.58 at 100 px."""
    e = np.maximum(np.asarray(edge_px, float), 1.0)
    return np.sqrt(0.04 + (10.0 / e) ** 2) / np.sqrt(0.04 + (10.0 / 30.0) ** 2)


def edge_line_noise(uv: np.ndarray, sigma_px, rng: np.random.Generator) -> np.ndarray:
    """Corners (m, 4, 2) [px] as an edge-line fit finds them: each edge line (corner k to k+1)
    shifted along its normal by N(0, (sigma/2)^2) and turned about its midpoint by
    N(0, 3 sigma^2 / L^2) (L its length), the corners where neighbouring disturbed lines meet.
    At a line's ends that is a normal displacement of sigma: each corner coordinate has about
    ``sigma_px`` of noise, but the errors of corners sharing a line are correlated, as those of
    real detectors are (so the centre and size of the quad are better known than four
    independent corners would give; the k_los, k_lat factors of the measurement model it).
    ``sigma_px``: one value, or one per marker (m,)."""
    if uv.size == 0:
        return uv
    sigma_px = np.broadcast_to(np.asarray(sigma_px, float), (uv.shape[0],))[:, None, None]
    a = uv
    b = np.roll(uv, -1, axis=1)                       # edge k runs from corner k to corner k+1
    d = b - a
    L = np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-9)
    d = d / L
    n = np.stack((-d[..., 1], d[..., 0]), axis=-1)
    shift = rng.normal(0.0, 0.5 * sigma_px, L.shape)
    turn = rng.normal(0.0, 1.0, L.shape) * (np.sqrt(3.0) * sigma_px / L)
    p = 0.5 * (a + b) + shift * n                     # a point on each disturbed line
    dd = d + turn * n                                 # its direction (first order in the turn)
    # corner k is where edge k-1 (ending there) meets edge k (starting there)
    p0, d0 = np.roll(p, 1, axis=1), np.roll(dd, 1, axis=1)
    cross = d0[..., 0] * dd[..., 1] - d0[..., 1] * dd[..., 0]
    w = p - p0
    s = (w[..., 0] * dd[..., 1] - w[..., 1] * dd[..., 0]) / np.where(np.abs(cross) > 1e-12, cross, 1e-12)
    return p0 + s[..., None] * d0
