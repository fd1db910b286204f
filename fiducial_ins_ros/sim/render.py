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

Camera realism (:class:`CameraRealism`, drawn per run into :class:`CameraSettings`): after the
optics blur, a fixed per-run light field (vignetting, a brightness gradient, a soft shadow) and
a per-frame auto-exposure gain and offset multiply and shift the image; the noise then has a
shot-noise part growing with the signal; an optional JPEG round trip follows, and
:meth:`FloorRenderer.is_dropped` says which frames a run loses. ``CameraRealism.ideal()``
skips all of that and renders exactly as before.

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
from ..vision.camera import DISTORTION_MODELS, CameraModel
from ..vision.detector import aruco_dictionary
from ..vision.markers import MarkerMap

__all__ = ["CameraRealism", "CameraSettings", "FloorRenderer", "Motion", "drop_frame",
           "camera_pose_from_body", "true_corners_px", "random_downward_poses",
           "moving_downward_poses", "realistic_frames",
           "markers_fully_in_view", "radial_corner_errors"]

D_CB_DOWN = np.diag([1.0, -1.0, -1.0])
"""Default mounting: camera x = body x, y = -body y, z = -body z (looking down), MODEL.md (9)."""


@dataclass(frozen=True)
class Motion:
    """Camera motion during the exposure: angular rate and velocity in camera coordinates."""

    omega_C: np.ndarray          # [rad/s], angular velocity of C w.r.t. G, in C
    v_C: np.ndarray              # [m/s], velocity of C's origin w.r.t. G, in C
    exposure_s: float = 0.002


Range = tuple[float, float]


def drop_frame(rng: np.random.Generator, probability: float) -> bool:
    """Whether a frame is lost (one Bernoulli draw of ``probability`` from ``rng``): the one rule
    for dropped frames, shared by the renderer (:meth:`FloorRenderer.is_dropped`) and the
    signal-level simulator. Draws from ``rng`` only when ``probability`` > 0, so an ideal camera
    leaves the generator's stream untouched."""
    return probability > 0.0 and bool(rng.random() < probability)


@dataclass(frozen=True)
class CameraSettings:
    """The concrete camera of one run, drawn by :meth:`CameraRealism.draw` (every range fixed
    to one value). Grey levels and noise in DN of the 8-bit image.

    noise_sigma: read noise [DN]; shot_noise: photon-noise variance per DN of signal
    [DN^2/DN] (sigma^2 = noise_sigma^2 + shot_noise * signal); blur_sigma_px: optics blur
    [px]; exposure_s: exposure [s] for :meth:`FloorRenderer.motion`; motion_step_px: image
    motion [px] per sub-render of the motion blur (at most 16 sub-renders); floor, black,
    white: grey
    levels [DN]; gain_drift, gain_period_frames, gain_phase: the auto-exposure's slow gain
    oscillation ``1 + gain_drift sin(2 pi k / period + phase)``; gain_jitter, offset_jitter:
    per-frame gain (fraction) and offset [DN] standard deviations; vignetting: brightness lost
    at the image corners (fraction, falls as r^2); gradient, gradient_angle: brightness lost
    across the image along a direction (fraction, uneven light); shadow_depth,
    shadow_angle, shadow_offset, shadow_soft_px: a soft-edged shadow over one side of a line
    through the image (fraction of light lost, line normal angle, line offset from the centre
    as a fraction of the half-diagonal, edge width [px]); distortion_model, D: lens
    distortion applied to an undistorted camera (None: none); jpeg_quality: JPEG round trip
    (None: none); drop_probability: per-frame probability of a lost frame.
    """

    noise_sigma: float = 2.0
    shot_noise: float = 0.0
    blur_sigma_px: float = 0.5
    exposure_s: float = 0.002
    motion_step_px: float = 0.5
    floor: float = 120.0
    black: float = 25.0
    white: float = 230.0
    gain_drift: float = 0.0
    gain_period_frames: float = 150.0
    gain_phase: float = 0.0
    gain_jitter: float = 0.0
    offset_jitter: float = 0.0
    vignetting: float = 0.0
    gradient: float = 0.0
    gradient_angle: float = 0.0
    shadow_depth: float = 0.0
    shadow_angle: float = 0.0
    shadow_offset: float = 0.0
    shadow_soft_px: float = 8.0
    distortion_model: str | None = None
    D: tuple[float, ...] = ()
    jpeg_quality: int | None = None
    drop_probability: float = 0.0

    def check(self) -> list[str]:
        """Reasons why these settings are unusable (empty when they are fine)."""
        out = []
        vals = [getattr(self, f) for f in ("noise_sigma", "shot_noise", "blur_sigma_px",
                                             "exposure_s", "floor", "black", "white",
                                             "motion_step_px",
                                             "gain_drift", "gain_period_frames", "gain_jitter",
                                             "offset_jitter", "vignetting", "gradient",
                                             "shadow_depth", "shadow_soft_px")]
        if not all(math.isfinite(v) and v >= 0 for v in vals):
            out.append("noise, blur, exposure, grey levels and lighting must be finite and >= 0")
        if not self.motion_step_px > 0:
            out.append("motion_step_px must be > 0")
        if not all(0.0 <= v < 1.0 for v in (self.gain_drift, self.vignetting, self.gradient,
                                             self.shadow_depth)):
            out.append("gain_drift, vignetting, gradient and shadow_depth must be in [0, 1)")
        if not 0.0 <= self.drop_probability <= 1.0:
            out.append(f"drop_probability must be in [0, 1], got {self.drop_probability}")
        if self.jpeg_quality is not None and not 1 <= int(self.jpeg_quality) <= 100:
            out.append(f"jpeg_quality must be in 1..100 or None, got {self.jpeg_quality}")
        if self.distortion_model is not None and self.distortion_model not in DISTORTION_MODELS:
            out.append(f"distortion_model must be None or one of {DISTORTION_MODELS}")
        return out

    @property
    def lit(self) -> bool:
        """Whether any brightness change (drift, jitter, vignetting, gradient, shadow) is on."""
        return any(v > 0 for v in (self.gain_drift, self.gain_jitter, self.offset_jitter,
                                   self.vignetting, self.gradient, self.shadow_depth))

    def camera(self, camera: CameraModel) -> CameraModel:
        """The camera the images are taken with: ``camera`` with this run's lens distortion
        (``camera`` itself when there is none). Detection and measurement must use it. An
        equidistant lens keeps the camera's horizontal field of view: fx and fy are scaled by
        tan(h) / h, h the pinhole half-angle to the image's side edge (a 90 deg pinhole's
        f = 320 px becomes 407 px), as a fisheye lens of that field of view has; without it
        the f-theta mapping would widen the view to 144 deg across the diagonal and the
        ideal-pinhole canvas to 3x the image."""
        if self.distortion_model is None:
            return camera
        if camera.is_distorted:
            raise ConfigError("the camera already has lens distortion: use a camera realism "
                              "without distortion (distortion_models=()) for it")
        K = camera.K.copy()
        if self.distortion_model == "equidistant":
            half = math.atan(0.5 * camera.width / camera.fx)
            K[:2, :2] *= math.tan(half) / half
        return CameraModel(K, camera.width, camera.height, np.array(self.D, float),
                           self.distortion_model)

    def illumination(self, width: int, height: int) -> np.ndarray | None:
        """Per-pixel light factor (height, width) float32 of vignetting, gradient and shadow
        (fixed in the image over a run: the camera's lens, and the light and the vehicle's own
        shadow moving with the camera), or None when all three are off."""
        if self.vignetting <= 0 and self.gradient <= 0 and self.shadow_depth <= 0:
            return None
        u = np.arange(width, dtype=np.float32) - 0.5 * (width - 1)
        v = np.arange(height, dtype=np.float32)[:, None] - 0.5 * (height - 1)
        half_diag = 0.5 * math.hypot(width, height)
        light = np.ones((height, width), np.float32)
        if self.vignetting > 0:
            light *= 1.0 - self.vignetting * (u * u + v * v) / half_diag ** 2
        if self.gradient > 0:
            # linear from full light on one side to (1 - gradient) on the other
            s = (math.cos(self.gradient_angle) * u + math.sin(self.gradient_angle) * v)
            light *= 1.0 - self.gradient * (0.5 + s / (2.0 * half_diag))
        if self.shadow_depth > 0:
            d = (math.cos(self.shadow_angle) * u + math.sin(self.shadow_angle) * v
                 - self.shadow_offset * half_diag) / max(self.shadow_soft_px, 1e-3)
            light *= 1.0 - self.shadow_depth / (1.0 + np.exp(-np.clip(d, -30, 30)))
        return light.astype(np.float32)


@dataclass(frozen=True)
class CameraRealism:
    """How realistic the rendered camera is: each quantity a range ``(lo, hi)`` drawn once per
    run by :meth:`draw` (equal bounds: a fixed value). ``ideal()`` is the renderer as it was
    (2 DN noise, 0.5 px blur, fixed grey levels, nothing else); ``realistic()`` documents where
    each of its numbers comes from. Fields as in :class:`CameraSettings`; distortion_models:
    the lens models drawn from (empty: none), with plumb_bob coefficient ranges
    ``plumb_bob_D`` (k1, k2, p1, p2, k3) and equidistant ``equidistant_D`` (k1..k4);
    jpeg_quality: None or a range of qualities.
    """

    noise_sigma: Range = (2.0, 2.0)
    shot_noise: Range = (0.0, 0.0)
    blur_sigma_px: Range = (0.5, 0.5)
    exposure_s: Range = (0.002, 0.002)
    motion_step_px: float = 0.5
    floor: Range = (120.0, 120.0)
    black: Range = (25.0, 25.0)
    white: Range = (230.0, 230.0)
    gain_drift: Range = (0.0, 0.0)
    gain_period_frames: Range = (150.0, 150.0)
    gain_jitter: Range = (0.0, 0.0)
    offset_jitter: Range = (0.0, 0.0)
    vignetting: Range = (0.0, 0.0)
    gradient: Range = (0.0, 0.0)
    shadow_probability: float = 0.0
    shadow_depth: Range = (0.0, 0.0)
    shadow_soft_px: Range = (8.0, 8.0)
    distortion_models: tuple[str, ...] = ()
    plumb_bob_D: tuple[Range, ...] = ((0.0, 0.0),) * 5
    equidistant_D: tuple[Range, ...] = ((0.0, 0.0),) * 4
    jpeg_quality: Range | None = None
    drop_probability: float = 0.0

    @staticmethod
    def ideal(noise_sigma: float = 2.0, blur_sigma_px: float = 0.5, floor: float = 120.0,
              black: float = 25.0, white: float = 230.0) -> "CameraRealism":
        """Today's renderer, bit for bit: fixed noise, blur and grey levels, nothing else."""
        return CameraRealism(noise_sigma=(noise_sigma,) * 2, blur_sigma_px=(blur_sigma_px,) * 2,
                             floor=(floor,) * 2, black=(black,) * 2, white=(white,) * 2)

    @staticmethod
    def realistic() -> "CameraRealism":
        """A real 8-bit mono board camera over a lit floor. Each number, and where it comes
        from: *measured* on real images here (../shared/real: apriltag_swarmathon, three
        799x533 sunlit JPEG photographs; fiducials_aruco, a 1280x960 raspicam JPEG; the
        tagslam and raspicam calibrations), or *assumed* (typical values, not measured here).

        - noise_sigma 2-4 DN read noise, shot_noise 0.01-0.03 DN^2/DN (2.5-4.5 DN in all at
          150 DN, before JPEG), *assumed* so that after the JPEG round trip the noise matches
          the *measured* one: Immerkaer's estimate is 2.3-2.8 DN on the photographs and
          1.2 DN on the raspicam JPEG; on the renders 0.7-3.3 DN (median 1.4);
        - blur_sigma_px 0.5-0.9 px: *measured* tag edge spread (second moment of the gradient,
          pixel integration included) 0.73-0.77 px on the photographs, 0.78 px on the
          raspicam; the renders 0.71-1.16 px (median 0.79, motion blur included);
        - exposure_s 5-20 ms, *assumed*: indoor auto-exposure at 30 Hz; the blur over it comes
          from the :class:`Motion` given to :meth:`FloorRenderer.render`, one sub-render per
          1 px of image motion (motion_step_px; the 0.5-0.9 px optics blur smooths the steps,
          and it halves the render time of the ideal camera's 0.5 px);
        - black 15-45 DN, white 130-220 DN, floor 70-140 DN: *measured* on the photographs:
          tag black border median 24-30 DN (5-75), white quiet zone median 144-188 DN
          (101-234);
        - gradient 0-40 %, and in 60 % of the runs a soft shadow losing 30-60 % of the light:
          *measured* brightness of 200x180 px blocks spans 63-152 DN on the photographs
          (sunlight, the robots' shadows) and 42-180 DN on the raspicam image;
        - vignetting 10-35 % at the corners, gain_drift 3-10 % over 90-300 frames,
          gain_jitter 1 %, offset_jitter 1 DN: *assumed* (wide-angle board lenses,
          auto-exposure hunting);
        - lens distortion, plumb_bob or equidistant: plumb_bob k1 -0.20..0.05, k2 0..0.08,
          p1, p2 +-1.5e-3, *from the calibrations* in ../shared/real (raspicam: k1 0.157,
          k2 -0.286, p2 1.6e-3 at 64 deg; tagslam: k1 -0.233, k2 0.218, k3 -0.091 at 46 deg)
          scaled to keep the radial term of this wider 90 deg camera below about 25 % at the
          image edge; equidistant k1 -0.05..0.05, k2 -0.02..0.02, *assumed* (small: the
          f-theta mapping does the main work);
        - jpeg_quality 85-95, *assumed* (compressed image topics; the real images are JPEGs);
        - drop_probability 1 %, *assumed* (USB cameras on a loaded computer).

        Corner error after detection on these frames (test/sim/test_render.py, moving camera,
        20-40 px tags): median 0.09 px, rms 0.14 px against the true corners (AprilTag 3 on
        the same frames: 0.22 px). That is below the 0.3-1 px real systems see: the image
        effects at the measured levels do not make it; the rest lies outside this image model
        (tag print and flatness, calibration residuals, rolling shutter). What the profile
        reproduces is the detector's trouble with small, blurred tags in uneven light.
        """
        return CameraRealism(
            noise_sigma=(2.0, 4.0), shot_noise=(0.01, 0.03), blur_sigma_px=(0.5, 0.9),
            exposure_s=(0.005, 0.020), motion_step_px=1.0, floor=(70.0, 140.0),
            black=(15.0, 45.0),
            white=(130.0, 220.0), gain_drift=(0.03, 0.10), gain_period_frames=(90.0, 300.0),
            gain_jitter=(0.01, 0.01), offset_jitter=(1.0, 1.0), vignetting=(0.10, 0.35),
            gradient=(0.0, 0.40), shadow_probability=0.6, shadow_depth=(0.3, 0.6),
            shadow_soft_px=(3.0, 20.0), distortion_models=("plumb_bob", "equidistant"),
            plumb_bob_D=((-0.20, 0.05), (0.0, 0.08), (-1.5e-3, 1.5e-3), (-1.5e-3, 1.5e-3),
                         (0.0, 0.0)),
            equidistant_D=((-0.05, 0.05), (-0.02, 0.02), (0.0, 0.0), (0.0, 0.0)),
            jpeg_quality=(85.0, 95.0), drop_probability=0.01)

    def draw(self, rng: np.random.Generator) -> CameraSettings:
        """This run's concrete camera: each range drawn uniformly from ``rng`` (a fixed value
        draws nothing: an ideal realism leaves ``rng`` untouched)."""
        def u(r: Range) -> float:
            lo, hi = float(r[0]), float(r[1])
            if hi < lo:
                raise ConfigError(f"camera realism range {r}: upper bound below lower")
            return lo if hi == lo else float(rng.uniform(lo, hi))

        def angle(active: bool) -> float:
            return float(rng.uniform(0.0, 2.0 * math.pi)) if active else 0.0

        gradient = u(self.gradient)
        shadow = (self.shadow_probability > 0 and bool(rng.random() < self.shadow_probability))
        model, D = None, ()
        if self.distortion_models:
            k = int(rng.integers(len(self.distortion_models))) if len(self.distortion_models) > 1 \
                else 0
            model = self.distortion_models[k]
            D = tuple(u(r) for r in (self.equidistant_D if model == "equidistant"
                                     else self.plumb_bob_D))
        drift = u(self.gain_drift)
        s = CameraSettings(
            noise_sigma=u(self.noise_sigma), shot_noise=u(self.shot_noise),
            blur_sigma_px=u(self.blur_sigma_px), exposure_s=u(self.exposure_s),
            motion_step_px=float(self.motion_step_px),
            floor=u(self.floor), black=u(self.black), white=u(self.white), gain_drift=drift,
            gain_period_frames=u(self.gain_period_frames), gain_phase=angle(drift > 0),
            gain_jitter=u(self.gain_jitter), offset_jitter=u(self.offset_jitter),
            vignetting=u(self.vignetting), gradient=gradient, gradient_angle=angle(gradient > 0),
            shadow_depth=u(self.shadow_depth) if shadow else 0.0,
            shadow_angle=angle(shadow), shadow_offset=float(rng.uniform(-0.6, 0.6)) if shadow
            else 0.0, shadow_soft_px=u(self.shadow_soft_px) if shadow else 8.0,
            distortion_model=model, D=D,
            jpeg_quality=None if self.jpeg_quality is None else int(round(u(self.jpeg_quality))),
            drop_probability=float(self.drop_probability))
        problems = s.check()
        if problems:
            raise ConfigError("camera realism: " + "; ".join(problems))
        return s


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
    quiet_zone_cells: white border width in cells of the code; realism: a
    :class:`CameraRealism` (drawn once from ``seed``) or drawn :class:`CameraSettings`, instead
    of noise_sigma / blur / floor / black / white (None: ``CameraRealism.ideal`` of those).
    With lens distortion drawn, :attr:`camera` is the distorted camera.
    """

    _LEVEL_RATIO = 1.25
    _MAX_PPC = 24.0              # texels per code cell at the finest pyramid level
    _NEAR = 0.02                 # [m] markers with a corner closer than this in z are culled

    def __init__(self, marker_map: MarkerMap, camera: CameraModel, *, noise_sigma: float = 2.0,
                 blur: bool = True, blur_sigma_px: float = 0.5, seed: int = 0,
                 floor: float = 120.0, black: float = 25.0, white: float = 230.0,
                 quiet_zone_cells: float = 1.0,
                 realism: CameraRealism | CameraSettings | None = None) -> None:
        if noise_sigma < 0 or blur_sigma_px < 0 or quiet_zone_cells < 0:
            raise ConfigError("noise_sigma, blur_sigma_px and quiet_zone_cells must be >= 0")
        self.seed = int(seed)
        legacy = (noise_sigma, blur, blur_sigma_px, floor, black, white)
        if realism is None:
            realism = CameraRealism.ideal(noise_sigma, blur_sigma_px if blur else 0.0, floor,
                                          black, white)
        elif legacy != (2.0, True, 0.5, 120.0, 25.0, 230.0):
            raise ConfigError("FloorRenderer: give either realism= or noise_sigma/blur/floor/"
                              "black/white, not both")
        if isinstance(realism, CameraRealism):
            # the run's draw comes from its own stream of the seed, apart from the noise's
            realism = realism.draw(np.random.default_rng([self.seed, 0x5EA1]))
        problems = realism.check()
        if problems:
            raise ConfigError("camera settings: " + "; ".join(problems))
        self.settings: CameraSettings = realism
        """This run's concrete camera (noise, blur, light, lens, JPEG, drops)."""
        self.marker_map = marker_map
        self.camera = realism.camera(camera)
        """The camera the images are taken with (with the drawn lens distortion): publish it
        as camera_info, detect and measure with it."""
        self.noise_sigma = realism.noise_sigma
        self.blur_sigma_px = realism.blur_sigma_px
        self.floor, self.black, self.white = realism.floor, realism.black, realism.white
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
        self._light = realism.illumination(self.camera.width, self.camera.height)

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
        st = self.settings
        if self._light is not None:
            img *= self._light
        if st.lit:
            gain, offset = self._exposure_gain(int(frame))
            img *= np.float32(gain)
            img += np.float32(offset)
        if self.noise_sigma > 0 or st.shot_noise > 0:
            noise = np.empty_like(img)
            cv2.setRNGSeed((self.seed * 1_000_003 + int(frame)) & 0x7FFFFFFF)
            if st.shot_noise > 0:
                # sigma^2 = read^2 + shot * signal (photon noise grows with the light)
                cv2.randn(noise, 0.0, 1.0)
                noise *= np.sqrt(np.float32(self.noise_sigma ** 2)
                                 + np.float32(st.shot_noise) * np.maximum(img, 0.0))
            else:
                cv2.randn(noise, 0.0, self.noise_sigma)
            img += noise
        out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        if st.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(st.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return out

    def _exposure_gain(self, frame: int) -> tuple[float, float]:
        """Gain and offset [DN] of frame ``frame``: the auto-exposure's slow oscillation plus a
        per-frame jitter drawn from (seed, frame) alone, so any frame renders the same."""
        st = self.settings
        gain = 1.0 + st.gain_drift * math.sin(2.0 * math.pi * frame / st.gain_period_frames
                                              + st.gain_phase)
        if st.gain_jitter > 0 or st.offset_jitter > 0:
            g, o = np.random.default_rng([self.seed, frame, 0x6A1]).standard_normal(2)
            gain *= 1.0 + st.gain_jitter * float(g)
            return gain, st.offset_jitter * float(o)
        return gain, 0.0

    def is_dropped(self, frame: int) -> bool:
        """Whether frame ``frame`` is lost (:func:`drop_frame` with a generator of (seed,
        frame), so the answer does not depend on which frames were asked about before)."""
        p = self.settings.drop_probability
        return drop_frame(np.random.default_rng([self.seed, int(frame), 0xD70]), p) if p > 0 \
            else False

    def motion(self, omega_C: np.ndarray, v_C: np.ndarray) -> Motion:
        """Camera motion over this run's exposure (``settings.exposure_s``)."""
        return Motion(np.asarray(omega_C, float), np.asarray(v_C, float),
                      self.settings.exposure_s)

    def _exposure_poses(self, D_CG: np.ndarray, r_G_CG: np.ndarray, motion: Motion | None
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
        if motion is None or motion.exposure_s <= 0:
            return [(D_CG, r_G_CG)]
        w = np.asarray(motion.omega_C, float).reshape(3)
        v = np.asarray(motion.v_C, float).reshape(3)
        T = float(motion.exposure_s)
        # pixel motion over the exposure: rotation moves pixels by ~f*|w_xy|*T, translation by
        # ~f*|v|*T/height; one sub-render per motion_step_px (ideal 0.5 px) of motion, at
        # most 16
        height = max(abs(float((self._centres_G.mean(0) - r_G_CG) @ D_CG[2])), 0.1) \
            if len(self._centres_G) else 1.0
        f = max(self.camera.fx, self.camera.fy)
        px = f * T * (np.linalg.norm(w[:2]) + 0.5 * abs(w[2]) + np.linalg.norm(v) / height)
        n = int(min(16, max(1, math.ceil(px / self.settings.motion_step_px))))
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
        # longest edge of each quad (the texture level's choice), for all quads at once
        edges = np.sqrt(((np.roll(uv, -1, axis=1) - uv) ** 2).sum(axis=2)).max(axis=1)
        for j in np.nonzero(vis)[0]:
            self._warp_marker(canvas, int(self._ids[idx[j]]), uv[j], lo[j], hi[j],
                              float(edges[j]))
        return canvas

    def _warp_marker(self, canvas: np.ndarray, marker_id: int, uv: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray, edge: float) -> None:
        H, W = canvas.shape
        x0, y0 = int(max(lo[0], 0)), int(max(lo[1], 0))
        x1, y1 = int(min(hi[0], W)), int(min(hi[1], H))
        if x1 <= x0 or y1 <= y0:
            return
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
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(5):
            xd, yd = cam.distort_normalized(x, y)
            ex, ey = xd - xd_t, yd - yd_t
            a, c = cam.distort_normalized(x + h, y)
            b, d = cam.distort_normalized(x, y + h)
            j11, j21 = (a - xd) / h, (c - yd) / h
            j12, j22 = (b - xd) / h, (d - yd) / h
            det = j11 * j22 - j12 * j21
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


def moving_downward_poses(n: int, rate_hz: float = 30.0, height: float = 1.35,
                          speed: float = 1.0, yaw_rate: float = 0.3, start_x: float = -1.0
                          ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` camera poses ``(D_CG, r_G_CG)`` at ``rate_hz`` along a smooth downward-looking
    pass (for the tracking tests and bench): x from ``start_x`` at ``speed`` [m/s], a slow
    0.3 m sway in y, ``height`` [m], yaw at ``yaw_rate`` [rad/s] and a few degrees of
    oscillating tilt."""
    out = []
    for j in range(n):
        t = j / rate_hz
        r = np.array([start_x + speed * t, 0.3 * math.sin(2.0 * t), height])
        phi = np.array([0.05 * math.sin(3.0 * t), 0.05 * math.cos(2.0 * t), yaw_rate * t])
        out.append((_rotation_exp(phi) @ D_CB_DOWN, r))
    return out


def realistic_frames(marker_map: MarkerMap, camera: CameraModel, n_runs: int = 6,
                     per_run: int = 5, height: tuple[float, float] = (1.6, 3.2),
                     omega_sigma: float = 0.3, v_sigma: float = 0.5,
                     edge_px: tuple[float, float] | None = None
                     ) -> list[tuple["FloorRenderer", np.ndarray, np.ndarray, np.ndarray]]:
    """Frames of ``CameraRealism.realistic()`` for tests and benchmarks: ``n_runs`` runs
    (seeds 0..n_runs-1, each its own draw of the camera), ``per_run`` random downward poses
    each at ``height`` [m] (1.6-3.2 m: 20-40 px edges for 0.2 m tags with the 90 deg camera),
    moving with rates of ``omega_sigma`` [rad/s] and ``v_sigma`` [m/s] per axis over the
    drawn exposure. ``edge_px``: instead of ``height``, the range of marker edges [px] in the
    image centre (the heights where the map's default-size marker has those edges at
    ``camera.fx``): (10, 16) gives the far, small tags of the real photographs that
    ArucoDetector's contours fail to decode (../shared/real/apriltag_swarmathon: 10-13 px,
    1.3-1.6 px code cells). Returns (renderer, image, D_CG, r_G_CG); ``renderer.camera`` is
    the camera to detect with."""
    if edge_px is not None:
        lo, hi = (float(v) for v in edge_px)
        if not 0.0 < lo <= hi:
            raise ConfigError(f"edge_px must be 0 < lo <= hi, got {edge_px}")
        f_size = camera.fx * marker_map.default_size
        height = (f_size / hi, f_size / lo)
    out = []
    for seed in range(n_runs):
        r = FloorRenderer(marker_map, camera, seed=seed, realism=CameraRealism.realistic())
        rng = np.random.default_rng(seed)
        for j, (D, p) in enumerate(random_downward_poses(per_run, seed=seed + 50, height=height,
                                                         xy_half_range=2.0,
                                                         tilt_sigma_rad=0.15)):
            mot = r.motion(rng.normal(0.0, omega_sigma, 3), rng.normal(0.0, v_sigma, 3))
            out.append((r, r.render(D, p, motion=mot, frame=j), D, p))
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
