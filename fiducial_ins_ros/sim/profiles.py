"""Sensor profiles: the ideal one the package was developed on, and one that models a real
vehicle's sensors (issue 11). Every study, test and benchmark of the realistic profile runs the
estimator with its *default* parameters: the profile describes the world, not the filter.

A profile is drawn per run (:meth:`SensorProfile.draw`, deterministic for a seed), because real
platforms differ: one IMU is 10x its datasheet noise, the next 30x.

Realistic numbers, and where they come from:

* IMU white noise 10-30x the ADIS16448 datasheet densities (gyro 1.7e-4 rad/s/sqrt(Hz), accel
  2.0e-3 m/s^2/sqrt(Hz)), multiplier log-uniform per run and sensor. A still sensor meets its
  datasheet; on a vehicle, vibration multiplies the effective noise: VINS-Mono's EuRoC settings
  (acc_n 0.08, gyr_n 0.004) are 40x / 24x those densities, and the issue's real multirotor needed
  10x by hand.
* Narrow-band vibration on top: 4 tones per axis in 60-95 Hz (rotor harmonics aliased by a
  200 Hz IMU), RMS 0.2-1.0 m/s^2 and 0.005-0.02 rad/s per axis (PX4's vibration guide calls
  accelerometer vibration of a few m/s^2 peak acceptable on a multirotor).
* Bias random walk 1-10x (gyro) and 1-3x (accel) the datasheet values (temperature drift
  dominates in flight: VINS-Mono's EuRoC gyr_w 1e-4 is 5x the ADIS figure).
* Turn-on biases uniform up to 0.1 rad/s and 0.2 m/s^2 (consumer MEMS: ICM-20689 zero-rate
  offset +-5 deg/s = 0.087 rad/s, BMI088 accelerometer offset +-20 mg = 0.2 m/s^2).
* Scale-factor errors +-1 % (typical gyro sensitivity tolerance), axis misalignment +-0.5 deg
  (cross-axis sensitivity about 1 %).
* Full 3-D IMU mounting: a rotation uniform over SO(3), given to the filter (as a user would,
  from the IMU driver's frame / the URDF).
* Camera corner noise 0.3-1 px per coordinate (real detections: 0.05-0.24 px fit residuals on
  sharp real photographs, up to 1 px on a fisheye under motion; issue 12's measurements),
  uniform per run.
* The camera: :meth:`.render.CameraRealism.realistic` (its numbers and their sources are
  there): plumb_bob or equidistant lens distortion, known to the filter as a camera_info gives
  it, lighting changes, image noise and blur in rendered images, 1 % dropped frames. The
  signal-level runs take its lens and dropped frames; rendered ones all of it.
* Each marker off its mapped position by N(0, (2 mm)^2) per axis (a floor laid out with a tape
  measure and printed tags).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.config import EstimatorConfig
from ..vision.camera import CameraModel
from ..vision.markers import Marker, MarkerMap
from ..vision.measurement import MeasurementConfig
from .imu import ImuNoiseModel
from .render import CameraRealism, CameraSettings

__all__ = ["SensorProfile", "ProfileDraw", "PROFILES", "get_profile", "perturbed_map",
           "matched_params", "matched_config", "RENDER_MEASUREMENT"]

_ADIS = ImuNoiseModel()


@dataclass(frozen=True)
class ProfileDraw:
    """One run's concrete sensor errors. ``corner_sigma_px`` None: the ideal signal-level marker
    model (:class:`~.fiducials.MarkerNoiseModel`) instead of simulated corners."""

    imu_noise: ImuNoiseModel
    imu_orientation_xyzw: tuple[float, float, float, float] | None   # None: the config's own
    corner_sigma_px: float | None
    camera: CameraModel | None                                        # None: the scenario's
    drop_probability: float
    map_error_sigma: float
    #: the renderer's camera for this run (lens, light, noise, drops; :mod:`.render`), None: ideal
    camera_settings: CameraSettings | None = None


@dataclass(frozen=True)
class SensorProfile:
    """Ranges the per-run errors are drawn from (module docstring)."""

    name: str
    imu_noise_scale: tuple[float, float] = (1.0, 1.0)
    gyro_bias_rw_scale: tuple[float, float] = (1.0, 1.0)
    accel_bias_rw_scale: tuple[float, float] = (1.0, 1.0)
    vibration_accel_rms: tuple[float, float] = (0.0, 0.0)
    vibration_gyro_rms: tuple[float, float] = (0.0, 0.0)
    gyro_bias_max: float = 0.0
    accel_bias_max: float = 0.0
    scale_factor_max: float = 0.0
    misalignment_max_deg: float = 0.0
    random_mounting: bool = False
    corner_sigma_px: tuple[float, float] | None = None
    #: the camera: lens distortion, lighting, image noise, dropped frames (:mod:`.render`)
    camera: CameraRealism | None = None
    map_error_sigma: float = 0.0
    base_imu: ImuNoiseModel = field(default_factory=ImuNoiseModel)

    def draw(self, seed: int, camera: CameraModel | None = None) -> ProfileDraw:
        """The errors of run ``seed`` (its own random stream: the scenario's seeds stay as they
        were). ``camera``: the scenario's camera, to which distortion is added."""
        if self.name == "ideal":
            return ProfileDraw(self.base_imu, None, None, None, 0.0, 0.0)
        rng = np.random.default_rng([seed, 0x5E5])
        logu = lambda lo_hi: float(math.exp(rng.uniform(math.log(lo_hi[0]),  # noqa: E731
                                                        math.log(lo_hi[1]))))
        b = self.base_imu
        imu = replace(
            b, gyro_noise_density=b.gyro_noise_density * logu(self.imu_noise_scale),
            accel_noise_density=b.accel_noise_density * logu(self.imu_noise_scale),
            gyro_bias_random_walk=b.gyro_bias_random_walk * logu(self.gyro_bias_rw_scale),
            accel_bias_random_walk=b.accel_bias_random_walk * logu(self.accel_bias_rw_scale),
            initial_gyro_bias_max=self.gyro_bias_max, initial_accel_bias_max=self.accel_bias_max,
            scale_factor_max=self.scale_factor_max,
            misalignment_max=math.radians(self.misalignment_max_deg),
            vibration_accel_rms=float(rng.uniform(*self.vibration_accel_rms)),
            vibration_gyro_rms=float(rng.uniform(*self.vibration_gyro_rms)))
        q = None
        if self.random_mounting:
            v = rng.standard_normal(4)
            q = tuple(float(c) for c in v / np.linalg.norm(v))
        sigma = float(rng.uniform(*self.corner_sigma_px)) if self.corner_sigma_px else None
        cam = camera or CameraModel.from_fov()
        settings = None
        if self.camera is not None:
            settings = self.camera.draw(np.random.default_rng([seed, 0x5EA1]))
            cam = settings.camera(cam)
        return ProfileDraw(imu, q, sigma, cam,
                           settings.drop_probability if settings is not None else 0.0,
                           self.map_error_sigma, settings)


def perturbed_map(marker_map: MarkerMap, sigma: float, seed: int) -> MarkerMap:
    """The map where the markers really are: each one off by N(0, sigma^2) per axis."""
    if sigma <= 0.0:
        return marker_map
    rng = np.random.default_rng([seed, 0x3A9])
    markers = {i: Marker(m.marker_id, m.r_G_iG + rng.normal(0.0, sigma, 3), m.size, m.R_GM)
               for i, m in marker_map.markers.items()}
    return MarkerMap(marker_map.dictionary, marker_map.default_size, markers)


def matched_params(noise: ImuNoiseModel | None = None) -> dict[str, float]:
    """Estimator parameters that tell the filter the truth of the ideal profile: the IMU noise
    model's own densities and initial-bias sigmas, and an exact map. With them the filter's
    model *is* the simulator's, which is what the statistical consistency tests check; the
    package's defaults are for real platforms instead."""
    n = noise or ImuNoiseModel()
    return {"imu.gyro_noise_density": n.gyro_noise_density,
            "imu.gyro_bias_random_walk": n.gyro_bias_random_walk,
            "imu.accel_noise_density": n.accel_noise_density,
            "imu.accel_bias_random_walk": n.accel_bias_random_walk,
            "initial.gyro_bias_sigma": n.initial_gyro_bias_sigma,
            "initial.accel_bias_sigma": n.initial_accel_bias_sigma,
            "initial.velocity_sigma": 1.0,
            "map.position_sigma": 0.0}


def matched_config(noise: ImuNoiseModel | None = None, **params) -> EstimatorConfig:
    """:func:`matched_params` (plus ``params``, dotted keys given with '__' for '.') as a config."""
    p = matched_params(noise)
    p.update({k.replace("__", "."): v for k, v in params.items()})
    return EstimatorConfig.from_params(p)


#: The measurement settings calibrated on the package's own renders (0.05 px corners), for tests
#: that check the full chain against them; real cameras use MeasurementConfig's defaults.
RENDER_MEASUREMENT = MeasurementConfig(sigma_px=0.045, sigma_edge_px=1.43, k_los=0.75, k_lat=0.59)

IDEAL = SensorProfile("ideal")
REALISTIC = SensorProfile(
    "realistic", imu_noise_scale=(10.0, 30.0), gyro_bias_rw_scale=(1.0, 10.0),
    accel_bias_rw_scale=(1.0, 3.0), vibration_accel_rms=(0.2, 1.0),
    vibration_gyro_rms=(0.005, 0.02), gyro_bias_max=0.1, accel_bias_max=0.2,
    scale_factor_max=0.01, misalignment_max_deg=0.5, random_mounting=True,
    corner_sigma_px=(0.3, 1.0), camera=CameraRealism.realistic(), map_error_sigma=0.002)

PROFILES = {"ideal": IDEAL, "realistic": REALISTIC}


def get_profile(name: str) -> SensorProfile:
    """A profile by name; ValueError listing the names otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown sensor profile {name!r}; choose one of {sorted(PROFILES)}") \
            from None
