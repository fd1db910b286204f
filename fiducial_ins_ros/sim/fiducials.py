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
from ..core.rotations import euler_to_D
from ..vision.camera import CameraModel
from ..vision.markers import MarkerMap


@dataclass(frozen=True)
class MarkerNoiseModel:
    lateral_sigma_per_m: float = 1.0e-3     # [m per m of range]
    range_sigma_per_m2: float = 4.0e-3      # [m per m^2 of range]

    def covariance(self, r_C: np.ndarray) -> np.ndarray:
        d = float(np.linalg.norm(r_C))
        u = r_C / d
        uu = np.outer(u, u)
        return (self.lateral_sigma_per_m * d) ** 2 * (np.eye(3) - uu) + \
            (self.range_sigma_per_m2 * d * d) ** 2 * uu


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
        self.margin = edge_margin_px
        self.min_edge_px = min_edge_px
        self._ids = list(marker_map.markers)
        self._centres = marker_map.positions()
        self._corners = np.array([marker_map.markers[i].corners_G() for i in self._ids])  # (n,4,3)
        self._normals = np.array([marker_map.markers[i].R_GM[:, 2] for i in self._ids])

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
        """One camera frame at time t from the true body pose: seed (9) plus noise (7)."""
        D_BG = euler_to_D(alpha)
        obs = []
        for i in self.visible(r_G_BG, alpha):
            r_G_iG = self._centres[i]
            r_C = self.D_CB @ (D_BG @ (r_G_iG - r_G_BG) - self.r_B_CB)     # seed (9)
            R = self.noise.covariance(r_C)
            y = r_C + np.linalg.cholesky(R) @ self.rng.standard_normal(3)    # seed (7)
            obs.append(MarkerObservation(self._ids[i], y, R, r_G_iG.copy()))
        return MarkerFrame(float(t), tuple(obs))


class CornerSimulator:
    """Marker frames through the vision's own measurement: the four corners of every marker in
    view are projected through the (possibly distorted) camera from the true pose and the *true*
    marker positions, disturbed by Gaussian pixel noise of ``corner_sigma_px`` per coordinate,
    and handed as detections to :class:`~fiducial_ins_ros.vision.measurement.MarkerMeasurer`,
    which solves measurement (7) and its covariance against the *mapped* positions, as it does
    for a real detector's corners. Frames are dropped with ``drop_probability``.

    This is the realistic profile's camera at signal level (no images): what an image-based run
    adds beyond it, blur and lighting, is the renderer's (:mod:`.render`).
    """

    def __init__(self, true_map: MarkerMap, measurer, camera: CameraModel, D_CB: np.ndarray,
                 r_B_CB: np.ndarray, corner_sigma_px: float, seed: int = 0,
                 drop_probability: float = 0.0, min_edge_px: float = 10.0):
        from ..vision.detector import Detections

        self._Detections = Detections
        self.geometry = MarkerSimulator(true_map, camera, D_CB, r_B_CB, seed=seed,
                                        min_edge_px=min_edge_px)
        self.measurer = measurer
        self.corner_sigma_px = float(corner_sigma_px)
        self.drop_probability = float(drop_probability)
        self.rng = np.random.default_rng(seed)

    def dropped(self) -> bool:
        """Whether the next frame is lost (drawn once per frame, whatever is in view)."""
        return self.drop_probability > 0.0 and self.rng.random() < self.drop_probability

    def measure(self, t: float, r_G_BG: np.ndarray, alpha: np.ndarray) -> MarkerFrame:
        g = self.geometry
        vis = g.visible(r_G_BG, alpha)
        if not vis:
            return MarkerFrame(float(t), ())
        D_CG = g.D_CB @ euler_to_D(alpha)
        r_G_CG = r_G_BG + euler_to_D(alpha).T @ g.r_B_CB
        c_C = (g._corners[vis] - r_G_CG) @ D_CG.T                         # (m, 4, 3)
        uv = g.camera.project(c_C.reshape(-1, 3)).reshape(-1, 4, 2)
        uv = uv + self.corner_sigma_px * self.rng.standard_normal(uv.shape)
        det = self._Detections(np.array([g._ids[i] for i in vis]), uv, np.ones(len(vis), bool))
        frame, _ = self.measurer.measure(float(t), det)
        return frame
