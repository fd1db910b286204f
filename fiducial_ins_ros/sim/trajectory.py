"""Smooth 6-DOF trajectories with analytic derivatives: the simulator's ground truth.

Each trajectory gives, at any time t [s], the position ``r_G`` [m], velocity ``v_G`` [m/s],
acceleration ``a_G`` [m/s^2] of the body origin in G, the Euler 1-2-3 attitude ``alpha`` [rad]
and its rate, from which the body rate ``omega_B`` [rad/s] (inverting seed (1)) and the
specific force ``f_B = D(alpha) (a_G - g_G)`` (seed (5) without bias or noise) follow exactly.

Every component is a sum of sinusoids ``c + sum_k A_k sin(w_k t + p_k)``, so derivatives are
exact to machine precision and the noise-free IMU integrates back onto the trajectory.

``still_s`` > 0 holds the platform still at the trajectory's first pose for that long, then
eases into the motion over ``ramp_s`` (a time warp ``s(t)`` whose rate goes smoothly from 0 to 1,
so velocity and acceleration stay continuous): the still segment a user records before take-off,
which ``fiducial_ins tune`` reads the IMU's noise from (Allan deviation).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..core.model import gravity_G
from ..core.rotations import A_matrix, euler_to_D


@dataclass(frozen=True)
class Harmonic:
    """``offset + sum_k amp[k] sin(freq[k] t + phase[k])`` and its first two derivatives."""

    offset: float
    amp: tuple[float, ...] = ()
    freq: tuple[float, ...] = ()       # [rad/s]
    phase: tuple[float, ...] = ()

    def eval(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.full(t.shape, self.offset if order == 0 else 0.0)
        for a, w, p in zip(self.amp, self.freq, self.phase):
            arg = w * t + p
            if order == 0:
                out = out + a * np.sin(arg)
            elif order == 1:
                out = out + a * w * np.cos(arg)
            else:
                out = out - a * w * w * np.sin(arg)
        return out


@dataclass(frozen=True)
class TruthSample:
    """Ground truth at one time: shapes (3,) each except ``t``."""

    t: float
    r_G: np.ndarray
    v_G: np.ndarray
    a_G: np.ndarray
    alpha: np.ndarray
    omega_B: np.ndarray
    specific_force_B: np.ndarray


@dataclass(frozen=True)
class Trajectory:
    """A named trajectory: three position and three Euler-angle harmonics."""

    name: str
    position: tuple[Harmonic, Harmonic, Harmonic]
    attitude: tuple[Harmonic, Harmonic, Harmonic]
    gravity: float = 9.80665
    still_s: float = 0.0       # [s] still at the first pose before the motion (module docstring)
    ramp_s: float = 2.0        # [s] easing from still into the motion

    def warp(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The time warp ``s(t)`` and its first two derivatives (the identity without a still
        start): 0 while still, then ``s' = 3 u^2 - 2 u^3`` over the ramp (u from 0 to 1), then 1."""
        t = np.asarray(t, dtype=float)
        if self.still_s <= 0.0:
            return t, np.ones_like(t), np.zeros_like(t)
        T = self.ramp_s
        u = np.clip((t - self.still_s) / T, 0.0, 1.0)
        after = t - self.still_s - T
        s = np.where(after > 0.0, after + 0.5 * T, T * (u ** 3 - 0.5 * u ** 4))
        ds = 3.0 * u ** 2 - 2.0 * u ** 3
        dds = np.where((u > 0.0) & (u < 1.0), (6.0 * u - 6.0 * u ** 2) / T, 0.0)
        return s, ds, dds

    def sample(self, t: float) -> TruthSample:
        """Ground truth at one time."""
        return self.sample_many(np.array([float(t)]))[0]

    def sample_many(self, t: np.ndarray) -> list[TruthSample]:
        """Ground truth at each of the times ``t`` (n,), evaluated in one vectorised pass."""
        t = np.asarray(t, dtype=float).ravel()
        s, ds, dds = self.warp(t)
        r = np.stack([h.eval(s) for h in self.position], axis=1)
        r_s = np.stack([h.eval(s, 1) for h in self.position], axis=1)
        v = r_s * ds[:, None]
        a = np.stack([h.eval(s, 2) for h in self.position], axis=1) * (ds * ds)[:, None] \
            + r_s * dds[:, None]
        alpha = np.stack([h.eval(s) for h in self.attitude], axis=1)
        alpha_dot = np.stack([h.eval(s, 1) for h in self.attitude], axis=1) * ds[:, None]
        A = np.array([A_matrix(al) for al in alpha])
        D = np.array([euler_to_D(al) for al in alpha])
        omega_B = np.linalg.solve(A, alpha_dot[:, :, None])[:, :, 0]   # inverse of seed (1)
        f_B = np.einsum("nij,nj->ni", D, a - gravity_G(self.gravity))   # seed (5), no bias/noise
        return [TruthSample(float(t[k]), r[k], v[k], a[k], alpha[k], omega_B[k], f_B[k])
                for k in range(t.size)]

    def state(self, t: float) -> np.ndarray:
        """The true navigation part of the state: [r_G, v_G, alpha] (9,)."""
        x = self.sample(t)
        return np.concatenate((x.r_G, x.v_G, x.alpha))


def _h(offset: float, *terms: tuple[float, float, float]) -> Harmonic:
    return Harmonic(offset, tuple(a for a, _, _ in terms), tuple(w for _, w, _ in terms),
                    tuple(p for _, _, p in terms))


def hover() -> Trajectory:
    """Near-stationary hover at 1.5 m with a few centimetres and degrees of sway."""
    return Trajectory("hover",
                      (_h(0.0, (0.03, 0.7, 0.0)), _h(0.0, (0.03, 0.5, 1.0)), _h(1.5, (0.02, 0.9, 0.3))),
                      (_h(0.0, (0.02, 0.8, 0.2)), _h(0.0, (0.02, 0.6, 0.5)), _h(0.3, (0.05, 0.3, 0.0))))


def figure_eight() -> Trajectory:
    """Figure-eight 5 m x 3 m at 1.5 m altitude, about 1 m/s (period 16 s), +-20 deg swings."""
    w = 2.0 * np.pi / 16.0
    deg = np.pi / 180.0
    return Trajectory("figure8",
                      (_h(0.0, (2.5, w, 0.0)), _h(0.0, (1.5, 2 * w, 0.0)), _h(1.5, (0.2, w, 0.5))),
                      (_h(0.0, (20 * deg, 2 * w, 0.3)), _h(0.0, (20 * deg, w, 1.1)),
                       _h(0.0, (30 * deg, 0.5 * w, 0.0))))


def aggressive() -> Trajectory:
    """Faster, tighter figure-eight: up to about 3 m/s and 6 m/s^2, +-40 deg, 3 rad/s."""
    w = 2.0 * np.pi / 6.0
    deg = np.pi / 180.0
    return Trajectory("aggressive",
                      (_h(0.0, (2.5, w, 0.0)), _h(0.0, (1.2, 2 * w, 0.0)), _h(1.6, (0.3, 1.5 * w, 0.2))),
                      (_h(0.0, (40 * deg, 2 * w, 0.3), (5 * deg, 5 * w, 0.0)),
                       _h(0.0, (35 * deg, w, 1.1), (5 * deg, 4 * w, 0.7)),
                       _h(0.0, (90 * deg, 0.5 * w, 0.0))))


TRAJECTORIES = {"hover": hover, "figure8": figure_eight, "aggressive": aggressive}


def make_trajectory(name: str, still_s: float = 0.0) -> Trajectory:
    """One of :data:`TRAJECTORIES` by name, still for ``still_s`` seconds first; ValueError
    listing the names otherwise (or for a negative ``still_s``)."""
    try:
        traj = TRAJECTORIES[name]()
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {sorted(TRAJECTORIES)}") from None
    if not still_s >= 0.0:
        raise ValueError(f"still time must be >= 0 s, got {still_s}")
    return replace(traj, still_s=float(still_s)) if still_s > 0.0 else traj
