"""Attitude matrices, Euler angles 1-2-3 and quaternions, in the seed's conventions.

Conventions (MODEL.md):

* ``D_BG`` (the seed's D^{B/G}) maps G coordinates to B coordinates: ``a_B = D_BG @ a_G``.
* Elementary frame rotations D1, D2, D3 (seed, "Euler Angles" slide): written out only in the
  tests' reference (``test/core/filter_reference.py``), which checks :func:`euler_entries`.
* Euler angles 1-2-3 ``alpha = [phi, theta, psi]`` with ``D(alpha) = D3(psi) D2(theta) D1(phi)``.
  ``D(alpha).T`` equals scipy's ``Rotation.from_euler('XYZ', alpha).as_matrix()``. This is *not*
  the ROS roll-pitch-yaw (3-2-1) convention.
* Quaternions are ``(x, y, z, w)`` and, as in geometry_msgs, rotate child-frame vectors into the
  parent frame: the body attitude is published as ``quat_from_matrix(D(alpha).T)``.

Everything here is scalar ``math``, so that numba compiles the same functions the plain path
runs (:mod:`.jit`).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "euler_entries", "euler_and_partial_entries", "frame_rotation_entries",
    "euler_to_D", "euler_partials", "A_entries", "A_partial_entries", "A_matrix",
    "euler_from_entries", "D_to_euler", "skew", "rotvec_to_frame_rotation", "quat_from_matrix", "matrix_from_quat",
    "wrap_angle", "euler_to_quat_xyzw", "quat_xyzw_to_euler", "rotvec_G_from_euler_entries",
    "rotvec_G_from_euler_jacobian",
]


def euler_entries(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """The 9 entries of ``D(alpha) = D3(psi) D2(theta) D1(phi)``, row-major: the one place D is
    written out (everything else, compiled or not, calls this or :func:`euler_and_partial_entries`)."""
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return (cp * ct, cp * st * sf + sp * cf, -cp * st * cf + sp * sf,
            -sp * ct, -sp * st * sf + cp * cf, sp * st * cf + cp * sf,
            st, -ct * sf, ct * cf)


def euler_and_partial_entries(phi: float, theta: float, psi: float
                              ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...],
                                         tuple[float, ...]]:
    """``(D, dD/dphi, dD/dtheta, dD/dpsi)`` of :func:`euler_entries`, each 9 floats row-major.

    ``dD/dphi = D3 D2 dD1/dphi`` has the columns ``[0, -D[:, 2], D[:, 1]]`` and
    ``dD/dpsi = dD3/dpsi D2 D1`` the rows ``[D[1]; -D[0]; 0]``; only dD/dtheta needs its own
    entries.
    """
    d = euler_entries(phi, theta, psi)
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    d_phi = (0.0, -d[2], d[1], 0.0, -d[5], d[4], 0.0, -d[8], d[7])
    d_theta = (-cp * st, cp * ct * sf, -cp * ct * cf, sp * st, -sp * ct * sf, sp * ct * cf,
               ct, st * sf, -st * cf)
    d_psi = (d[3], d[4], d[5], -d[0], -d[1], -d[2], 0.0, 0.0, 0.0)
    return d, d_phi, d_theta, d_psi


def euler_to_D(alpha) -> np.ndarray:
    """``D(alpha) = D3(psi) D2(theta) D1(phi)``, shape (3, 3): maps G to B coordinates."""
    return np.array(euler_entries(float(alpha[0]), float(alpha[1]), float(alpha[2]))).reshape(3, 3)


def euler_partials(alpha) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(dD/dphi, dD/dtheta, dD/dpsi)``, each (3, 3), for ``D = euler_to_D(alpha)``."""
    _, d_phi, d_theta, d_psi = euler_and_partial_entries(float(alpha[0]), float(alpha[1]),
                                                         float(alpha[2]))
    return (np.array(d_phi).reshape(3, 3), np.array(d_theta).reshape(3, 3),
            np.array(d_psi).reshape(3, 3))


def A_entries(theta: float, psi: float, cos_theta: float) -> tuple[float, ...]:
    """The 9 entries (row-major) of ``A(alpha)`` of seed (1), ``alpha_dot = A omega_B^{B/G}``,
    with ``cos(theta)`` passed in (the covariance propagation clamps it near the singularity,
    :func:`.model.clamped_cos`)."""
    sp, cp = math.sin(psi), math.cos(psi)
    ict = 1.0 / cos_theta
    tt = math.sin(theta) * ict
    return (cp * ict, -sp * ict, 0.0, sp, cp, 0.0, -cp * tt, sp * tt, 1.0)


def A_partial_entries(theta: float, psi: float, cos_theta: float
                      ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(dA/dtheta, dA/dpsi)`` of :func:`A_entries`, 9 floats each (``dA/dphi`` is zero)."""
    sp, cp = math.sin(psi), math.cos(psi)
    ict = 1.0 / cos_theta
    tt = math.sin(theta) * ict
    ict2 = ict * ict
    d_theta = (cp * tt * ict, -sp * tt * ict, 0.0, 0.0, 0.0, 0.0, -cp * ict2, sp * ict2, 0.0)
    d_psi = (-sp * ict, -cp * ict, 0.0, cp, -sp, 0.0, sp * tt, cp * tt, 0.0)
    return d_theta, d_psi


def A_matrix(alpha) -> np.ndarray:
    """Seed (1): ``alpha_dot = A(alpha) omega_B^{B/G}``, shape (3, 3). Singular at theta = +-90 deg."""
    theta = float(alpha[1])
    return np.array(A_entries(theta, float(alpha[2]), math.cos(theta))).reshape(3, 3)


def wrap_angle(a):
    """Wrap an angle (a float or an array of them) to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def euler_from_entries(d) -> tuple[float, float, float]:
    """Euler 1-2-3 angles ``(phi, theta, psi)`` of the 9 row-major entries ``d`` of a D, theta in
    [-pi/2, pi/2]: the inverse of :func:`euler_entries`.

    At the singularity (|theta| = 90 deg) phi and psi are not separable; psi is then set to 0
    and phi carries the whole rotation about the common axis.
    """
    s_theta = max(-1.0, min(1.0, d[6]))
    theta = math.asin(s_theta)
    if abs(s_theta) < 1.0 - 1e-12:
        return math.atan2(-d[7], d[8]), theta, math.atan2(-d[3], d[0])
    return math.atan2(d[5], d[4]), theta, 0.0      # gimbal lock: d[4], d[5] hold the sum


def D_to_euler(D) -> np.ndarray:
    """Inverse of :func:`euler_to_D`: Euler 1-2-3 angles (3,) (:func:`euler_from_entries`)."""
    return np.array(euler_from_entries([float(v) for row in D for v in row]))


def skew(v) -> np.ndarray:
    """``[v x]``, shape (3, 3), such that ``skew(a) @ b == cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def frame_rotation_entries(phi_x: float, phi_y: float, phi_z: float) -> tuple[float, ...]:
    """``exp(-[phi x])`` as 9 floats, row-major: the frame rotation after turning by the rotation
    vector ``phi`` [rad].

    From ``d/dt D = -[omega x] D``: for a constant body rate over ``dt``,
    ``D(t + dt) = exp(-[omega dt x]) D(t)``. Rodrigues' formula, with its series near zero.
    """
    th2 = phi_x * phi_x + phi_y * phi_y + phi_z * phi_z
    if th2 < 1e-10:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # exp(-K) = I - a K + b K^2 with K = [phi x]
    xx, yy, zz = phi_x * phi_x, phi_y * phi_y, phi_z * phi_z
    xy, xz, yz = phi_x * phi_y, phi_x * phi_z, phi_y * phi_z
    return (1.0 - b * (yy + zz), a * phi_z + b * xy, -a * phi_y + b * xz,
            -a * phi_z + b * xy, 1.0 - b * (xx + zz), a * phi_x + b * yz,
            a * phi_y + b * xz, -a * phi_x + b * yz, 1.0 - b * (xx + yy))


def rotvec_to_frame_rotation(phi_x: float, phi_y: float, phi_z: float) -> np.ndarray:
    """:func:`frame_rotation_entries` as a (3, 3) array."""
    return np.array(frame_rotation_entries(phi_x, phi_y, phi_z)).reshape(3, 3)


def rotvec_to_matrix(phi) -> np.ndarray:
    """``exp([phi x])`` (3, 3): the rotation by the rotation vector ``phi`` [rad] (the transpose
    of :func:`rotvec_to_frame_rotation`)."""
    return rotvec_to_frame_rotation(float(phi[0]), float(phi[1]), float(phi[2])).T


def quat_from_matrix(R) -> np.ndarray:
    """Quaternion (x, y, z, w), w >= 0, of the rotation matrix ``R`` (which rotates vectors).

    Shepperd's method: picks the largest of the four squared components for stability.
    """
    m00, m01, m02 = float(R[0][0]), float(R[0][1]), float(R[0][2])
    m10, m11, m12 = float(R[1][0]), float(R[1][1]), float(R[1][2])
    m20, m21, m22 = float(R[2][0]), float(R[2][1]), float(R[2][2])
    tr = m00 + m11 + m22
    if tr > max(m00, m11, m22):
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= math.sqrt(float(q @ q))
    return -q if w < 0.0 else q


def matrix_from_quat(q_xyzw) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); normalises it first.

    Raises ``ValueError`` for a zero or non-finite quaternion.
    """
    x, y, z, w = (float(c) for c in q_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q_xyzw)} is zero or not finite")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def euler_to_quat_xyzw(alpha) -> np.ndarray:
    """Body attitude as a geometry_msgs quaternion: ``quat(D(alpha).T)`` (body -> ground)."""
    return quat_from_matrix(euler_to_D(alpha).T)


def quat_xyzw_to_euler(q_xyzw) -> np.ndarray:
    """Inverse of :func:`euler_to_quat_xyzw`."""
    return D_to_euler(matrix_from_quat(q_xyzw).T)


def rotvec_G_from_euler_entries(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """The 9 row-major entries of ``d(theta_G)/d(alpha)``: small Euler-angle changes as a
    rotation vector in G, the one place it is written (compiled or not).

    geometry_msgs covariances of an orientation are those of a small rotation about the parent
    (G) frame's fixed axes: ``R_GB' = exp([d theta_G x]) R_GB`` with ``R_GB = D(alpha)^T``. For
    1-2-3 angles ``D = D3 D2 D1``, so the columns are the three rotation axes in G: ``e_1``,
    ``D1^T e_2 = (0, cos phi, sin phi)`` and ``(D2 D1)^T e_3``, the third row of D. It equals
    ``D(alpha)^T A(alpha)^-1`` of seed (1) and is singular where A is (theta = +-90 deg)."""
    d20, d21, d22 = euler_entries(phi, theta, psi)[6:9]
    cf, sf = math.cos(phi), math.sin(phi)
    return (1.0, 0.0, d20,
            0.0, cf, d21,
            0.0, sf, d22)


def rotvec_G_from_euler_jacobian(alpha) -> np.ndarray:
    """:func:`rotvec_G_from_euler_entries` as a (3, 3) array."""
    return np.array(rotvec_G_from_euler_entries(float(alpha[0]), float(alpha[1]),
                                                float(alpha[2]))).reshape(3, 3)
