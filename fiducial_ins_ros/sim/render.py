"""The simulator's downward camera: an 8-bit mono image of the marker floor from a camera pose.

Each marker is an OpenCV ArUco / AprilTag texture (black border, data bits, a white quiet zone of
``quiet_zone_cells`` cells around it) on a uniform grey floor. Rendering is perspective-exact: for
every marker in view the homography from its texture to the image is built from the projected
corners of its quiet-zone square and the texture is warped into a region of interest only.

Anti-aliasing: each marker's texture is kept as a pyramid of crisp levels with a whole number of
texels per code cell (24, 19, 15, 12, 10, 8, 6, 5, 4, 3, 2, 1: about a factor 1.25 apart); the
coarsest level whose texel is still no larger than one image pixel is warped with bilinear
interpolation. Every cell boundary, the black square's edges included, then lies on a texel
boundary, where bilinear interpolation is a ramp symmetric about the edge (a box of one texel,
close to a pixel's own integration), so edge positions are unbiased. (Box-filtered levels of
arbitrary size, as before, put the edges at a fixed fraction of a texel per level; the
interpolated ramp is then lopsided the same way on all four sides and the rendered black square
came out larger or smaller by up to 0.1 px depending on the marker's size in the image: on
average corners sat 0.02 px outward, a 64 px marker 0.14 % too large.) Optional optics blur is a
Gaussian of ``blur_sigma_px``.

Distortion (plumb_bob, rational_polynomial, equidistant): the scene is rendered into an ideal
pinhole canvas large enough to cover the distorted field of view, then resampled with a map
precomputed once (for each distorted pixel, its undistorted source position).

Motion blur: the exposure is centred on the stamp; the camera moves with constant angular rate
``omega_C`` and velocity ``v_C`` (both in camera coordinates) and the sub-renders over the
exposure are averaged (their number grows with the pixel motion). The pose convention matches
the seed's kinematics (1): ``d/dt D_CG = -[omega_C x] D_CG``.

Sensor noise: additive Gaussian, seeded. The image of frame k depends only on ``seed``, k and the
pose, so a run is reproducible. OpenCV's RNG is reseeded for each frame (it is 4x faster than
numpy's for a 640x480 frame).

numpy and cv2 only, no rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError
from ..vision.camera import CameraModel
from ..vision.detector import aruco_dictionary
from ..vision.markers import MarkerMap

__all__ = ["FloorRenderer", "Motion", "camera_pose_from_body", "true_corners_px",
           "random_downward_poses", "markers_fully_in_view", "radial_corner_errors"]

D_CB_DOWN = np.diag([1.0, -1.0, -1.0])
"""Default mounting: camera x = body x, y = -body y, z = -body z (looking down), MODEL.md (9)."""


@dataclass(frozen=True)
class Motion:
    """Camera motion during the exposure: angular rate and velocity in camera coordinates."""

    omega_C: np.ndarray          # [rad/s], angular velocity of C w.r.t. G, in C
    v_C: np.ndarray              # [m/s], velocity of C's origin w.r.t. G, in C
    exposure_s: float = 0.002


def camera_pose_from_body(D_BG: np.ndarray, r_G_BG: np.ndarray, D_CB: np.ndarray = D_CB_DOWN,
                          r_B_CB: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera attitude and position from the body pose and the mounting (seed (9)):
    ``D_CG = D_CB D_BG``, ``r_G_CG = r_G_BG + D_BG^T r_B_CB``."""
    D_BG = np.asarray(D_BG, float)
    r_B = np.zeros(3) if r_B_CB is None else np.asarray(r_B_CB, float)
    return np.asarray(D_CB, float) @ D_BG, np.asarray(r_G_BG, float) + D_BG.T @ r_B


def true_corners_px(marker_map: MarkerMap, camera: CameraModel, D_CG: np.ndarray,
                    r_G_CG: np.ndarray, ids=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth for a camera pose: ``(ids (n,), corners (n,4,2) px in OpenCV order,
    r_C_iC (n,3))`` for the markers ``ids`` (default: all), projected with the full camera model.
    Corners of markers behind the camera are NaN."""
    ids = marker_map.ids if ids is None else np.asarray(ids, int)
    D_CG = np.asarray(D_CG, float)
    r = np.asarray(r_G_CG, float)
    corners_G = np.array([marker_map.markers[int(i)].corners_G() for i in ids]).reshape(-1, 3)
    centres_G = np.array([marker_map.markers[int(i)].r_G_iG for i in ids]).reshape(-1, 3)
    p_C = (corners_G - r) @ D_CG.T
    uv = camera.project(p_C).reshape(-1, 4, 2)
    return ids, uv, (centres_G - r) @ D_CG.T


def _rotation_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix exp([phi x]) (Rodrigues)."""
    R, _ = cv2.Rodrigues(np.asarray(phi, float).reshape(3, 1))
    return R


class FloorRenderer:
    """Renders the floor and its markers as seen by ``camera``.

    marker_map: the markers (any cv2.aruco dictionary; ``size`` is the black square's edge);
    noise_sigma: sensor noise standard deviation [DN]; blur: apply the optics blur of
    ``blur_sigma_px`` [px]; seed: noise seed; floor, black, white: grey levels [DN];
    quiet_zone_cells: white border width in cells of the code.
    """

    _LEVEL_RATIO = 1.25
    _MAX_PPC = 24.0              # texels per code cell at the finest pyramid level
    _NEAR = 0.02                 # [m] markers with a corner closer than this in z are culled

    def __init__(self, marker_map: MarkerMap, camera: CameraModel, *, noise_sigma: float = 2.0,
                 blur: bool = True, blur_sigma_px: float = 0.5, seed: int = 0,
                 floor: float = 120.0, black: float = 25.0, white: float = 230.0,
                 quiet_zone_cells: float = 1.0) -> None:
        if noise_sigma < 0 or blur_sigma_px < 0 or quiet_zone_cells < 0:
            raise ConfigError("noise_sigma, blur_sigma_px and quiet_zone_cells must be >= 0")
        self.marker_map = marker_map
        self.camera = camera
        self.noise_sigma = float(noise_sigma)
        self.blur_sigma_px = float(blur_sigma_px) if blur else 0.0
        self.seed = int(seed)
        self.floor, self.black, self.white = float(floor), float(black), float(white)
        self.quiet_zone_cells = float(quiet_zone_cells)
        self._dictionary = aruco_dictionary(marker_map.dictionary)
        self._cells = int(self._dictionary.markerSize) + 2   # data bits plus the black border
        self._frame = 0
        self._ids = marker_map.ids
        # quiet-zone squares in G (n, 4, 3), same corner order as Marker.corners_G
        scale = (self._cells + 2.0 * self.quiet_zone_cells) / self._cells
        quads = []
        for mid in self._ids:
            m = marker_map.markers[int(mid)]
            quads.append(m.r_G_iG + (m.corners_G() - m.r_G_iG) * scale)
        self._quads_G = np.array(quads).reshape(-1, 4, 3)
        self._normals_G = np.array([marker_map.markers[int(i)].R_GM[:, 2] for i in self._ids]
                                   ).reshape(-1, 3)
        self._centres_G = marker_map.positions()
        self._pyramids: dict[int, list[np.ndarray]] = {}
        self._setup_canvas()

    # ---- set-up -----------------------------------------------------------------------------
    def _setup_canvas(self) -> None:
        """Ideal pinhole canvas, and for a distorted camera the remap from it to the image."""
        cam = self.camera
        self._maps = None
        if not cam.is_distorted:
            self._K_ideal = cam.K.copy()
            self._canvas_size = (cam.width, cam.height)
            return
        # undistorted normalised position of every distorted pixel centre
        u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
        x, y = _undistort_normalized(cam, u.ravel(), v.ravel())
        fx, fy = cam.fx, cam.fy
        # canvas covers the undistorted field of view, capped at 3x the image size
        xs, ys = fx * x, fy * y
        x_lo, x_hi = np.clip([np.nanmin(xs), np.nanmax(xs)], -1.5 * cam.width, 1.5 * cam.width)
        y_lo, y_hi = np.clip([np.nanmin(ys), np.nanmax(ys)], -1.5 * cam.height, 1.5 * cam.height)
        cx, cy = -x_lo + 2.0, -y_lo + 2.0
        self._K_ideal = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self._canvas_size = (int(math.ceil(x_hi + cx + 3.0)), int(math.ceil(y_hi + cy + 3.0)))
        map_x = (xs + cx).reshape(cam.height, cam.width).astype(np.float32)
        map_y = (ys + cy).reshape(cam.height, cam.width).astype(np.float32)
        bad = ~np.isfinite(map_x) | ~np.isfinite(map_y)
        map_x[bad] = -10.0
        map_y[bad] = -10.0
        self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)

    def _pyramid(self, marker_id: int) -> list[tuple[np.ndarray, int, int]]:
        """Texture levels of one marker, finest first: (texture float32 padded by one floor
        texel, texels per code cell k, white margin q in texels). Each level is drawn crisp at
        k texels per cell (no resampling), so every cell boundary is a texel boundary."""
        pyr = self._pyramids.get(marker_id)
        if pyr is not None:
            return pyr
        pyr = []
        k = int(self._MAX_PPC)
        while k >= 1:
            q = int(math.ceil(self.quiet_zone_cells * k - 1e-9))
            code = cv2.aruco.generateImageMarker(self._dictionary, int(marker_id), self._cells * k,
                                                 borderBits=1)
            tex = np.where(code > 127, self.white, self.black).astype(np.float32)
            tex = cv2.copyMakeBorder(tex, q, q, q, q, cv2.BORDER_CONSTANT, value=self.white)
            pyr.append((cv2.copyMakeBorder(tex, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=self.floor),
                        k, q))
            k = min(k - 1, int(round(k / self._LEVEL_RATIO)))
        self._pyramids[marker_id] = pyr
        return pyr

    # ---- rendering --------------------------------------------------------------------------
    def render(self, D_CG: np.ndarray, r_G_CG: np.ndarray, *, motion: Motion | None = None,
               frame: int | None = None) -> np.ndarray:
        """The 8-bit mono image (height, width) seen from camera attitude ``D_CG`` (maps G to C)
        and position ``r_G_CG`` [m]. ``motion``: blur over the exposure (centred on the pose).
        ``frame``: noise frame index (default: a counter incremented per call)."""
        D_CG = np.asarray(D_CG, float).reshape(3, 3)
        r_G_CG = np.asarray(r_G_CG, float).reshape(3)
        if not (np.all(np.isfinite(D_CG)) and np.all(np.isfinite(r_G_CG))):
            raise ConfigError("render: camera pose must be finite")
        poses = self._exposure_poses(D_CG, r_G_CG, motion)
        acc = None
        for D, r in poses:
            img = self._render_ideal(D, r)
            acc = img if acc is None else acc + img
        img = acc if len(poses) == 1 else acc * np.float32(1.0 / len(poses))
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=self.floor)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        if frame is None:
            frame = self._frame
            self._frame += 1
        if self.noise_sigma > 0:
            noise = np.empty_like(img)
            cv2.setRNGSeed((self.seed * 1_000_003 + int(frame)) & 0x7FFFFFFF)
            cv2.randn(noise, 0.0, self.noise_sigma)
            img += noise
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    def _exposure_poses(self, D_CG: np.ndarray, r_G_CG: np.ndarray, motion: Motion | None
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
        if motion is None or motion.exposure_s <= 0:
            return [(D_CG, r_G_CG)]
        w = np.asarray(motion.omega_C, float).reshape(3)
        v = np.asarray(motion.v_C, float).reshape(3)
        T = float(motion.exposure_s)
        # pixel motion over the exposure: rotation moves pixels by ~f*|w_xy|*T, translation by
        # ~f*|v|*T/height; one sub-render per 0.5 px of motion, at most 16
        height = max(abs(float((self._centres_G.mean(0) - r_G_CG) @ D_CG[2])), 0.1) \
            if len(self._centres_G) else 1.0
        f = max(self.camera.fx, self.camera.fy)
        px = f * T * (np.linalg.norm(w[:2]) + 0.5 * abs(w[2]) + np.linalg.norm(v) / height)
        n = int(min(16, max(1, math.ceil(px / 0.5))))
        if n == 1:
            return [(D_CG, r_G_CG)]
        out = []
        for k in range(n):
            dt = T * ((k + 0.5) / n - 0.5)
            D = _rotation_exp(-w * dt) @ D_CG        # d/dt D_CG = -[w x] D_CG, seed (1)
            out.append((D, r_G_CG + D_CG.T @ (v * dt)))
        return out

    def _render_ideal(self, D_CG: np.ndarray, r_G_CG: np.ndarray) -> np.ndarray:
        """Float32 pinhole canvas with every marker in view warped in."""
        W, H = self._canvas_size
        canvas = np.full((H, W), self.floor, np.float32)
        if len(self._ids) == 0:
            return canvas
        p_C = (self._quads_G - r_G_CG) @ D_CG.T                         # (n, 4, 3)
        z = p_C[..., 2]
        # facing the camera: normal . (camera - centre) > 0
        facing = ((r_G_CG - self._centres_G) * self._normals_G).sum(1) > 0
        ok = np.all(z > self._NEAR, axis=1) & facing
        if not np.any(ok):
            return canvas
        K = self._K_ideal
        idx = np.nonzero(ok)[0]
        pc = p_C[idx]
        uv = np.stack((K[0, 0] * pc[..., 0] / pc[..., 2] + K[0, 2],
                       K[1, 1] * pc[..., 1] / pc[..., 2] + K[1, 2]), axis=-1)   # (m, 4, 2)
        lo = np.floor(uv.min(1)) - 1
        hi = np.ceil(uv.max(1)) + 2
        vis = (hi[:, 0] > 0) & (hi[:, 1] > 0) & (lo[:, 0] < W) & (lo[:, 1] < H)
        for j in np.nonzero(vis)[0]:
            self._warp_marker(canvas, int(self._ids[idx[j]]), uv[j], lo[j], hi[j])
        return canvas

    def _warp_marker(self, canvas: np.ndarray, marker_id: int, uv: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray) -> None:
        H, W = canvas.shape
        x0, y0 = int(max(lo[0], 0)), int(max(lo[1], 0))
        x1, y1 = int(min(hi[0], W)), int(min(hi[1], H))
        if x1 <= x0 or y1 <= y0:
            return
        edge = max(float(np.linalg.norm(uv[(k + 1) % 4] - uv[k])) for k in range(4))
        pyr = self._pyramid(marker_id)
        # the coarsest level whose texels are still no larger than one pixel
        span = self._cells + 2.0 * self.quiet_zone_cells       # cells across the quiet-zone square
        level, k, q = pyr[0]
        for cand in pyr:
            if span * cand[1] >= edge:
                level, k, q = cand
            else:
                break
        # texel centres are integers, the padded level's first texture texel is at 1; the black
        # square starts at the texel boundary 1 + q - 0.5 and the quiet-zone square (whose
        # projected corners are uv) qz * k texels further out
        a = q + 0.5 - self.quiet_zone_cells * k
        b = a + span * k
        src = np.array([[a, a], [b, a], [b, b], [a, b]], np.float32)
        dst = (uv - np.array([x0, y0])).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        roi = canvas[y0:y1, x0:x1].copy()
        cv2.warpPerspective(level, Hm, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_TRANSPARENT)
        canvas[y0:y1, x0:x1] = roi


def _undistort_normalized(cam: CameraModel, u: np.ndarray, v: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates of distorted pixels (u, v), refined by Newton steps on
    the numpy forward model so that re-distorting them reproduces (u, v) to < 1e-3 px."""
    pts = np.column_stack((u, v)).reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    if cam.distortion_model == "equidistant":
        und = cv2.fisheye.undistortPoints(pts, cam.K, cam.D, criteria=crit)
    else:
        und = cv2.undistortPoints(pts, cam.K, cam.D, criteria=crit)
    x, y = und[:, 0, 0].copy(), und[:, 0, 1].copy()
    # target in normalised distorted coordinates
    yd_t = (v - cam.cy) / cam.fy
    xd_t = (u - cam.cx - cam.K[0, 1] * yd_t) / cam.fx
    h = 1e-7
    for _ in range(5):
        xd, yd = cam.distort_normalized(x, y)
        ex, ey = xd - xd_t, yd - yd_t
        a, c = cam.distort_normalized(x + h, y)
        b, d = cam.distort_normalized(x, y + h)
        j11, j21 = (a - xd) / h, (c - yd) / h
        j12, j22 = (b - xd) / h, (d - yd) / h
        det = j11 * j22 - j12 * j21
        with np.errstate(divide="ignore", invalid="ignore"):
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
    xd, yd = cam.distort_normalized(x, y)
    err = np.hypot((xd - xd_t) * cam.fx, (yd - yd_t) * cam.fy)
    bad = ~(err < 1e-3)
    x[bad] = np.nan
    y[bad] = np.nan
    return x, y


def random_downward_poses(n: int, seed: int = 0, height: tuple[float, float] = (0.5, 4.0),
                          xy_half_range: float = 2.0, tilt_sigma_rad: float = 0.25
                          ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` random camera poses ``(D_CG, r_G_CG)`` looking roughly down (D_CB = diag(1,-1,-1)
    composed with a random rotation of about ``tilt_sigma_rad`` per axis), for tests and bench."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        h = rng.uniform(*height)
        D_CG = _rotation_exp(rng.normal(0.0, tilt_sigma_rad, 3)) @ D_CB_DOWN
        r = np.array([rng.uniform(-xy_half_range, xy_half_range),
                      rng.uniform(-xy_half_range, xy_half_range), h])
        out.append((D_CG, r))
    return out


def markers_fully_in_view(marker_map: MarkerMap, camera: CameraModel, D_CG: np.ndarray,
                          r_G_CG: np.ndarray, min_edge_px: float = 20.0, margin_px: float = 3.0
                          ) -> dict[int, np.ndarray]:
    """Ground truth of the markers a detector must find: id -> true corners (4, 2) [px] for the
    markers whose four corners are at least ``margin_px`` inside the image and whose shortest
    edge is at least ``min_edge_px``."""
    ids, uv, r_C = true_corners_px(marker_map, camera, D_CG, r_G_CG)
    edge = np.linalg.norm(uv - np.roll(uv, 1, axis=1), axis=2).min(axis=1)
    inside = camera.in_image(uv.reshape(-1, 2), margin=margin_px).reshape(-1, 4).all(axis=1)
    full = np.all(np.isfinite(uv), axis=(1, 2)) & inside & (edge >= min_edge_px) & (r_C[:, 2] > 0)
    return {int(i): uv[j] for j, i in enumerate(ids) if full[j]}


def radial_corner_errors(corners: np.ndarray, true_corners: np.ndarray) -> np.ndarray:
    """Signed radial corner errors (n*4,) [px] of detected corners (n, 4, 2) against the true
    ones (n, 4, 2): the error projected on the unit vector from the true marker centre to the
    true corner, positive when the detected marker is larger. Its mean is a scale error of the
    markers (range bias), which the plain mean of the corner errors cancels out."""
    c = np.asarray(true_corners, float).reshape(-1, 4, 2)
    u = c - c.mean(axis=1, keepdims=True)
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    return ((np.asarray(corners, float).reshape(-1, 4, 2) - c) * u).sum(axis=2).ravel()
