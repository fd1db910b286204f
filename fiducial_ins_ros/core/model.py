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

from .rotations import (A_matrix, euler_entries, euler_to_D,
                        frame_rotation_entries)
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


#: Near theta = +-90 deg, A(alpha) of seed (1) grows as 1/cos(theta). The covariance propagation
#: (F, Qc) uses cos(theta) clamped to at least this magnitude (theta within 2.6 deg of 90), so P
#: stays finite and large there instead of overflowing; the mean never uses A (see above).
SINGULARITY_COS = 0.045


def clamped_cos(theta: float) -> float:
    c = math.cos(theta)
    return c if abs(c) >= SINGULARITY_COS else math.copysign(SINGULARITY_COS, c)


# F's constant part (dr/dv = I) and the flat indices of its state-dependent entries, in the
# order F_matrix computes them: dv/dalpha (rows 3-5, cols 6-8), dv/dbeta_a (cols 9-11),
# dalpha/d(theta, psi) (rows 6-8, cols 7-8), dalpha/dbeta_g (rows 6-8, cols 12-14).
_F_CONST = np.zeros((N_STATE, N_STATE))
_F_CONST[POS, VEL] = np.eye(3)
_F_IDX = np.array(
    [r * N_STATE + c for r in range(3, 6) for c in range(6, 9)]
    + [r * N_STATE + c for r in range(3, 6) for c in range(9, 12)]
    + [r * N_STATE + c for r in range(6, 9) for c in range(7, 9)]
    + [r * N_STATE + c for r in range(6, 9) for c in range(12, 15)])


def F_matrix(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``F = df/dx`` of seed (8) at (x, u), analytic, shape (15, 15).

    Written out in scalars: this runs at every IMU sample, where numpy's per-call cost on
    3x3 blocks would dominate. The entries are the products of :func:`.rotations.euler_partials`
    and :func:`.rotations.A_partials` with the bias-corrected readings; the finite-difference
    test checks them.
    """
    xs = x.tolist() if isinstance(x, np.ndarray) else x
    us = u.tolist() if isinstance(u, np.ndarray) else u
    F = _F_CONST.copy()
    F.put(_F_IDX, _f_entries(xs, us))
    return F


def _f_entries(xs, us) -> tuple[float, ...]:
    """The 33 state-dependent entries of F in ``_F_IDX`` order (plain scalars: also compiled
    by :mod:`.predict_kernel`)."""
    phi, theta, psi = xs[6], xs[7], xs[8]
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    ax, ay, az = us[0] - xs[9], us[1] - xs[10], us[2] - xs[11]
    wx, wy = us[3] - xs[12], us[4] - xs[13]
    # D = D3 D2 D1 entries (row-major)
    d00, d01, d02 = cp * ct, cp * st * sf + sp * cf, -cp * st * cf + sp * sf
    d10, d11, d12 = -sp * ct, -sp * st * sf + cp * cf, sp * st * cf + cp * sf
    d20, d21, d22 = st, -ct * sf, ct * cf
    # columns of d(D^T a)/d alpha = (dD/d alpha_k)^T a
    # dD/dphi = D3 D2 dD1/dphi: columns [0, -D[:, 2], D[:, 1]]
    p01, p02 = -d02, d01
    p11, p12 = -d12, d11
    p21, p22 = -d22, d21
    c_phi = (0.0, p01 * ax + p11 * ay + p21 * az, p02 * ax + p12 * ay + p22 * az)
    t00, t01, t02 = -cp * st, cp * ct * sf, -cp * ct * cf
    t10, t11, t12 = sp * st, -sp * ct * sf, sp * ct * cf
    t20, t21, t22 = ct, st * sf, -st * cf
    c_theta = (t00 * ax + t10 * ay + t20 * az, t01 * ax + t11 * ay + t21 * az,
               t02 * ax + t12 * ay + t22 * az)
    # dD/dpsi = [row1; -row0; 0] of D
    c_psi = (d10 * ax - d00 * ay, d11 * ax - d01 * ay, d12 * ax - d02 * ay)
    ict = 1.0 / clamped_cos(theta)
    tt = st * ict
    ict2 = ict * ict
    # A(alpha) of seed (1) and its partials applied to w
    a00, a01 = cp * ict, -sp * ict
    a20, a21 = -cp * tt, sp * tt
    dth = ((cp * wx - sp * wy) * st * ict2, 0.0, (-cp * wx + sp * wy) * ict2)
    dps = ((-sp * wx - cp * wy) * ict, cp * wx - sp * wy, (sp * wx + cp * wy) * tt)
    return (
        c_phi[0], c_theta[0], c_psi[0], c_phi[1], c_theta[1], c_psi[1], c_phi[2], c_theta[2], c_psi[2],
        -d00, -d10, -d20, -d01, -d11, -d21, -d02, -d12, -d22,
        dth[0], dps[0], dth[1], dps[1], dth[2], dps[2],
        -a00, -a01, -0.0, -sp, -cp, -0.0, -a20, -a21, -1.0,
    )


def _mul(E: tuple[float, ...], D: tuple[float, ...]) -> tuple[float, ...]:
    """Product of two 3x3 matrices stored row-major as 9-tuples."""
    e0, e1, e2, e3, e4, e5, e6, e7, e8 = E
    d0, d1, d2, d3, d4, d5, d6, d7, d8 = D
    return (e0 * d0 + e1 * d3 + e2 * d6, e0 * d1 + e1 * d4 + e2 * d7, e0 * d2 + e1 * d5 + e2 * d8,
            e3 * d0 + e4 * d3 + e5 * d6, e3 * d1 + e4 * d4 + e5 * d7, e3 * d2 + e4 * d5 + e5 * d8,
            e6 * d0 + e7 * d3 + e8 * d6, e6 * d1 + e7 * d4 + e8 * d7, e6 * d2 + e7 * d5 + e8 * d8)


def _DT_times(D: tuple[float, ...], x: float, y: float, z: float) -> tuple[float, float, float]:
    return (D[0] * x + D[3] * y + D[6] * z, D[1] * x + D[4] * y + D[7] * z,
            D[2] * x + D[5] * y + D[8] * z)


def propagate_mean(x: np.ndarray, u0: np.ndarray, u1: np.ndarray, dt: float, g: float) -> np.ndarray:
    """Advance the state mean over one IMU interval (see the module docstring), returns (15,).

    u0, u1: body-frame readings [a_meas, omega_meas] (6,) at the start and end of the interval
    (arrays or sequences of floats).
    """
    xs = x.tolist()
    u0 = u0.tolist() if isinstance(u0, np.ndarray) else u0
    u1 = u1.tolist() if isinstance(u1, np.ndarray) else u1
    xs[0:9] = _propagate(xs, u0, u1, dt, g)
    return np.array(xs)


def _propagate(xs, u0, u1, dt: float, g: float) -> tuple[float, ...]:
    """Position, velocity and Euler angles (9 floats) after one interval: the body of
    :func:`propagate_mean` (plain scalars: also compiled by :mod:`.predict_kernel`)."""
    bax, bay, baz = xs[9], xs[10], xs[11]
    a0x, a0y, a0z = u0[0] - bax, u0[1] - bay, u0[2] - baz
    a1x, a1y, a1z = u1[0] - bax, u1[1] - bay, u1[2] - baz
    h = 0.5 * dt
    wx = (u0[3] + u1[3]) * 0.5 - xs[12]
    wy = (u0[4] + u1[4]) * 0.5 - xs[13]
    wz = (u0[5] + u1[5]) * 0.5 - xs[14]
    phi0, psi0 = xs[6], xs[8]
    D0 = euler_entries(phi0, xs[7], psi0)
    E = frame_rotation_entries(wx * h, wy * h, wz * h)
    D_mid = _mul(E, D0)
    D1 = _mul(E, D_mid)
    # Simpson's rule on D^T a (the rotations are exact for the midpoint rate).
    s0 = _DT_times(D0, a0x, a0y, a0z)
    sm = _DT_times(D_mid, (a0x + a1x) * 0.5, (a0y + a1y) * 0.5, (a0z + a1z) * 0.5)
    s1 = _DT_times(D1, a1x, a1y, a1z)
    k = dt / 6.0
    vx0, vy0, vz0 = xs[3], xs[4], xs[5]
    vx1 = vx0 + (s0[0] + 4.0 * sm[0] + s1[0]) * k
    vy1 = vy0 + (s0[1] + 4.0 * sm[1] + s1[1]) * k
    vz1 = vz0 + ((s0[2] + 4.0 * sm[2] + s1[2]) * k - g * dt)
    # Euler angles of D1 (rotations.D_to_euler, inlined), kept continuous with the previous ones
    st = max(-1.0, min(1.0, D1[6]))
    theta = math.asin(st)
    if abs(st) < 1.0 - 1e-12:
        phi = math.atan2(-D1[7], D1[8])
        psi = math.atan2(-D1[3], D1[0])
    else:
        phi, psi = math.atan2(D1[5], D1[4]), 0.0
    if phi - phi0 > math.pi:
        phi -= 2.0 * math.pi
    elif phi - phi0 < -math.pi:
        phi += 2.0 * math.pi
    if psi - psi0 > math.pi:
        psi -= 2.0 * math.pi
    elif psi - psi0 < -math.pi:
        psi += 2.0 * math.pi
    return (xs[0] + (vx0 + vx1) * h, xs[1] + (vy0 + vy1) * h, xs[2] + (vz0 + vz1) * h,
            vx1, vy1, vz1, phi, theta, psi)


def attitude_noise_entries(theta: float, k: float) -> tuple[float, ...]:
    """``k A A^T`` (9 floats, row major) for A of seed (1) at pitch ``theta``:
    ``[[1/ct^2, 0, -tt/ct], [0, 1, 0], [-tt/ct, 0, 1 + tt^2]]`` (ct clamped at the singularity)."""
    ict = 1.0 / clamped_cos(theta)
    tt = math.sin(theta) * ict
    a02 = -tt * ict * k
    return (ict * ict * k, 0.0, a02, 0.0, k, 0.0, a02, 0.0, (tt * tt + 1.0) * k)


def process_noise_c(x: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``Qc = G(x) Q G(x)^T`` (15, 15) for the 12x12 PSD ``Q`` of seed (8)."""
    Gm = G_matrix(x)
    return Gm @ Q @ Gm.T


def discretize(F: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Qd)`` for one interval ``dt`` (module docstring): Phi (15, 15), Qd (15, 15)."""
    Fdt = F * dt
    Phi = np.eye(N_STATE) + Fdt + (Fdt @ Fdt) * 0.5
    Qd = (Phi @ Qc @ Phi.T + Qc) * (0.5 * dt)
    return Phi, Qd


def transition_matrix(F: np.ndarray, dt: float) -> np.ndarray:
    """``Phi = I + F dt + F^2 dt^2 / 2`` (15, 15)."""
    Fdt = F * dt
    Phi = Fdt @ Fdt
    Phi *= 0.5
    Phi += Fdt
    Phi.flat[::N_STATE + 1] += 1.0
    return Phi


def marker_geometry(x: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """``D^{C/B} [D, dD/dphi, dD/dtheta, dD/dpsi]`` (3, 12), shared by all markers of an image.

    The same entries as :func:`.rotations.euler_to_D` and :func:`.rotations.euler_partials`,
    written out in one array construction (this runs for every image).
    """
    cf, sf, ct, st = math.cos(x[6]), math.sin(x[6]), math.cos(x[7]), math.sin(x[7])
    cp, sp = math.cos(x[8]), math.sin(x[8])
    d00, d01, d02 = cp * ct, cp * st * sf + sp * cf, -cp * st * cf + sp * sf
    d10, d11, d12 = -sp * ct, -sp * st * sf + cp * cf, sp * st * cf + cp * sf
    d20, d21, d22 = st, -ct * sf, ct * cf
    B = np.array([
        # D                dD/dphi = [0, -D2, D1]   dD/dtheta                                    dD/dpsi = [D1; -D0; 0]
        [d00, d01, d02, 0.0, -d02, d01, -cp * st, cp * ct * sf, -cp * ct * cf, d10, d11, d12],
        [d10, d11, d12, 0.0, -d12, d11, sp * st, -sp * ct * sf, sp * ct * cf, -d00, -d01, -d02],
        [d20, d21, d22, 0.0, -d22, d21, ct, st * sf, -st * cf, 0.0, 0.0, 0.0],
    ])
    return D_CB @ B


def linearize_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray,
                      c_C: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seed (9) and its Jacobian for q markers at once: ``(h (q, 3), H (3q, 15))``.

    ``h^i = D^{C/B} (D (r_G^{i/G} - r_G^{B/G}) - r_B^{C/B})``; ``H^i = dh^i/dx`` is
    ``-D^{C/B} D`` in the position block and ``D^{C/B} (dD/d alpha_k) (r_G^{i/G} - r_G^{B/G})`` in
    column k of the attitude block, zero elsewhere. ``c_C = D^{C/B} r_B^{C/B}`` may be passed
    precomputed. All four products ``M_k d_i`` come from one matrix product.
    """
    M = marker_geometry(x, D_CB)                                    # [M_0 .. M_3], (3, 12)
    d = np.asarray(r_G_iG, dtype=float).reshape(-1, 3) - x[POS]      # (q, 3)
    q = d.shape[0]
    # T[i, 3k + r] = (M_k d_i)[r]
    T = d @ M.reshape(3, 4, 3).transpose(2, 1, 0).reshape(3, 12)
    h = T[:, 0:3] - (D_CB @ r_B_CB if c_C is None else c_C)
    H = np.zeros((q, 3, N_STATE))
    H[:, :, POS] = -M[:, 0:3]
    H[:, :, ATT] = T[:, 3:12].reshape(q, 3, 3).transpose(0, 2, 1)
    return h, H.reshape(3 * q, N_STATE)


def h_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray) -> np.ndarray:
    """Seed (9) for q markers at once: ``r_G_iG`` (q, 3) -> predicted ``r_C^{i/C}`` (q, 3)."""
    return linearize_markers(x, r_G_iG, D_CB, r_B_CB)[0]


def H_markers(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """Stacked ``H = [H^1; ...; H^q]`` of seed (9), shape (3q, 15) (see :func:`linearize_markers`)."""
    return linearize_markers(x, r_G_iG, D_CB, np.zeros(3))[1]


def h_marker(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray, r_B_CB: np.ndarray) -> np.ndarray:
    """Seed (9): ``h^i(x) = D^{C/B} (D(alpha) (r_G^{i/G} - r_G^{B/G}) - r_B^{C/B})``, shape (3,)."""
    return h_markers(x, r_G_iG, D_CB, r_B_CB)[0]


def H_marker(x: np.ndarray, r_G_iG: np.ndarray, D_CB: np.ndarray) -> np.ndarray:
    """``H^i = dh^i/dx`` of seed (9) for one marker, shape (3, 15)."""
    return H_markers(x, r_G_iG, D_CB)
