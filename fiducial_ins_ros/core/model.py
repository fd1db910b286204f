"""The seed's process model (1)-(8) and measurement model (9), with their Jacobians.

Shapes: x (15,), u = [a_meas, omega_meas] (6,) in body coordinates, w (12,).

Discretisation (documented once, here):

* Mean: between two IMU samples u0 (at t0) and u1 (at t1 = t0 + dt) the readings are taken to vary
  linearly (first-order hold). The attitude advances by the exact frame rotation for the midpoint
  rate, ``D1 = exp(-[omega_mid dt x]) D0`` (from d/dt D = -[omega x] D, equivalent to (1)); the
  velocity with the specific force rotated at the midpoint attitude; the position by the trapezoid
  rule. Local error O(dt^3), global O(dt^2). Integrating D rather than (1) itself keeps the mean
  free of A(alpha)'s 1/cos(theta) except in the covariance.
* Covariance: ``Phi = I + F dt + F^2 dt^2 / 2`` with F = df/dx at the start of the interval and the
  midpoint inputs (local error O(dt^3)); ``Qd = (Phi Qc Phi^T + Qc) dt / 2`` with
  ``Qc = G Q G^T``: the trapezoid rule on Van Loan's integral, equal to its series
  ``Qc dt + (F Qc + Qc F^T) dt^2 / 2`` up to O(dt^3).
"""
from __future__ import annotations

import math

import numpy as np

from .rotations import (A_matrix, A_partials, D_to_euler, euler_partials, euler_to_D,
                        rotvec_to_frame_rotation)
from .state import ATT, BIAS_ACC, BIAS_GYR, N_NOISE, N_STATE, POS, VEL, W_ACC, W_BIAS_ACC, \
    W_BIAS_GYR, W_GYR


def gravity_G(g: float) -> np.ndarray:
    """``g_G = -g e3`` (seed 5), in ground coordinates [m/s^2]."""
    return np.array([0.0, 0.0, -g])


def f(x: np.ndarray, u: np.ndarray, g: float) -> np.ndarray:
    """Seed (8) drift ``f(x, u)``, shape (15,)."""
    D = euler_to_D(x[ATT])
    out = np.zeros(N_STATE)
    out[POS] = x[VEL]
    out[VEL] = D.T @ (u[0:3] - x[BIAS_ACC]) + gravity_G(g)
    out[ATT] = A_matrix(x[ATT]) @ (u[3:6] - x[BIAS_GYR])
    return out


def G_matrix(x: np.ndarray) -> np.ndarray:
    """Seed (8) noise input matrix ``G(x)``, shape (15, 12)."""
    Gm = np.zeros((N_STATE, N_NOISE))
    Gm[VEL, W_ACC] = -euler_to_D(x[ATT]).T
    Gm[ATT, W_GYR] = -A_matrix(x[ATT])
    Gm[BIAS_ACC, W_BIAS_ACC] = np.eye(3)
    Gm[BIAS_GYR, W_BIAS_GYR] = np.eye(3)
    return Gm


def F_matrix(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``F = df/dx`` of seed (8) at (x, u), analytic, shape (15, 15)."""
    alpha = x[ATT]
    a = u[0:3] - x[BIAS_ACC]
    w = u[3:6] - x[BIAS_GYR]
    dD = euler_partials(alpha)
    dA_theta, dA_psi = A_partials(alpha)
    F = np.zeros((N_STATE, N_STATE))
    F[0, 3] = F[1, 4] = F[2, 5] = 1.0
    # d(D^T a)/d alpha_k = (dD/d alpha_k)^T a
    F[VEL, ATT] = np.column_stack((dD[0].T @ a, dD[1].T @ a, dD[2].T @ a))
    F[VEL, BIAS_ACC] = -euler_to_D(alpha).T
    # dA/dphi = 0, so column 6 of the attitude rows stays zero
    F[ATT, 7] = dA_theta @ w
    F[ATT, 8] = dA_psi @ w
    F[ATT, BIAS_GYR] = -A_matrix(alpha)
    return F


def propagate_mean(x: np.ndarray, u0: np.ndarray, u1: np.ndarray, dt: float, g: float) -> np.ndarray:
    """Advance the state mean over one IMU interval (see the module docstring), returns (15,)."""
    ba, bg = x[BIAS_ACC], x[BIAS_GYR]
    a0x, a0y, a0z = float(u0[0]) - ba[0], float(u0[1]) - ba[1], float(u0[2]) - ba[2]
    a1x, a1y, a1z = float(u1[0]) - ba[0], float(u1[1]) - ba[1], float(u1[2]) - ba[2]
    h = 0.5 * dt
    wx = (float(u0[3]) + float(u1[3])) * 0.5 - bg[0]
    wy = (float(u0[4]) + float(u1[4])) * 0.5 - bg[1]
    wz = (float(u0[5]) + float(u1[5])) * 0.5 - bg[2]
    D0 = euler_to_D(x[ATT])
    D_half = rotvec_to_frame_rotation(wx * h, wy * h, wz * h)
    D_mid = D_half @ D0
    D1 = D_half @ D_mid
    # Simpson's rule on D^T a over the interval (the rotations are exact for the midpoint rate).
    acc = (D0.T @ np.array([a0x, a0y, a0z])
           + 4.0 * (D_mid.T @ np.array([(a0x + a1x) * 0.5, (a0y + a1y) * 0.5, (a0z + a1z) * 0.5]))
           + D1.T @ np.array([a1x, a1y, a1z])) / 6.0
    acc[2] -= g
    out = x.copy()
    v0 = x[VEL]
    v1 = v0 + acc * dt
    out[VEL] = v1
    out[POS] = x[POS] + (v0 + v1) * h
    out[ATT] = D_to_euler(D1)
    # keep the Euler angles continuous with the previous ones (no 2 pi jumps in phi, psi)
    for k in (6, 8):
        d = out[k] - x[k]
        if d > math.pi:
            out[k] -= 2.0 * math.pi
        elif d < -math.pi:
            out[k] += 2.0 * math.pi
    return out


def process_noise_c(x: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``Qc = G(x) Q G(x)^T`` (15, 15) for the diagonal 12x12 PSD ``Q`` of seed (8)."""
    Gm = G_matrix(x)
    return Gm @ Q @ Gm.T


def discretize(F: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Qd)`` for one interval ``dt`` (module docstring): Phi (15, 15), Qd (15, 15)."""
    Fdt = F * dt
    Phi = np.eye(N_STATE) + Fdt + (Fdt @ Fdt) * 0.5
    Qd = (Phi @ Qc @ Phi.T + Qc) * (0.5 * dt)
    return Phi, Qd


def h_marker(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray) -> np.ndarray:
    """Seed (9): ``h^i(x) = D^{C/B} (D(alpha) (r_G^{i/G} - r_G^{B/G}) - r_B^{C/B})``, shape (3,)."""
    return D_CB @ (euler_to_D(x[ATT]) @ (r_G_iG - x[POS]) - r_B_CB)


def H_marker(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """``H^i = dh^i/dx`` of seed (9), shape (3, 15); nonzero in the position and attitude blocks."""
    alpha = x[ATT]
    d = r_G_iG - x[POS]
    dD = euler_partials(alpha)
    H = np.zeros((3, N_STATE))
    H[:, POS] = -D_CB @ euler_to_D(alpha)
    H[:, ATT] = D_CB @ np.column_stack((dD[0] @ d, dD[1] @ d, dD[2] @ d))
    return H
