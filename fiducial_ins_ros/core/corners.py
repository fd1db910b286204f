"""A marker's four corners as the measurement: ``update.measurement: corners`` (issue 12).

Measurement (7) is the marker's position alone; with one marker in view it leaves yaw
unobserved. The four corners carry the marker's whole pose (8 numbers for 6 dof), so here they
are the measurement, tightly coupled: for mapped marker i (centre ``r_G^{i/G}``, attitude
``R_GM`` mapping marker to G coordinates, edge ``s``) corner k lies at
``p_G^k = r_G^{i/G} + R_GM s U_k`` (``U_k``: :data:`UNIT_CORNERS`, OpenCV's order), in the
camera at ``p_C^k = D^{C/B} (D(alpha) (p_G^k - r_G^{B/G}) - r_B^{C/B})`` (seed (9) applied to the
corner) and in the image at the undistorted normalised coordinates

``y^k = h^k(x) + n^k,   h^k(x) = (p_C^k,x / p_C^k,z,  p_C^k,y / p_C^k,z)``.

The vision gives ``y`` (the detector's corners undistorted, :mod:`..vision.measurement`) and
their covariance (the corner noise over the focal length, through the lens model). The map's
uncertainty (``map.position_sigma``, per axis) enters as ``sigma_m^2 J_m J_m^T`` with
``J_m = dh/dr_G^{i/G}``: one shift of the marker moves all four corners, so it is correlated
across them (and it depends on the state, so it is recomputed at every linearisation).

Jacobian (analytic): ``dh^k/dx = Pi_k dp_C^k/dx`` with ``Pi_k = (1/z) [[1, 0, -h_x], [0, 1, -h_y]]``
and ``dp_C^k/dx`` the Jacobian of seed (9) (:func:`.model.linearize_markers`: ``-D^{C/B} D`` on
the position, ``D^{C/B} dD/dalpha_j (p_G^k - r)`` on the attitude); ``dp_C^k/dr_G^{i/G} =
D^{C/B} D``. Checked against central differences in test/core/test_corners.py.
"""
from __future__ import annotations

import math

import numpy as np

from .measurements import UNIT_CORNERS, MarkerObservation
from .jit import compiled
from .model import fill_markers, linearize_markers
from .time_offset import point_rates
from .state import N_STATE, POS


#: Predicted corners closer to the camera plane than this [m] cannot be projected (NaN h).
MIN_DEPTH = 1e-6


def has_corners(obs: MarkerObservation) -> bool:
    """Whether the observation carries its corners for this measurement (shapes checked; also
    those of its position measurement (7), which the recovery monitor and the adaptation read
    for every accepted marker: without them it goes to (7), which rejects it by reason)."""
    return (obs.corners_n is not None and obs.corners_cov is not None and obs.R_GM is not None
            and _shape(obs.corners_n) == (4, 2) and _shape(obs.corners_cov) == (8, 8)
            and _shape(obs.R_GM) == (3, 3) and _shape(obs.r_G_iG) == (3,)
            and _shape(obs.r_C_iC) == (3,) and _shape(obs.R_C) == (3, 3)
            and obs.size is not None and obs.size > 0.0)


def _shape(a) -> tuple[int, ...]:
    """``np.shape(a)``, an array's own attribute read without the call (every marker of every
    image is checked)."""
    return a.shape if type(a) is np.ndarray else np.shape(a)


def corner_points(r_G_iG, R_GM, size):
    """The corners in G (4q, 3) of q markers, marker after marker: centres (q, 3), attitudes
    (q, 3, 3), edges (q,); ``p_G^k = r_G^{i/G} + R_GM s U_k`` (module docstring)."""
    q = r_G_iG.shape[0]
    out = np.empty((4 * q, 3))
    for i in range(q):
        for k in range(4):
            u0, u1, u2 = (size[i] * UNIT_CORNERS[k, 0], size[i] * UNIT_CORNERS[k, 1],
                          size[i] * UNIT_CORNERS[k, 2])
            for r in range(3):
                out[4 * i + k, r] = r_G_iG[i, r] + (R_GM[i, r, 0] * u0 + R_GM[i, r, 1] * u1
                                                    + R_GM[i, r, 2] * u2)
    return out


def _marker_arrays(r_G_iG, R_GM, size):
    """Centres (q, 3), attitudes (q, 3, 3), edges (q,) as contiguous float arrays."""
    r = np.ascontiguousarray(np.asarray(r_G_iG, float).reshape(-1, 3))
    return (r, np.ascontiguousarray(np.asarray(R_GM, float).reshape(-1, 3, 3)),
            np.ascontiguousarray(np.asarray(size, float).reshape(-1)))


def corners_G(r_G_iG: np.ndarray, R_GM: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The corners in G (q, 4, 3) of q markers: centres (q, 3), attitudes (q, 3, 3), edges (q,)."""
    r, R, s = _marker_arrays(r_G_iG, R_GM, size)
    return _corner_points(r, R, s).reshape(-1, 4, 3)


def pinhole_rate(hx, hy, iz, dx, dy, dz):
    """``Pi_k d``: how the normalised image point ``(hx, hy) = (p_x, p_y) / p_z`` (``iz = 1 /
    p_z``) moves when the camera-frame point p moves by ``d = (dx, dy, dz)``, ``Pi_k = [[iz, 0,
    -hx iz], [0, iz, -hy iz]]``; scalars or arrays alike."""
    return (dx - hx * dz) * iz, (dy - hy * dz) * iz


def project_corners(x, r_G_iG, R_GM, size, D_CB, c_C):
    """``(h (q, 8), H (q, 8, 15), J_m (q, 8, 3))`` of :func:`linearize_corners` (its
    docstring), for contiguous float arrays; plain loops that numba compiles (:mod:`.jit`):
    seed (9) of the corners by :func:`.model.fill_markers`, then ``Pi_k``."""
    q = r_G_iG.shape[0]
    P_G = corner_points(r_G_iG, R_GM, size)
    p_C, Hp = np.empty((4 * q, 3)), np.empty((12 * q, N_STATE))
    fill_markers(x, P_G, D_CB, c_C, np.arange(4 * q), p_C, Hp)
    h, H, J_m = np.empty((q, 8)), np.empty((q, 8, N_STATE)), np.empty((q, 8, 3))
    for k in range(4 * q):
        i, row = k // 4, 2 * (k % 4)
        z = p_C[k, 2]
        iz = 1.0 / z if z > MIN_DEPTH else np.nan
        hx, hy = p_C[k, 0] * iz, p_C[k, 1] * iz
        h[i, row], h[i, row + 1] = hx, hy
        for c in range(N_STATE):             # Pi_k dp_C/dx
            H[i, row, c], H[i, row + 1, c] = pinhole_rate(hx, hy, iz, Hp[3 * k, c],
                                                          Hp[3 * k + 1, c], Hp[3 * k + 2, c])
        for c in range(3):                   # dp_C/dr_i = -dp_C/dr
            J_m[i, row, c] = -H[i, row, POS.start + c]
            J_m[i, row + 1, c] = -H[i, row + 1, POS.start + c]
    return h, H, J_m


def linearize_corners(x: np.ndarray, r_G_iG: np.ndarray, R_GM: np.ndarray, size: np.ndarray,
                      D_CB: np.ndarray, r_B_CB: np.ndarray, c_C: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``h (q, 8)``, ``H = dh/dx (q, 8, 15)`` and ``J_m = dh/dr_G^{i/G} (q, 8, 3)`` of q markers
    at state x (module docstring); rows ordered corner 0 x, corner 0 y, corner 1 x, ...
    A corner at depth below :data:`MIN_DEPTH` gives NaN rows (the marker cannot be predicted)."""
    D_CB = np.ascontiguousarray(D_CB, dtype=float)
    c = D_CB @ np.asarray(r_B_CB, float) if c_C is None else np.asarray(c_C, float)
    return _project_corners(np.ascontiguousarray(x[:N_STATE], dtype=float),
                            *_marker_arrays(r_G_iG, R_GM, size), D_CB, np.ascontiguousarray(c))


def corner_arrays(obs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The corner measurements of observations that :func:`has_corners`, stacked: ``y (q, 8)``,
    their noise ``C (q, 8, 8)``, centres ``(q, 3)``, attitudes ``(q, 3, 3)``, edges ``(q,)``."""
    y = np.array([o.corners_n for o in obs], float).reshape(-1, 8)
    C = np.array([o.corners_cov for o in obs], float).reshape(-1, 8, 8)
    r = np.array([o.r_G_iG for o in obs], float).reshape(-1, 3)
    R = np.array([o.R_GM for o in obs], float).reshape(-1, 3, 3)
    s = np.array([o.size for o in obs], float)
    return y, C, r, R, s


def corner_noise_blocks(C, J_m, map_sigma):
    """:func:`corner_noise` for contiguous float arrays: plain loops that numba compiles."""
    q, m = C.shape[0], C.shape[1]
    k = map_sigma * map_sigma
    R = C.copy()
    if map_sigma > 0.0:
        for i in range(q):
            for a in range(m):
                for b in range(m):
                    R[i, a, b] += k * (J_m[i, a, 0] * J_m[i, b, 0] + J_m[i, a, 1] * J_m[i, b, 1]
                                       + J_m[i, a, 2] * J_m[i, b, 2])
    for i in range(q):
        for a in range(m):
            for b in range(a, m):
                v = 0.5 * (R[i, a, b] + R[i, b, a])
                R[i, a, b] = v
                R[i, b, a] = v
    return R


def corner_noise(C: np.ndarray, J_m: np.ndarray, map_sigma: float) -> np.ndarray:
    """R (q, 8, 8) of each marker's corners: their own noise C plus the map's
    ``sigma_m^2 J_m J_m^T`` (module docstring), symmetrised."""
    return _corner_noise_blocks(np.ascontiguousarray(C, dtype=float),
                                np.ascontiguousarray(J_m, dtype=float), float(map_sigma))


def finite_markers(y, C, r_G_iG, R_GM, size):
    """(q,) booleans: whether every number of marker i's corner arrays
    (:func:`corner_arrays`) is finite."""
    q = y.shape[0]
    out = np.zeros(q, np.bool_)
    for i in range(q):
        ok = math.isfinite(size[i])
        for a in range(y.shape[1]):
            ok = ok and math.isfinite(y[i, a])
        for a in range(3):
            ok = ok and math.isfinite(r_G_iG[i, a])
            for b in range(3):
                ok = ok and math.isfinite(R_GM[i, a, b])
        for a in range(C.shape[1]):
            for b in range(C.shape[2]):
                ok = ok and math.isfinite(C[i, a, b])
        out[i] = ok
    return out


__all__ = ["UNIT_CORNERS", "MIN_DEPTH", "has_corners", "corner_points", "corners_G",
           "pinhole_rate", "project_corners", "linearize_corners", "corner_arrays",
           "corner_noise_blocks", "corner_noise", "finite_markers"]


def corner_rates(x: np.ndarray, r_G_iG: np.ndarray, R_GM: np.ndarray, size: np.ndarray,
                 D_CB: np.ndarray, r_B_CB: np.ndarray, omega_B: np.ndarray | None,
                 point_rate: np.ndarray | None = None) -> np.ndarray:
    """``dh/dt (q, 8)``: how fast the corners of q markers move in the image as the body moves:
    ``Pi_k dp_C^k/dt``, with dp_C/dt from the body rate ``omega_B``
    (:func:`.time_offset.point_rates`: the column for the time offset t_d), or, given
    ``point_rate`` (3,), that rate for every corner (the translation's part,
    :attr:`.time_offset.Motion.v_rate`)."""
    if (omega_B is None) == (point_rate is None):
        raise ValueError("corner_rates takes either omega_B or point_rate")
    q = np.asarray(r_G_iG).reshape(-1, 3).shape[0]
    P_G = corners_G(np.asarray(r_G_iG, float).reshape(-1, 3), R_GM, size).reshape(-1, 3)
    p_C = linearize_markers(x, P_G, D_CB, r_B_CB)[0]
    dp = (point_rates(x, P_G, D_CB, omega_B) if point_rate is None
          else np.broadcast_to(np.asarray(point_rate, float), p_C.shape))
    z = p_C[:, 2]
    iz = np.divide(1.0, z, out=np.full(z.shape, np.nan), where=z > MIN_DEPTH)
    rates = np.stack(pinhole_rate(p_C[:, 0] * iz, p_C[:, 1] * iz, iz, dp[:, 0], dp[:, 1],
                                  dp[:, 2]), axis=1)
    return rates.reshape(q, 8)


_corner_points = compiled(corner_points)
_project_corners = compiled(project_corners)
_corner_noise_blocks = compiled(corner_noise_blocks)
finite_markers_c = compiled(finite_markers)
