"""A complete signal-level scenario: trajectory, IMU stream and marker frames, in stamp order.

``simulate(ScenarioConfig(...))`` returns a :class:`SignalRun` whose :meth:`events` yields
``ImuSample`` and ``MarkerFrame`` objects in time order: exactly what the estimator receives from
live topics or a bag. :func:`run_filter` feeds them to a :class:`FusionEstimator` and records
the estimates against the truth (the Monte-Carlo tests and the accuracy benchmark use it).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Iterator

import numpy as np

from ..core.config import EstimatorConfig
from ..core.fusion import FusionEstimator
from ..core.measurements import ImuSample, MarkerFrame
from ..core.state import ATT, N_STATE
from ..vision.camera import CameraModel
from ..vision.markers import MarkerMap
from ..core.rotations import matrix_from_quat, wrap_angle
from .fiducials import CornerSimulator, MarkerNoiseModel, MarkerSimulator
from .profiles import get_profile, perturbed_map
from .imu import ImuNoiseModel, ImuStream, simulate_imu
from .trajectory import Trajectory, make_trajectory

if TYPE_CHECKING:
    from ..vision.measurement import MeasurementConfig


@dataclass(frozen=True)
class ScenarioConfig:
    """What to simulate. Mountings come from ``estimator`` so that sim and filter agree."""

    trajectory: str = "figure8"
    duration: float = 60.0
    imu_rate: float = 200.0
    camera_rate: float = 30.0
    seed: int = 0
    imu_noise: ImuNoiseModel = field(default_factory=ImuNoiseModel)
    marker_noise: MarkerNoiseModel = field(default_factory=MarkerNoiseModel)
    marker_map: MarkerMap | None = None        # default: MarkerMap.grid()
    camera: CameraModel | None = None          # default: 640x480, 90 deg horizontal FOV
    estimator: EstimatorConfig | None = None   # default: EstimatorConfig.default()
    camera_outages: tuple[tuple[float, float], ...] = ()   # [start, end) with no markers
    #: sensor profile (:mod:`.profiles`): "ideal" uses ``imu_noise`` and ``marker_noise`` as given;
    #: "realistic" draws this seed's IMU errors, mounting, corner noise, distortion, dropped frames
    #: and map errors, and measures the markers from simulated corners
    profile: str = "ideal"
    #: the vision's measurement settings for simulated corners (default: the package's defaults)
    measurement: "MeasurementConfig | None" = None
    #: the corner noise of R: "auto" (estimated from the fit residuals, the default of the
    #: pipeline, vision/corner_noise.py) or "fixed" (the measurement's sigma_px)
    corner_noise: str = "auto"
    #: the camera's stamps are late by this [s] (an image taken at t is stamped t + delay): what
    #: the estimator's ``camera.time_offset`` (= -delay) must undo
    camera_delay: float = 0.0


@dataclass(frozen=True)
class SignalRun:
    """The simulated record: ``imu`` stream, marker ``frames`` and the trajectory (truth)."""

    config: ScenarioConfig
    trajectory: Trajectory
    imu: ImuStream
    frames: tuple[MarkerFrame, ...]
    #: the estimator configuration of this run (the scenario's, with the profile's IMU mounting)
    estimator: EstimatorConfig | None = None
    #: the camera the frames were measured with (the profile may add distortion)
    camera: CameraModel | None = None

    def events(self) -> Iterator[ImuSample | MarkerFrame]:
        """IMU samples and marker frames merged by stamp (a frame after an IMU sample of the
        same stamp)."""
        imu = ((s.t, 0, k, s) for k, s in enumerate(self.imu.samples()))
        cam = ((f.t, 1, k, f) for k, f in enumerate(self.frames))
        for _, _, _, item in heapq.merge(imu, cam):
            yield item

    def true_state(self, k: int) -> np.ndarray:
        return self.imu.true_state(k)


def default_setup(cfg: ScenarioConfig) -> tuple[MarkerMap, CameraModel, EstimatorConfig]:
    return (cfg.marker_map or MarkerMap.grid(), cfg.camera or CameraModel.from_fov(),
            cfg.estimator or EstimatorConfig.default())


def simulate(cfg: ScenarioConfig) -> SignalRun:
    """Generate the scenario; deterministic for ``cfg.seed``."""
    traj = make_trajectory(cfg.trajectory)
    marker_map, camera, est = default_setup(cfg)
    draw = get_profile(cfg.profile).draw(cfg.seed, camera)
    imu_noise = cfg.imu_noise if cfg.profile == "ideal" else draw.imu_noise
    if draw.imu_orientation_xyzw is not None:
        est = replace(est, D_BI=matrix_from_quat(draw.imu_orientation_xyzw))
    camera = draw.camera or camera
    imu = simulate_imu(traj, cfg.duration, cfg.imu_rate, imu_noise, seed=cfg.seed,
                       D_BI=est.D_BI)
    n = int(math.floor(cfg.duration * cfg.camera_rate)) + 1
    t_cam = [j / cfg.camera_rate for j in range(n)]
    t_cam = [t for t in t_cam if not any(a <= t < b for a, b in cfg.camera_outages)]
    if draw.corner_sigma_px is None:
        sim = MarkerSimulator(marker_map, camera, est.D_CB, est.r_B_CB, cfg.marker_noise,
                              seed=cfg.seed + 1_000_003)
    else:
        from ..vision.corner_noise import CornerNoiseConfig, CornerNoiseEstimator
        from ..vision.measurement import MarkerMeasurer, MeasurementConfig

        m = cfg.measurement or MeasurementConfig()
        noise = CornerNoiseEstimator(CornerNoiseConfig(mode=cfg.corner_noise, prior_px=m.sigma_px,
                                                       prior_edge_px=m.sigma_edge_px))
        sim = CornerSimulator(perturbed_map(marker_map, draw.map_error_sigma, cfg.seed),
                              MarkerMeasurer(marker_map, camera, m), camera, est.D_CB, est.r_B_CB,
                              draw.corner_sigma_px, seed=cfg.seed + 1_000_003,
                              drop_probability=draw.drop_probability, corner_noise=noise)
        t_cam = [t for t in t_cam if not sim.dropped()]
    frames = [sim.measure(s.t + cfg.camera_delay, s.r_G, s.alpha)
              for s in traj.sample_many(np.array(t_cam))]
    return SignalRun(cfg, traj, imu, tuple(frames), est, camera)


def state_error(x_hat: np.ndarray, x_true: np.ndarray) -> np.ndarray:
    """``x_hat - x_true`` (15,) with the Euler-angle differences wrapped to [-pi, pi)."""
    e = np.asarray(x_hat, float) - x_true
    e[ATT] = wrap_angle(e[ATT])
    return e


@dataclass
class FilterRecord:
    """Estimates at every IMU sample after initialisation, with the truth there."""

    t: np.ndarray
    x: np.ndarray          # (n, 15)
    P: np.ndarray          # (n, 15, 15)
    x_true: np.ndarray     # (n, 15)
    nis: list[tuple[float, float, int]]   # (t, summed NIS, dof) per applied frame
    estimator: FusionEstimator

    @property
    def error(self) -> np.ndarray:
        e = self.x - self.x_true
        e[:, ATT] = wrap_angle(e[:, ATT])
        return e

    def nees(self) -> np.ndarray:
        e = self.error
        return np.einsum("ni,ni->n", e, np.linalg.solve(self.P, e[:, :, None])[:, :, 0])


def run_filter(run: SignalRun, estimator: FusionEstimator | None = None,
               x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> FilterRecord:
    """Feed the run to ``estimator`` (default: a new one with the scenario's config).

    With ``x0``/``P0`` the filter starts at the first IMU sample from that state (Monte-Carlo
    runs draw ``x0`` from ``N(x_true, P0)``); otherwise it initialises itself from markers.
    """
    est_cfg = run.estimator or default_setup(run.config)[2]
    est = estimator or FusionEstimator(est_cfg)
    if x0 is not None:
        first = run.imu.sample(0)
        est.add_imu(first)
        est.start(first.t, x0, P0 if P0 is not None else est_cfg.initial_covariance())
    index = {float(t): k for k, t in enumerate(run.imu.t)}
    ts, xs, Ps, truth = [], [], [], []
    nis: list[tuple[float, float, int]] = []
    previous = est.on_frame_update

    def record(fu):
        if fu.n_accepted:
            nis.append((fu.t, fu.nis_accepted, fu.dof_accepted))
        if previous is not None:
            previous(fu)
    est.on_frame_update = record
    for item in run.events():
        if isinstance(item, ImuSample):
            if x0 is not None and item.t == run.imu.t[0]:
                continue
            out = est.add_imu(item)
            if out is not None:
                ts.append(out.t)
                xs.append(out.x)
                Ps.append(out.P)
                truth.append(run.true_state(index[item.t]))
        else:
            est.add_markers(item)
    if not ts:
        empty = np.zeros((0, N_STATE))
        return FilterRecord(np.zeros(0), empty, np.zeros((0, N_STATE, N_STATE)), empty, nis, est)
    return FilterRecord(np.array(ts), np.array(xs), np.array(Ps), np.array(truth), nis, est)


def with_rendered_frames(run: SignalRun, *, noise_sigma: float = 2.0, exposure_s: float = 0.002,
                         seed: int | None = None, measurement=None):
    """The same run with its marker frames replaced by the full camera chain: images rendered
    from the true pose (with motion blur over ``exposure_s``), detected and measured by
    :class:`~fiducial_ins_ros.vision.measurement.MarkerMeasurer` with ``measurement`` (default:
    the scenario's, else the package defaults). Returns (run, reports)."""
    from dataclasses import replace

    from ..core.rotations import euler_to_D
    from ..vision.measurement import MarkerMeasurer
    from .render import FloorRenderer, Motion, camera_pose_from_body

    marker_map, camera, est = default_setup(run.config)
    renderer = FloorRenderer(marker_map, camera, noise_sigma=noise_sigma,
                             seed=run.config.seed if seed is None else seed)
    measurer = MarkerMeasurer(marker_map, camera, measurement or run.config.measurement)
    frames, reports = [], []
    for f in run.frames:
        s = run.trajectory.sample(f.t)
        D_BG = euler_to_D(s.alpha)
        D_CG, r_G_CG = camera_pose_from_body(D_BG, s.r_G, est.D_CB, est.r_B_CB)
        # camera motion in C: omega_C = D_CB omega_B; v_C = D_CG v_G (+ lever arm omega x r)
        omega_C = est.D_CB @ s.omega_B
        v_C = D_CG @ s.v_G + est.D_CB @ np.cross(s.omega_B, est.r_B_CB)
        image = renderer.render(D_CG, r_G_CG, motion=Motion(omega_C, v_C, exposure_s)
                                if exposure_s > 0 else None)
        frame, report = measurer.process(f.t, image)
        frames.append(frame)
        reports.append(report)
    return replace(run, frames=tuple(frames)), reports
