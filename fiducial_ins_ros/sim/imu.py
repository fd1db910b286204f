"""Synthetic IMU readings per seed (3)-(6), from continuous noise densities, plus the errors a
real IMU on a vehicle adds beyond the seed's model.

White noise sampled at period dt has standard deviation ``sigma_c / sqrt(dt)``; each bias is a
random walk whose steps have standard deviation ``sigma_c_bias * sqrt(dt)`` (MODEL.md).
Biases live in body coordinates (the seed's beta_B); readings are produced in the IMU's own
frame, ``a_I = D_BI^T (f_B + beta_a + w_a)``, so that the filter's mounting rotation D_BI
gives back the seed's model.

Beyond the seed (all zero in the default, ideal model; :mod:`.profiles` sets them for the
realistic profile): turn-on biases drawn uniformly up to a bound instead of from a Gaussian,
per-axis scale-factor errors and axis misalignment (a constant matrix ``I + E`` applied to the
true rate and specific force in the IMU's axes), and a narrow-band vibration component (a few
sinusoids in a band, random phases, per axis), which the filter can only treat as white noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..core.measurements import ImuSample
from .trajectory import Trajectory


@dataclass(frozen=True)
class ImuNoiseModel:
    """Continuous noise densities and the prior the initial biases are drawn from.

    Defaults: ADIS16448-like. Initial biases are drawn from N(0, sigma^2 I) per axis with
    ``initial_gyro_bias_sigma`` [rad/s] and ``initial_accel_bias_sigma`` [m/s^2]; these match the
    filter's default initial bias sigmas, so the filter's prior is the simulator's prior.
    """

    gyro_noise_density: float = 1.7e-4        # rad/s/sqrt(Hz)
    gyro_bias_random_walk: float = 1.9e-5     # rad/s^2/sqrt(Hz)
    accel_noise_density: float = 2.0e-3       # m/s^2/sqrt(Hz)
    accel_bias_random_walk: float = 3.0e-3    # m/s^3/sqrt(Hz)
    initial_gyro_bias_sigma: float = 5.0e-3   # rad/s
    initial_accel_bias_sigma: float = 0.05    # m/s^2
    #: > 0: turn-on biases uniform in [-max, max] per axis instead of N(0, sigma^2)
    initial_gyro_bias_max: float = 0.0        # rad/s
    initial_accel_bias_max: float = 0.0       # m/s^2
    #: per-axis scale-factor errors, uniform in [-max, max] (0.01 = 1 %)
    scale_factor_max: float = 0.0
    #: axis misalignment: each off-diagonal entry of E uniform in [-max, max] [rad]
    misalignment_max: float = 0.0
    #: narrow-band vibration: RMS per axis [m/s^2], [rad/s], and its band [Hz]
    vibration_accel_rms: float = 0.0
    vibration_gyro_rms: float = 0.0
    vibration_band_hz: tuple[float, float] = (60.0, 90.0)

    def scaled(self, k: float) -> "ImuNoiseModel":
        """All noise and bias terms times ``k`` (k = 0: a perfect IMU, for the Gaussian terms
        of the seed's model; the error terms beyond it are kept)."""
        return replace(self, **{f: k * getattr(self, f) for f in (
            "gyro_noise_density", "gyro_bias_random_walk", "accel_noise_density",
            "accel_bias_random_walk", "initial_gyro_bias_sigma", "initial_accel_bias_sigma",
            "initial_gyro_bias_max", "initial_accel_bias_max")})


@dataclass(frozen=True)
class ImuStream:
    """A whole simulated IMU record: times (n,), readings in the IMU frame (n, 3), true body-frame
    biases (n, 3) and the true navigation state [r_G, v_G, alpha] (n, 9) at each sample."""

    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    truth_nav: np.ndarray
    D_BI: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __len__(self) -> int:
        return self.t.size

    def sample(self, k: int) -> ImuSample:
        return ImuSample(float(self.t[k]), self.accel[k], self.gyro[k])

    def samples(self):
        for k in range(self.t.size):
            yield ImuSample(float(self.t[k]), self.accel[k], self.gyro[k])

    def true_state(self, k: int) -> np.ndarray:
        """The full 15-state truth at sample k."""
        return np.concatenate((self.truth_nav[k], self.accel_bias[k], self.gyro_bias[k]))


def simulate_imu(trajectory: Trajectory, duration: float, rate_hz: float = 200.0,
                 noise: ImuNoiseModel | None = None, seed: int = 0,
                 D_BI: np.ndarray | None = None, t0: float = 0.0) -> ImuStream:
    """IMU samples at ``t0 + k / rate_hz`` for k = 0..n over ``duration`` seconds.

    Deterministic for a seed. ``D_BI`` maps IMU coordinates to body coordinates (default I).
    """
    noise = noise or ImuNoiseModel()
    D_BI = np.eye(3) if D_BI is None else np.asarray(D_BI, float)
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    n = int(round(duration * rate_hz)) + 1
    t = t0 + np.arange(n) * dt
    truth = trajectory.sample_many(t)
    f_B = np.array([s.specific_force_B for s in truth])
    w_B = np.array([s.omega_B for s in truth])
    nav = np.array([np.concatenate((s.r_G, s.v_G, s.alpha)) for s in truth])
    ba0 = _turn_on_bias(rng, noise.initial_accel_bias_sigma, noise.initial_accel_bias_max)
    bg0 = _turn_on_bias(rng, noise.initial_gyro_bias_sigma, noise.initial_gyro_bias_max)
    steps_a = rng.normal(0.0, noise.accel_bias_random_walk * np.sqrt(dt), (n, 3))
    steps_g = rng.normal(0.0, noise.gyro_bias_random_walk * np.sqrt(dt), (n, 3))
    steps_a[0] = steps_g[0] = 0.0
    ba = ba0 + np.cumsum(steps_a, axis=0)
    bg = bg0 + np.cumsum(steps_g, axis=0)
    wa = rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    wg = rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    # beyond the seed: scale factor and misalignment act on the true signal in the IMU axes,
    # vibration adds to the white noise (drawn after the seed's terms, so that an ideal model
    # gives the same numbers as before these existed)
    E_a, E_g = _axis_errors(rng, noise), _axis_errors(rng, noise)
    f_I, w_I = f_B @ D_BI, w_B @ D_BI
    f_I = f_I + f_I @ E_a.T
    w_I = w_I + w_I @ E_g.T
    vib_a = _vibration(rng, t, noise.vibration_accel_rms, noise.vibration_band_hz)
    vib_g = _vibration(rng, t, noise.vibration_gyro_rms, noise.vibration_band_hz)
    accel_I = f_I + (ba + wa) @ D_BI + vib_a                   # seed (5), rows: D_BI^T v
    gyro_I = w_I + (bg + wg) @ D_BI + vib_g                    # seed (3)
    return ImuStream(t, accel_I, gyro_I, ba, bg, nav, D_BI)


def _turn_on_bias(rng: np.random.Generator, sigma: float, bound: float) -> np.ndarray:
    """Initial bias (3,): uniform in [-bound, bound] when bound > 0, else N(0, sigma^2)."""
    if bound > 0.0:
        return rng.uniform(-bound, bound, 3)
    return rng.normal(0.0, sigma, 3)


def _axis_errors(rng: np.random.Generator, noise: ImuNoiseModel) -> np.ndarray:
    """E (3, 3): scale-factor errors on the diagonal, misalignment off it (zero: ideal)."""
    E = np.zeros((3, 3))
    if noise.scale_factor_max > 0.0:
        E[np.diag_indices(3)] = rng.uniform(-noise.scale_factor_max, noise.scale_factor_max, 3)
    if noise.misalignment_max > 0.0:
        off = ~np.eye(3, dtype=bool)
        E[off] = rng.uniform(-noise.misalignment_max, noise.misalignment_max, 6)
    return E


def _vibration(rng: np.random.Generator, t: np.ndarray, rms: float,
               band_hz: tuple[float, float], n_tones: int = 4) -> np.ndarray:
    """Narrow-band vibration (n, 3) of the given RMS per axis: ``n_tones`` sinusoids per axis at
    frequencies uniform in ``band_hz``, random phases, equal power (zero when rms is 0)."""
    if rms <= 0.0:
        return np.zeros((t.size, 3))
    f = rng.uniform(band_hz[0], band_hz[1], (n_tones, 3))
    ph = rng.uniform(0.0, 2.0 * np.pi, (n_tones, 3))
    amp = rms * np.sqrt(2.0 / n_tones)
    return amp * np.sin(2.0 * np.pi * f[None] * t[:, None, None] + ph[None]).sum(axis=1)
