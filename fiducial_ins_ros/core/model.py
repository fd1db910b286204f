"""The seed's process model (1)-(8) and measurement model (9), with their Jacobians: each written
once, as plain Python that numba compiles (:mod:`.jit`) and the no-numba path runs as it is.

Shapes: x (15,), u = [a_meas, omega_meas] (6,) in body coordinates, w (12,).

Discretisation (documented once, here):

* Mean: between two IMU samples u0 (at t0) and u1 (at t1 = t0 + dt) the readings are taken to vary
  linearly (first-order hold). The attitude advances by the exact frame rotation for the midpoint
  rate, ``D1 = exp(-[omega_mid dt x]) D0`` (from d/dt D = -[omega x] D, equivalent to (1)); the
  velocity by Simpson's rule on ``D^T a``; the position by the trapezoid rule. Local error
  O(dt^3), global O(dt^2). Integrating D rather than (1) itself keeps the mean free of
  A(alpha)'s 1/cos(theta) except in the covariance.
* Covariance: ``Phi = I + F dt + F^2 dt^2 / 2`` with F = df/dx at the start of the interval and the
  midpoint inputs (local error O(dt^3)); ``Qd = (Phi Qc Phi^T + Qc) dt / 2`` with
  ``Qc = G Q G^T``: the trapezoid rule on Van Loan's integral, equal to its series
  ``Qc dt + (F Qc + Qc F^T) dt^2 / 2`` up to O(dt^3). G is block diagonal and each 3-block of Q
  a multiple of I, so Qc is ``q_a D^T D = q_a I`` on the velocity, ``q_g A A^T`` on the
  attitude and ``q I`` on the biases (:func:`half_process_noise`).
"""
from __future__ import annotations

import math

import numpy as np

from .jit import compiled
from .rotations import (A_entries, A_partial_entries, euler_and_partial_entries, euler_entries,
                        euler_from_entries, frame_rotation_entries)
from .state import ATT, BIAS_ACC, BIAS_GYR, N_STATE, POS, VEL


def gravity_G(g: float) -> np.ndarray:
    """``g_G = -g e3`` (seed 5), in ground coordinates [m/s^2]."""
    return np.array([0.0, 0.0, -g])


#: Near theta = +-90 deg, A(alpha) of seed (1) grows as 1/cos(theta). The covariance propagation
#: (F, Qc) uses cos(theta) clamped to at least this magnitude (theta within 2.6 deg of 90), so P
#: stays finite and large there instead of overflowing; the mean never uses A (see above).
SINGULARITY_COS = 0.045


def clamped_cos(theta: float) -> float:
    c = math.cos(theta)
    return c if abs(c) >= SINGULARITY_COS else math.copysign(SINGULARITY_COS, c)


def _put_block(M, rows, cols, e, sign):
    """``M[rows, cols] = sign * e`` for a 3x3 block ``e`` given as 9 row-major floats."""
    for r in range(3):
        for c in range(3):
            M[rows.start + r, cols.start + c] = sign * e[3 * r + c]


def _put_columns(M, rows, cols, c0, c1, c2):
    """``M[rows, cols] = [c0 c1 c2]``: a 3x3 block given by its three columns."""
    for r in range(3):
        M[rows.start + r, cols.start] = c0[r]
        M[rows.start + r, cols.start + 1] = c1[r]
        M[rows.start + r, cols.start + 2] = c2[r]


def _times(e, a0, a1, a2):
    """``E a`` for E given as 9 row-major floats."""
    return (e[0] * a0 + e[1] * a1 + e[2] * a2, e[3] * a0 + e[4] * a1 + e[5] * a2,
            e[6] * a0 + e[7] * a1 + e[8] * a2)


def _T_times(e, a0, a1, a2):
    """``E^T a`` for E given as 9 row-major floats."""
    return (e[0] * a0 + e[3] * a1 + e[6] * a2, e[1] * a0 + e[4] * a1 + e[7] * a2,
            e[2] * a0 + e[5] * a1 + e[8] * a2)


def fill_F(F, x, u):
    """Write ``F = df/dx`` of seed (8) at (x, u) into the zeroed (15, 15) array ``F``.

    ``dr/dv = I``; ``dv/dalpha_k = (dD/dalpha_k)^T a``, ``dv/dbeta_a = -D^T``;
    ``dalpha/dalpha_k = (dA/dalpha_k) w``, ``dalpha/dbeta_g = -A``; with the bias-corrected
    readings ``a = a_meas - beta_a``, ``w = omega_meas - beta_g`` and cos(theta) clamped
    (:data:`SINGULARITY_COS`). test/core/test_model.py checks it against central differences
    of the drift f(x, u) of (8) written out there.
    """
    phi, theta, psi = x[ATT.start], x[ATT.start + 1], x[ATT.start + 2]
    ba, bg = BIAS_ACC.start, BIAS_GYR.start
    a0, a1, a2 = u[0] - x[ba], u[1] - x[ba + 1], u[2] - x[ba + 2]
    w0, w1, w2 = u[3] - x[bg], u[4] - x[bg + 1], u[5] - x[bg + 2]
    D, D_phi, D_theta, D_psi = euler_and_partial_entries(phi, theta, psi)
    ct = clamped_cos(theta)
    A = A_entries(theta, psi, ct)
    A_theta, A_psi = A_partial_entries(theta, psi, ct)
    for i in range(3):
        F[POS.start + i, VEL.start + i] = 1.0
    _put_columns(F, VEL, ATT, _T_times(D_phi, a0, a1, a2), _T_times(D_theta, a0, a1, a2),
                 _T_times(D_psi, a0, a1, a2))
    _put_block(F, VEL, BIAS_ACC, (D[0], D[3], D[6], D[1], D[4], D[7], D[2], D[5], D[8]), -1.0)
    zero = (0.0, 0.0, 0.0)
    _put_columns(F, ATT, ATT, zero, _times(A_theta, w0, w1, w2), _times(A_psi, w0, w1, w2))
    _put_block(F, ATT, BIAS_GYR, A, -1.0)
    return F


def F_matrix(x: np.ndarray, u) -> np.ndarray:
    """``F = df/dx`` of seed (8) at (x, u), shape (15, 15) (:func:`fill_F`)."""
    return _fill_F(np.zeros((N_STATE, N_STATE)), np.ascontiguousarray(x, dtype=float),
                   tuple(float(v) for v in u))


def transition_matrix(F: np.ndarray, dt: float) -> np.ndarray:
    """``Phi = I + F dt + F^2 dt^2 / 2`` (15, 15) (module docstring)."""
    Fdt = F * dt
    Phi = Fdt @ Fdt
    Phi *= 0.5
    Phi += Fdt
    for i in range(Phi.shape[0]):
        Phi[i, i] += 1.0
    return Phi


def _mul(E, D) -> tuple[float, ...]:
    """Product of two 3x3 matrices stored row-major as 9-tuples."""
    e0, e1, e2, e3, e4, e5, e6, e7, e8 = E
    d0, d1, d2, d3, d4, d5, d6, d7, d8 = D
    return (e0 * d0 + e1 * d3 + e2 * d6, e0 * d1 + e1 * d4 + e2 * d7, e0 * d2 + e1 * d5 + e2 * d8,
            e3 * d0 + e4 * d3 + e5 * d6, e3 * d1 + e4 * d4 + e5 * d7, e3 * d2 + e4 * d5 + e5 * d8,
            e6 * d0 + e7 * d3 + e8 * d6, e6 * d1 + e7 * d4 + e8 * d7, e6 * d2 + e7 * d5 + e8 * d8)


def _continuous(a: float, previous: float) -> float:
    """``a`` shifted by 2 pi to lie within pi of ``previous``."""
    if a - previous > math.pi:
        return a - 2.0 * math.pi
    if a - previous < -math.pi:
        return a + 2.0 * math.pi
    return a


def propagate(x, u0, u1, dt: float, g: float) -> tuple[float, ...]:
    """Position, velocity and Euler angles (9 floats) after one interval (module docstring);
    phi and psi kept continuous with the previous ones."""
    ba, bg = BIAS_ACC.start, BIAS_GYR.start
    a0x, a0y, a0z = u0[0] - x[ba], u0[1] - x[ba + 1], u0[2] - x[ba + 2]
    a1x, a1y, a1z = u1[0] - x[ba], u1[1] - x[ba + 1], u1[2] - x[ba + 2]
    h = 0.5 * dt
    wx = (u0[3] + u1[3]) * 0.5 - x[bg]
    wy = (u0[4] + u1[4]) * 0.5 - x[bg + 1]
    wz = (u0[5] + u1[5]) * 0.5 - x[bg + 2]
    phi0, psi0 = x[ATT.start], x[ATT.start + 2]
    D0 = euler_entries(phi0, x[ATT.start + 1], psi0)
    E = frame_rotation_entries(wx * h, wy * h, wz * h)
    D_mid = _mul(E, D0)
    D1 = _mul(E, D_mid)
    s0 = _T_times(D0, a0x, a0y, a0z)
    sm = _T_times(D_mid, (a0x + a1x) * 0.5, (a0y + a1y) * 0.5, (a0z + a1z) * 0.5)
    s1 = _T_times(D1, a1x, a1y, a1z)
    k = dt / 6.0
    v = VEL.start
    vx0, vy0, vz0 = x[v], x[v + 1], x[v + 2]
    vx1 = vx0 + (s0[0] + 4.0 * sm[0] + s1[0]) * k
    vy1 = vy0 + (s0[1] + 4.0 * sm[1] + s1[1]) * k
    vz1 = vz0 + ((s0[2] + 4.0 * sm[2] + s1[2]) * k - g * dt)
    phi, theta, psi = euler_from_entries(D1)
    p = POS.start
    return (x[p] + (vx0 + vx1) * h, x[p + 1] + (vy0 + vy1) * h, x[p + 2] + (vz0 + vz1) * h,
            vx1, vy1, vz1, _continuous(phi, phi0), theta, _continuous(psi, psi0))


def propagate_mean(x: np.ndarray, u0, u1, dt: float, g: float) -> np.ndarray:
    """The state mean (15,) after one IMU interval (:func:`propagate`); u0, u1: body-frame
    readings [a_meas, omega_meas] (6,) at the start and end of the interval."""
    out = np.array(x, float)
    out[POS.start:ATT.stop] = _propagate(out, tuple(float(v) for v in u0), tuple(float(v) for v in u1), dt, g)
    return out


def half_process_noise(Qc_const: np.ndarray, x, q_gyr: float, dt: float) -> np.ndarray:
    """``Qc dt / 2`` (15, 15), ``Qc = G Q G^T`` of seed (8) (module docstring): ``Qc_const``
    holds the state-independent blocks, the attitude block is ``q_gyr A A^T`` at x."""
    Qh = Qc_const * (0.5 * dt)
    theta = x[ATT.start + 1]
    A = A_entries(theta, x[ATT.start + 2], clamped_cos(theta))
    k = q_gyr * 0.5 * dt
    for r in range(3):
        for c in range(3):
            Qh[ATT.start + r, ATT.start + c] = k * (A[3 * r] * A[3 * c] + A[3 * r + 1] * A[3 * c + 1]
                                                    + A[3 * r + 2] * A[3 * c + 2])
    return Qh


def fill_markers(x, r_G, D_CB, c_C, rows, h, H):
    """Seed (9) and its Jacobian for the markers ``rows`` of ``r_G`` (q, 3): marker ``rows[i]``
    into ``h[i]`` (3,) and ``H[3i:3i+3]`` (3, 15), H's other columns zeroed.

    ``h^i = D^{C/B} (D (r_G^{i/G} - r_G^{B/G})) - c_C`` with ``c_C = D^{C/B} r_B^{C/B}``;
    ``H^i = dh^i/dx`` is ``-D^{C/B} D`` in the position block and
    ``D^{C/B} (dD/d alpha_k) (r_G^{i/G} - r_G^{B/G})`` in column k of the attitude block.
    """
    D, D_phi, D_theta, D_psi = euler_and_partial_entries(x[ATT.start], x[ATT.start + 1],
                                                         x[ATT.start + 2])
    M = np.empty((4, 3, 3))                     # D^{C/B} [D, dD/dphi, dD/dtheta, dD/dpsi]
    for k, E in enumerate((D, D_phi, D_theta, D_psi)):
        for r in range(3):
            for c in range(3):
                M[k, r, c] = D_CB[r, 0] * E[c] + D_CB[r, 1] * E[3 + c] + D_CB[r, 2] * E[6 + c]
    H[:, :] = 0.0
    p = POS.start
    for i in range(rows.shape[0]):
        j = rows[i]
        d0, d1, d2 = r_G[j, 0] - x[p], r_G[j, 1] - x[p + 1], r_G[j, 2] - x[p + 2]
        for r in range(3):
            h[i, r] = M[0, r, 0] * d0 + M[0, r, 1] * d1 + M[0, r, 2] * d2 - c_C[r]
            for c in range(3):
                H[3 * i + r, p + c] = -M[0, r, c]
                H[3 * i + r, ATT.start + c] = (M[1 + c, r, 0] * d0 + M[1 + c, r, 1] * d1
                                               + M[1 + c, r, 2] * d2)


def linearize_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray,
                      c_C: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seed (9) and its Jacobian for q markers at once: ``(h (q, 3), H (3q, 15))``
    (:func:`fill_markers`). ``c_C = D^{C/B} r_B^{C/B}`` may be passed precomputed."""
    r_G = np.ascontiguousarray(np.asarray(r_G_iG, dtype=float).reshape(-1, 3))
    q = r_G.shape[0]
    D_CB = np.ascontiguousarray(D_CB, dtype=float)
    c = D_CB @ np.asarray(r_B_CB, float) if c_C is None else np.asarray(c_C, float)
    h, H = np.empty((q, 3)), np.empty((3 * q, N_STATE))
    _fill_markers(np.ascontiguousarray(x, dtype=float), r_G, D_CB, c, np.arange(q), h, H)
    return h, H


def h_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray) -> np.ndarray:
    """Seed (9) for q markers at once: ``r_G_iG`` (q, 3) -> predicted ``r_C^{i/C}`` (q, 3)."""
    return linearize_markers(x, r_G_iG, D_CB, r_B_CB)[0]


def H_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """Stacked ``H = [H^1; ...; H^q]`` of seed (9), shape (3q, 15) (see :func:`linearize_markers`)."""
    return linearize_markers(x, r_G_iG, D_CB, np.zeros(3))[1]


_fill_F = compiled(fill_F)
_fill_markers = compiled(fill_markers)
_propagate = compiled(propagate)
