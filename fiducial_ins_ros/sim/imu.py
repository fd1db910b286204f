"""Synthetic IMU readings per seed (3)-(6), from continuous noise densities.

White noise sampled at period dt has standard deviation ``sigma_c / sqrt(dt)``; each bias is a
random walk whose steps have standard deviation ``sigma_c_bias * sqrt(dt)`` (MODEL.md).
Biases live in body coordinates (the seed's beta_B); readings are produced in the IMU's own
frame, ``a_I = D_BI^T (f_B + beta_a + w_a)``, so that the filter's mounting rotation D_BI
gives back the seed's model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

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

    def scaled(self, k: float) -> "ImuNoiseModel":
        """All noise and bias terms times ``k`` (k = 0: a perfect IMU)."""
        return ImuNoiseModel(*(k * v for v in (self.gyro_noise_density, self.gyro_bias_random_walk,
                                               self.accel_noise_density, self.accel_bias_random_walk,
                                               self.initial_gyro_bias_sigma,
                                               self.initial_accel_bias_sigma)))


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
    ba0 = rng.normal(0.0, noise.initial_accel_bias_sigma, 3)
    bg0 = rng.normal(0.0, noise.initial_gyro_bias_sigma, 3)
    steps_a = rng.normal(0.0, noise.accel_bias_random_walk * np.sqrt(dt), (n, 3))
    steps_g = rng.normal(0.0, noise.gyro_bias_random_walk * np.sqrt(dt), (n, 3))
    steps_a[0] = steps_g[0] = 0.0
    ba = ba0 + np.cumsum(steps_a, axis=0)
    bg = bg0 + np.cumsum(steps_g, axis=0)
    wa = rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    wg = rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    accel_B = f_B + ba + wa                                    # seed (5)
    gyro_B = w_B + bg + wg                                     # seed (3)
    return ImuStream(t, accel_B @ D_BI, gyro_B @ D_BI, ba, bg, nav, D_BI)   # rows: D_BI^T v
