"""The one object the estimator node, ``fiducial_ins run`` and the tests share: images and IMU
samples in, states out.

:class:`Pipeline` holds the vision front end (:class:`~.vision.measurement.MarkerMeasurer`: marker
detection and measurement (7)) and the fusion (:class:`~.core.fusion.FusionEstimator`: the EKF of
(8)-(9) with its history for late frames). The node and the offline run feed it the same plain
samples through the same calls, so that for the same input order their outputs are equal:

* :meth:`add_imu` for every IMU message -> an :class:`OdometryOutput` to publish (or None);
* :meth:`measure` for every image (no lock needed: the node runs it in its detection thread),
  then :meth:`add_frame` with the result (applied at the image's own stamp, by roll-back and IMU
  replay inside the fusion when IMU samples newer than it were already processed).

Times: message stamps are integer nanoseconds; the core works in float seconds from an epoch
(:class:`TimeBase`). Nothing here imports rclpy.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from .core.config import ESTIMATOR_PARAMS, EstimatorConfig
from .core.ekf import FrameUpdate
from .core.fusion import Event, FusionEstimator
from .core.measurements import ImuSample, MarkerFrame
from .core.rotations import quat_xyzw_to_euler
from .core.state import ATT, BIAS_GYR, POS
from .errors import InputRejected
from .vision.camera import CameraModel
from .vision.corner_noise import CornerNoiseConfig, CornerNoiseEstimator
from .vision.markers import MarkerMap
from .vision.measurement import FrameReport, MarkerMeasurer, MeasurementConfig
from .vision.tracking import TrackingConfig

__all__ = ["TimeBase", "PipelineConfig", "OdometryOutput", "Pipeline", "OK", "WARN", "ERROR"]

OK, WARN, ERROR = 0, 1, 2
#: /diagnostics stays WARN this long after the filter recovered from divergence [s]
RECOVERY_WARN_S = 5.0
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}
_REJECTION_PREFIXES = ("image_", "camera_info_", "imu_", "odom_", "output_", "set_pose_")
_NOT_REJECTIONS = {"imu_received", "camera_info_set", "camera_info_changes",
                   "imu_released_at_stream_end"}
_add = np.add.reduce


class TimeBase:
    """Stamps [ns] <-> filter seconds. The epoch is the first stamp rounded down to a multiple of
    1000 s: filter times stay small (double resolution ~1e-13 s) and two consumers of the same
    stream (node and offline run) pick the same epoch even if one missed the first messages."""

    STEP_NS = 1_000 * 1_000_000_000

    def __init__(self, epoch_ns: int | None = None) -> None:
        self.epoch_ns = epoch_ns

    def seconds(self, stamp_ns: int) -> float:
        if self.epoch_ns is None:
            self.epoch_ns = (int(stamp_ns) // self.STEP_NS) * self.STEP_NS
        return (int(stamp_ns) - self.epoch_ns) * 1e-9

    def ns(self, t: float) -> int:
        return int(self.epoch_ns or 0) + int(round(t * 1e9))


@dataclass(frozen=True)
class PipelineConfig:
    """The one typed configuration of a :class:`Pipeline`: the filter core's
    :class:`~.core.config.EstimatorConfig` (``estimator``) and what the pipeline around it needs
    (the vision front end's, a given start pose, the diagnostics thresholds; see
    ros/node_params.py for units and meaning). Build it with :meth:`from_params`."""

    estimator: EstimatorConfig = field(default_factory=EstimatorConfig.default)
    given_pose: tuple[tuple[float, float, float], tuple[float, float, float, float]] | None = None
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    corner_noise: CornerNoiseConfig = field(default_factory=CornerNoiseConfig)
    warn_after_s: float = 0.5
    error_after_s: float = 2.0
    max_position_sigma_m: float = 0.5

    @staticmethod
    def from_params(p: Mapping[str, Any]) -> "PipelineConfig":
        """From the validated dotted parameters, the core's and the node's (missing node keys
        take their defaults); ConfigError naming a core key and the reason."""
        names = {s.name for s in ESTIMATOR_PARAMS}
        estimator = EstimatorConfig.from_params({k: v for k, v in p.items() if k in names})
        d = PipelineConfig(estimator)
        g = lambda k, v: p.get(k, v)  # noqa: E731
        given = None
        if g("init.use_given_pose", False):
            given = (tuple(g("init.position", [0.0, 0.0, 0.0])),
                     tuple(g("init.orientation_xyzw", [0.0, 0.0, 0.0, 1.0])))
        dm, dt = d.measurement, d.measurement.tracking
        m = MeasurementConfig(sigma_px=g("vision.sigma_px", dm.sigma_px),
                              sigma_edge_px=g("vision.sigma_edge_px", dm.sigma_edge_px),
                              max_range_m=g("vision.max_range", dm.max_range_m),
                              min_edge_px=g("vision.min_edge_px", dm.min_edge_px),
                              max_view_angle_deg=g("vision.max_view_angle", dm.max_view_angle_deg),
                              tracking=TrackingConfig(
                                  enabled=g("vision.tracking", dt.enabled),
                                  keyframe_interval=g("vision.keyframe_interval",
                                                      dt.keyframe_interval)))
        cn = CornerNoiseConfig(mode=g("vision.corner_noise", d.corner_noise.mode),
                               window=g("vision.corner_noise_window", d.corner_noise.window))
        return replace(d, given_pose=given, measurement=m, corner_noise=cn,
                       warn_after_s=g("diagnostics.warn_after", d.warn_after_s),
                       error_after_s=g("diagnostics.error_after", d.error_after_s),
                       max_position_sigma_m=g("diagnostics.max_position_sigma",
                                              d.max_position_sigma_m))


@dataclass(frozen=True, slots=True)
class OdometryOutput:
    """One state to publish: stamp [ns], x (15,), P (15, 15), body rate omega_B (3,) [rad/s]
    (bias-corrected gyro in body axes) and the white gyro noise variance of one reading."""

    stamp_ns: int
    x: np.ndarray
    P: np.ndarray
    omega_B: np.ndarray
    gyro_var: float


class Pipeline:
    """Vision + fusion, fed in stamp order (module docstring).

    Thread use (the node): :meth:`measure` may run in another thread than the rest; every other
    call holds :attr:`lock` (an RLock) itself, so they may be called from any thread.
    """

    def __init__(self, settings: PipelineConfig | EstimatorConfig, marker_map: MarkerMap,
                 camera: CameraModel | None = None) -> None:
        if isinstance(settings, EstimatorConfig):     # the pipeline's own settings at defaults
            settings = PipelineConfig(settings)
        #: the whole configuration; :attr:`config` is its filter core's part
        self.settings = settings
        self.config = config = settings.estimator
        self.marker_map = marker_map
        self.fusion = FusionEstimator(config)
        self.fusion.on_frame_update = self._record_update   # also frames applied later
        self.time = TimeBase()
        # the camera's corner noise from the fit residuals, fed in the order frames are applied;
        # its prior is the measurement's corner model
        self.corner_noise = CornerNoiseEstimator(replace(
            settings.corner_noise, prior_px=settings.measurement.sigma_px,
            prior_edge_px=settings.measurement.sigma_edge_px))
        self.lock = threading.RLock()
        self.camera: CameraModel | None = None
        self._local = threading.local()     # one MarkerMeasurer per thread and camera
        self.counters: Counter[str] = Counter()      # inputs and outputs, rejections by reason
        self.marker_rejections: Counter[str] = Counter()
        self._last_imu_t: float | None = None
        self._last_dt = 0.005
        self._gyro_psd = config.gyro_noise_density ** 2
        self._D_BI = None if np.allclose(config.D_BI, np.eye(3)) else np.asarray(config.D_BI, float)
        self.rollback_ms: deque[float] = deque(maxlen=2000)   # add_frame wall time when it replayed
        self.update_ms: deque[float] = deque(maxlen=2000)     # add_frame wall time otherwise
        self.detect_ms: deque[float] = deque(maxlen=2000)
        self.last_report: FrameReport | None = None
        self.last_update: FrameUpdate | None = None
        self.last_seen_ids: tuple[int, ...] = ()
        self.last_used_ids: tuple[int, ...] = ()
        self._last_event: Event | None = None
        # called with every FrameUpdate applied (also a frame applied later, by add_imu), under
        # the lock: the node's bias publisher and the offline run's per-image records
        self.frame_listeners: list[Any] = []
        if camera is not None:
            self.set_camera(camera)

    # ---- camera ------------------------------------------------------------------------------
    def set_camera(self, camera: CameraModel) -> bool:
        """Use ``camera`` for the following images; True when it differs from the current one."""
        with self.lock:
            cur = self.camera
            if cur is not None and cur.width == camera.width and cur.height == camera.height \
                    and cur.distortion_model == camera.distortion_model \
                    and np.array_equal(cur.K, camera.K) and np.array_equal(cur.D, camera.D):
                return False
            self.camera = camera
            self.counters["camera_info_changes" if cur is not None else "camera_info_set"] += 1
            return True

    # ---- images ------------------------------------------------------------------------------
    def measure(self, t: float, image: np.ndarray, camera: CameraModel | None = None,
                track: Any = None) -> tuple[MarkerFrame, FrameReport]:
        """Detect and measure the markers in ``image`` (H, W) uint8 stamped ``t`` [s] with
        ``camera`` (default: the current one; pass the one current when the image arrived);
        ``track``: its :class:`~.vision.tracking.TrackPrior` (None: full-frame detection).

        Raises InputRejected (and counts it) when there is no camera model yet or the image size
        disagrees with it. Thread-safe without the lock: each thread has its own detector.
        """
        camera = self.check_image(image, camera)
        measurer = getattr(self._local, "measurer", None)
        if measurer is None or measurer.camera is not camera:
            measurer = MarkerMeasurer(self.marker_map, camera, self.settings.measurement)
            self._local.measurer = measurer
        return measurer.process(t, image, track)

    def check_image(self, image: np.ndarray, camera: CameraModel | None = None) -> CameraModel:
        """The camera model to measure ``image`` with (default: the current one). Raises
        InputRejected (and counts it) when there is none yet or the image size disagrees with it
        (the node checks this before it hands the image to the detection worker)."""
        camera = camera or self.camera
        if camera is None:
            self.count_rejection("image_no_camera_info")
            raise InputRejected("image_no_camera_info: no camera_info received yet (and no "
                                "camera_info_file)")
        if image.shape[:2] != (camera.height, camera.width):
            self.count_rejection("image_size_mismatch")
            raise InputRejected(f"image_size_mismatch: image is {image.shape[1]}x{image.shape[0]}, "
                                f"camera_info says {camera.width}x{camera.height}")
        return camera

    def add_frame(self, frame: MarkerFrame, report: FrameReport | None = None) -> FrameUpdate | None:
        """Apply one image's markers at its stamp (see FusionEstimator.add_markers)."""
        with self.lock:
            self.counters["images_processed"] += 1
            if report is not None:
                frame = self.corner_noise.apply(frame, report)
                self.last_report = report
                self.detect_ms.append(report.detect_ms + report.measure_ms)
                self.counters["markers_seen"] += len(report.results) + len(report.unmapped_ids)
                for reason, n in report.rejections.items():
                    self.marker_rejections[reason] += n
                if report.error:
                    self.counters["images_unusable"] += 1
            self.counters["markers_measured"] += len(frame.observations)
            self.last_seen_ids = tuple(o.marker_id for o in frame.observations)
            replayed0 = self.fusion.replayed_steps
            t0 = time.perf_counter()
            fu = self.fusion.add_markers(frame)
            ms = (time.perf_counter() - t0) * 1e3
            if self.fusion.replayed_steps > replayed0:
                self.rollback_ms.append(ms)
                self.counters["frames_rolled_back"] += 1
            elif fu is not None:
                self.update_ms.append(ms)
            return fu

    def _record_update(self, fu: FrameUpdate) -> None:
        self.last_update = fu
        self.last_used_ids = tuple(r.marker_id for r in fu.results if r.accepted)
        self.counters["markers_accepted"] += fu.n_accepted
        for r in fu.results:
            if not r.accepted:
                self.marker_rejections[r.reason or "rejected"] += 1
        for listener in self.frame_listeners:
            listener(fu)

    def bias_estimate(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """``(stamp [ns], x (15,), P (15, 15))`` of the current estimate (its bias states and
        their covariance: :func:`.ros.conversions.imu_bias_values`), None before initialisation."""
        with self.lock:
            est = self.fusion.estimate()
            return None if est is None else (self.time.ns(est.t), est.x, est.P)

    def process_image(self, t: float, image: np.ndarray) -> FrameUpdate | None:
        """:meth:`measure` then :meth:`add_frame` (the offline run); rejections are counted."""
        try:
            frame, report = self.measure(t, image)
        except InputRejected:
            return None
        return self.add_frame(frame, report)

    def count_rejection(self, reason: str, n: int = 1) -> None:
        with self.lock:
            self.counters[reason] += n

    # ---- IMU ---------------------------------------------------------------------------------
    def add_imu(self, sample: ImuSample) -> OdometryOutput | None:
        """Feed one IMU sample (time in filter seconds, :attr:`time`); the state to publish, or
        None (not initialised, sample rejected, or a non-finite state, which is counted)."""
        with self.lock:
            self.counters["imu_received"] += 1
            if self._last_imu_t is not None and sample.t > self._last_imu_t:
                self._last_dt = min(sample.t - self._last_imu_t, 1.0)
            est = self.fusion.add_imu(sample)
            if self._last_imu_t is None or sample.t > self._last_imu_t \
                    or sample.t < self._last_imu_t - self.config.max_backward_jump_s:
                self._last_imu_t = sample.t
            # a given pose (init.use_given_pose) starts the filter whenever it is not running:
            # at the first sample and after every reset (service, time jump, IMU gap)
            if est is None and self.settings.given_pose is not None \
                    and not self.fusion.initialized and self.fusion.t == sample.t:
                self._start_from_given_pose(sample.t)
                est = self.fusion.estimate()
            if est is None:
                return None
            x, P = est.x, est.P
            g = sample.gyro if self._D_BI is None else self._D_BI @ sample.gyro
            omega_B = g - x[BIAS_GYR]
            # a.sum() without its Python wrapper: the same reduction, the same number
            if not math.isfinite(_add(x, None) + _add(P, None) + _add(omega_B, None)):
                self.counters["output_non_finite"] += 1
                return None
            self.counters["states_out"] += 1
            return OdometryOutput(self.time.ns(est.t), x, P, omega_B,
                                  self._gyro_psd * self.fusion.ekf.process_noise_scale
                                  / self._last_dt)

    def _start_from_given_pose(self, t: float) -> None:
        (r, q) = self.settings.given_pose  # type: ignore[misc]
        sig = self.config.initial_sigmas
        cov = np.diag(np.r_[sig[POS], sig[ATT]] ** 2)
        self.fusion.set_pose(t, np.asarray(r, float), quat_xyzw_to_euler(q), cov)

    # ---- commands ----------------------------------------------------------------------------
    def reset(self, reason: str) -> None:
        with self.lock:
            self.fusion.reset(reason, self.fusion.t)

    def set_pose(self, t: float, r_G: np.ndarray, alpha: np.ndarray, cov_r_alpha: np.ndarray) -> None:
        """Restart at a pose: ``cov_r_alpha`` (6, 6) over [r_G, alpha] (Euler 1-2-3)."""
        with self.lock:
            self.fusion.set_pose(t, r_G, alpha, cov_r_alpha)

    def new_events(self) -> list[Event]:
        """Fusion events (resets, initialisation) not returned before, oldest first."""
        with self.lock:
            evs = self.fusion.events
            if not evs or evs[-1] is self._last_event:      # the common case: nothing new
                return []
            evs = list(evs)
            k = 0
            if self._last_event is not None:
                for i in range(len(evs) - 1, -1, -1):
                    if evs[i] is self._last_event:
                        k = i + 1
                        break
            if evs:
                self._last_event = evs[-1]
            return evs[k:]

    # ---- status ------------------------------------------------------------------------------
    def rejection_counts(self) -> dict[str, int]:
        """Every input rejected so far, by reason (the node logs what is new in each period):
        IMU samples and frames (filter), images and camera_info (conversion, camera model) and
        markers (vision and gate), plus outputs held back as non-finite."""
        with self.lock:
            out = {k: n for k, n in self.counters.items()
                   if k.startswith(_REJECTION_PREFIXES) and k not in _NOT_REJECTIONS}
            out.update({f"filter.{k}": n for k, n in self.fusion.all_counters().items()
                        if k.startswith(("imu_", "frame_", "predict_")) and k != "imu_gap"})
            out.update({f"markers_rejected.{k}": n for k, n in self.marker_rejections.items()})
            return out

    def waiting_reason(self) -> str:
        """Why the filter is not initialised yet (empty when it is)."""
        if self.fusion.initialized:
            return ""
        if self.counters["imu_received"] == 0:
            return "waiting for IMU data on /imu/data"
        if self.camera is None:
            return "waiting for /camera/camera_info"
        if self.counters["images_processed"] == 0:
            return "waiting for images"
        n = len(self.last_seen_ids)
        return (f"waiting for an image with >= {self.config.init_min_markers} usable markers "
                f"(last image: {n})")

    def status(self) -> tuple[int, str, dict[str, Any]]:
        """``(level, message, values)`` for /diagnostics, per the loss-of-markers policy:
        ERROR when no marker update for ``error_after_s`` or the position sigma is too large;
        WARN after ``warn_after_s``, before initialisation, near the Euler singularity, or for
        ``RECOVERY_WARN_S`` after a recovery from divergence."""
        with self.lock:
            o = self.settings
            f = self.fusion
            values: dict[str, Any] = {"initialized": f.initialized}
            values.update({k: v for k, v in sorted(self.counters.items())})
            for reason, n in sorted(f.all_counters().items()):
                values[f"filter.{reason}"] = n
            for reason, n in sorted(self.marker_rejections.items()):
                values[f"markers_rejected.{reason}"] = n
            values["replayed_imu_steps"] = f.replayed_steps
            values.update(self.corner_noise.diagnostics())
            if f.adapter is not None:
                values.update(f.adapter.diagnostics())
            td = f.ekf.time_offset              # camera.estimate_time_offset
            if td is not None:
                values["time_offset_ms"] = 1e3 * td.mean
                values["time_offset_sigma_ms"] = 1e3 * math.sqrt(td.var)
            for name, q in (("rollback_ms", self.rollback_ms), ("update_ms", self.update_ms),
                            ("detect_ms", self.detect_ms)):
                if q:
                    a = np.fromiter(q, float)
                    values[f"{name}.mean"] = float(a.mean())
                    values[f"{name}.p99"] = float(np.percentile(a, 99))
            if self.last_update is not None and self.last_update.n_accepted:
                fu = self.last_update
                values["last_nis"] = fu.nis_accepted
                values["last_nis_dof"] = fu.dof_accepted
            values["markers_used_last_image"] = len(self.last_used_ids)
            if not f.initialized:
                return WARN, self.waiting_reason(), values
            tsm = f.time_since_marker_update()
            values["time_since_marker_update"] = tsm
            est = f.estimate()                 # what the odometry publishes (core/preview.py)
            P = est.P
            sigma = float(np.sqrt(max(P[0, 0], P[1, 1], P[2, 2])))
            values["position_sigma_max"] = sigma
            theta = float(est.x[ATT][1])
            values["theta_deg"] = math.degrees(theta)
            if f.last_marker_update_t is None:
                return ERROR, "no marker update yet (started from the given pose)", values
            if tsm > o.error_after_s:
                return ERROR, f"no marker update for {tsm:.2f} s (> {o.error_after_s} s)", values
            if sigma > o.max_position_sigma_m:
                return ERROR, f"position sigma {sigma:.3f} m > {o.max_position_sigma_m} m", values
            if tsm > o.warn_after_s:
                return WARN, f"no marker update for {tsm:.2f} s (> {o.warn_after_s} s)", values
            if f.last_recovery_t is not None and f.t is not None and \
                    f.t - f.last_recovery_t < RECOVERY_WARN_S:
                return WARN, (f"recovered from divergence {f.t - f.last_recovery_t:.1f} s ago "
                              f"({f.recovery.reason})"), values
            if f.ekf.near_singularity:
                return WARN, (f"attitude near the Euler singularity (theta {math.degrees(theta):.1f}"
                              " deg): attitude covariance unreliable"), values
            return OK, "tracking", values


# ---- building from parameters (node and offline run alike) --------------------------------------
def package_config_file(name: str) -> "Path":
    """``config/<name>`` of this package: the source tree's, else the installed share directory."""
    from pathlib import Path

    here = Path(__file__).resolve().parent.parent / "config" / name
    if here.exists():
        return here
    # a colcon install: <prefix>/lib/pythonX.Y/site-packages/fiducial_ins_ros/pipeline.py
    installed = Path(__file__).resolve().parents[4] / "share" / "fiducial_ins_ros" / "config" / name
    if installed.exists():
        return installed
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("fiducial_ins_ros")) / "config" / name
    except Exception:
        return here


def load_camera_file(path: str) -> CameraModel:
    """The ``camera_info_file`` parameter's camera (vision's loader); ConfigError naming the key."""
    from .errors import ConfigError
    from .vision.cli_detect import load_camera_info

    try:
        return load_camera_info(path)
    except ConfigError as e:
        raise ConfigError(f"parameter 'camera_info_file': {e}") from None


def marker_map_from_params(values: Mapping[str, Any]) -> MarkerMap:
    """The ``marker_map`` parameter's map (the package's markers.yaml when empty)."""
    return MarkerMap.load(values.get("marker_map") or str(package_config_file("markers.yaml")))


def pipeline_from_params(values: Mapping[str, Any], marker_map: MarkerMap | None = None
                         ) -> Pipeline:
    """The pipeline for validated dotted parameters (estimator + node keys); ConfigError or
    MarkerMapError naming the key or file and the reason. ``marker_map``: the map of
    :func:`marker_map_from_params`, when it was loaded already."""
    settings = PipelineConfig.from_params(values)
    if marker_map is None:
        marker_map = marker_map_from_params(values)
    cam_file = values.get("camera_info_file") or ""
    camera = load_camera_file(cam_file) if cam_file else None
    return Pipeline(settings, marker_map, camera)
