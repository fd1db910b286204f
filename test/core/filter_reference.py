"""Textbook reference implementations for the filter tests (not used by the filter).

Written directly from the equations, in plain numpy with general solves and inverses, so that a
test comparing the filter against them checks the filter's re-associated, compiled forms:

* the seed's elementary frame rotations D1-D3 (``D(alpha) = D3(psi) D2(theta) D1(phi)``);
* seed (9)'s marker position h^i(x) for one marker, and the log of a rotation matrix with the
  marker-yaw residual of :mod:`.marker_yaw` for one marker;
* seed (8)'s drift f(x, u) and noise input G(x), ``Qc = G Q G^T`` and the discretisation of :mod:`.model`'s
  docstring, ``Phi = I + F dt + (F dt)^2 / 2``, ``Qd = (Phi Qc Phi^T + Qc) dt / 2``;
* the EKF update of Bar-Shalom et al. (5.2, 10.5.2): per-marker NIS gate, gain
  ``K = P H^T S^-1``, Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, the iterated EKF.
"""
from __future__ import annotations

import math

import numpy as np

from fiducial_ins_ros.core.model import F_matrix, gravity_G, linearize_markers, propagate_mean
from fiducial_ins_ros.core.measurements import MarkerObservation
from fiducial_ins_ros.core.rotations import A_matrix, euler_to_D
from fiducial_ins_ros.core.state import (ATT, BIAS_ACC, BIAS_GYR, N_NOISE, N_STATE, POS, VEL,
                                         W_ACC, W_BIAS_ACC, W_BIAS_GYR, W_GYR)


def D1(r: float) -> np.ndarray:
    """Elementary frame rotation about axis 1 by ``r`` [rad] (seed notation)."""
    c, s = math.cos(r), math.sin(r)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def D2(r: float) -> np.ndarray:
    """Elementary frame rotation about axis 2 by ``r`` [rad]."""
    c, s = math.cos(r), math.sin(r)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def D3(r: float) -> np.ndarray:
    """Elementary frame rotation about axis 3 by ``r`` [rad]."""
    c, s = math.cos(r), math.sin(r)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def h_marker(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray) -> np.ndarray:
    """Seed (9): ``h^i(x) = D^{C/B} (D(alpha) (r_G^{i/G} - r_G^{B/G}) - r_B^{C/B})``, shape (3,)."""
    return D_CB @ (euler_to_D(x[ATT]) @ (np.asarray(r_G_iG, float) - x[POS]) - r_B_CB)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """log of a rotation matrix (3,), its angle in [0, pi]."""
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sin(angle)
    if s < 1e-9:
        if angle < 1e-6:
            return 0.5 * w
        # near pi: the axis from the symmetric part
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.maximum(np.diag(B), 0.0))
        k = int(np.argmax(axis))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        return angle * axis
    return angle / (2.0 * s) * w


def yaw_residual(alpha: np.ndarray, obs: MarkerObservation, D_CB: np.ndarray) -> float:
    """``n_C . log(R_CM,meas R_CM(alpha)^T)`` [rad] of one marker (module docstring)."""
    R_pred = D_CB @ euler_to_D(alpha) @ np.asarray(obs.R_GM, float)
    phi = rotation_vector(np.asarray(obs.R_CM, float) @ R_pred.T)
    return float(R_pred[:, 2] @ phi)


def Q_c(config) -> np.ndarray:
    """Continuous-time PSD of w = [w_a, w_g, w_{beta_a}, w_{beta_g}] (seed 8), (12, 12)."""
    return np.diag(np.repeat([config.accel_noise_density, config.gyro_noise_density,
                              config.accel_bias_random_walk, config.gyro_bias_random_walk], 3) ** 2)


def drift(x: np.ndarray, u: np.ndarray, g: float) -> np.ndarray:
    """Seed (8) drift ``f(x, u)``, shape (15,): r' = v, v' = D^T (a - beta_a) + g_G,
    alpha' = A(alpha) (omega - beta_g), constant biases."""
    out = np.zeros(N_STATE)
    out[POS] = x[VEL]
    out[VEL] = euler_to_D(x[ATT]).T @ (u[0:3] - x[BIAS_ACC]) + gravity_G(g)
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


def process_noise_c(x: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``Qc = G(x) Q G(x)^T`` (15, 15) for the 12x12 PSD ``Q`` of seed (8)."""
    Gm = G_matrix(x)
    return Gm @ Q @ Gm.T


def discretize(F: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Qd)`` for one interval ``dt``: Phi (15, 15), Qd (15, 15)."""
    Fdt = F * dt
    Phi = np.eye(N_STATE) + Fdt + (Fdt @ Fdt) * 0.5
    Qd = (Phi @ Qc @ Phi.T + Qc) * (0.5 * dt)
    return Phi, Qd


def predict(x, P, u0, u1, dt, config):
    """One interval of steps (1)-(2): ``P = Phi P Phi^T + Qd``."""
    u0, u1 = np.asarray(u0, float), np.asarray(u1, float)
    F = F_matrix(x, 0.5 * (u0 + u1))
    Phi, Qd = discretize(F, process_noise_c(x, Q_c(config)), dt)
    P = Phi @ P @ Phi.T + Qd
    return propagate_mean(x, u0, u1, dt, config.gravity), 0.5 * (P + P.T)


def joseph_update(x, P, H, nu, R):
    """Textbook gain (5) and Joseph form (6) with an explicit inverse."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(N_STATE) - K @ H
    return x + K @ nu, I_KH @ P @ I_KH.T + K @ R @ K.T


def marker_update(x, P, observations, config):
    """The stacked marker update of one image with the iterated EKF (7), written out.

    Returns ``(x, P, nu (q, 3), S_jj (q, 3, 3), nis (q,), keep (q,), iterations)``."""
    Y = np.array([o.r_C_iC for o in observations], float)
    r_G = np.array([o.r_G_iG for o in observations], float)
    Rm = np.array([o.R_C for o in observations], float)
    q = len(observations)
    h, H = linearize_markers(x, r_G, config.D_CB, config.r_B_CB)
    R = np.zeros((3 * q, 3 * q))
    for j in range(q):
        R[3 * j:3 * j + 3, 3 * j:3 * j + 3] = Rm[j]
    nu = Y - h
    S = H @ P @ H.T + R
    S_jj = np.array([S[3 * j:3 * j + 3, 3 * j:3 * j + 3] for j in range(q)])
    nis = np.array([nu[j] @ np.linalg.solve(S_jj[j], nu[j]) for j in range(q)])
    keep = nis <= config.gate_nis
    if not keep.any():
        return x, P, nu, S_jj, nis, keep, 0
    rows = np.flatnonzero(np.repeat(keep, 3))
    sel = np.flatnonzero(keep)
    d_max = math.sqrt(float(np.max(np.sum(Y * Y, axis=1))))
    tol = 0.1 * math.sqrt(float(np.min(np.diagonal(Rm, axis1=1, axis2=2))))
    Rk = R[np.ix_(rows, rows)]
    x_new, P_new = joseph_update(x, P, H[rows], nu[sel].ravel(), Rk)
    x_lin, iterations = x, 1
    while iterations < config.update_max_iterations:
        da = np.abs(x_new[ATT] - x_lin[ATT]).max()
        dr = np.abs(x_new[POS] - x_lin[POS]).max()
        if not da * (dr + d_max * da) > tol:
            break
        x_lin = x_new
        h_i, H_i = linearize_markers(x_lin, r_G[sel], config.D_CB, config.r_B_CB)
        nu_i = (Y[sel] - h_i).ravel() - H_i @ (x - x_lin)
        x_new, P_new = joseph_update(x, P, H_i, nu_i, Rk)
        iterations += 1
    return x_new, P_new, nu, S_jj, nis, keep, iterations
