"""The marker's in-plane rotation as a measurement: yaw from one marker in view (issue 11).

Measurement (7) is the marker's position only; with one marker in view, a yaw error and a
position error along the circle around it are indistinguishable, and a hovering platform over a
sparse map drifts in both. The four corners also give the marker's attitude R_CM (maps marker to
camera coordinates). Its rotation about the marker's own normal is the one part of that attitude
the planar ambiguity leaves alone (the two IPPE solutions differ by a tilt about an axis in the
marker plane, :func:`.initialization.mirrored_solution`), so that part alone is used:

``y = n_C . log(R_CM,meas R_CM(x)^T)``, with ``R_CM(x) = D^{C/B} D(alpha) R_GM``,

n_C the marker normal in C (third column of R_CM(x)) and log the rotation vector. Its variance is
``n_C^T Sigma_phi n_C`` from the corners' pose covariance (rotation block, in C). It is zero at
the truth and its Jacobian with respect to alpha is taken numerically (three central
differences); nothing else of the state enters. Used after the position update of the same
frame, for the markers that update accepted (``update.marker_yaw``), gated at the filter's gate
probability for 1 dof.

With ``update.measurement: corners`` (:mod:`.corners`) a marker measured by its corners carries
its whole attitude in them, so this term is not applied to it (:func:`.fusion.marker_update`);
it stays for markers measured by their position (7).
"""
from __future__ import annotations

import numpy as np

from .measurements import MarkerObservation
from .rotations import euler_partials, euler_to_D
from .state import ATT, N_STATE


def has_attitude(obs: MarkerObservation) -> bool:
    return (obs.R_CM is not None and obs.R_GM is not None and obs.pose_cov is not None
            and bool(np.isfinite(obs.R_CM).all()) and bool(np.isfinite(obs.pose_cov).all()))


def _vee(W: np.ndarray) -> np.ndarray:
    """The vector w of skew parts: ``(W - W^T) / 2 = [w x]``, for (..., 3, 3)."""
    return 0.5 * np.stack((W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]), axis=-1)


def yaw_measurements(x: np.ndarray, observations, D_CB: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked residuals nu (q,), Jacobian H (q, 15) (``nu(x + d) = nu(x) - H d``) and variances
    (q,) of the observations that carry an attitude, all markers at once.

    Jacobian: a change d alpha_k turns R_CM(x) by ``omega_k = D^{C/B} vee(D dD_k^T)`` in C
    (dD_k = dD/d alpha_k, :func:`.rotations.euler_partials`), which moves ``phi = log(E)``,
    ``E = R_CM,meas R_CM(x)^T``, by ``J_r^-1(phi) omega_k`` and the normal by
    ``D^{C/B} dD_k n_G``; so ``-H_k = (D^{C/B} dD_k n_G) . phi + n_C . J_r^-1(phi) omega_k``
    (checked against central differences of a scalar reference in the tests)."""
    obs = [o for o in observations if has_attitude(o)]
    if not obs:
        return np.zeros(0), np.zeros((0, N_STATE)), np.zeros(0)
    alpha = np.asarray(x[ATT], float)
    D = euler_to_D(alpha)
    R_GM = np.array([o.R_GM for o in obs], float)                       # (q, 3, 3)
    R_meas = np.array([o.R_CM for o in obs], float)
    C_rot = np.array([o.pose_cov for o in obs], float)[:, :3, :3]
    R_pred = (D_CB @ D) @ R_GM                                           # (q, 3, 3)
    E = R_meas @ R_pred.transpose(0, 2, 1)
    w = _vee(E)
    s = np.linalg.norm(w, axis=1)
    angle = np.arctan2(s, 0.5 * (np.trace(E, axis1=1, axis2=2) - 1.0))
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 1.0)
    phi = w * scale[:, None]                                             # log(E), (q, 3)
    n_C = R_pred[:, :, 2]
    nu = np.einsum("qi,qi->q", n_C, phi)
    var = np.einsum("qi,qij,qj->q", n_C, C_rot, n_C)
    dD = np.array(euler_partials(alpha))                                 # (3, 3, 3): k, i, j
    omega = _vee(D[None] @ dD.transpose(0, 2, 1)) @ D_CB.T               # (3, 3): k, C axis
    n_G = R_GM[:, :, 2]                                                  # (q, 3)
    dn = np.einsum("ij,kjl,ql->qki", D_CB, dD, n_G)                      # (q, 3, 3): q, k, C
    # J_r^-1(phi) = I + [phi x]/2 + c [phi x]^2, c = 1/a^2 - (1 + cos a) / (2 a sin a)
    big = angle > 1e-4
    a = np.where(big, angle, 1.0)                    # the small-angle limit is 1/12
    c = np.where(big, 1.0 / (a * a) - (1.0 + np.cos(a)) / (2.0 * a * np.sin(a)), 1.0 / 12.0)
    K = np.zeros((len(obs), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    Jr_inv = np.eye(3) + 0.5 * K + c[:, None, None] * (K @ K)
    d_phi = np.einsum("qij,kj->qki", Jr_inv, omega)                       # (q, 3, 3)
    H = np.zeros((len(obs), N_STATE))
    H[:, ATT] = -(np.einsum("qki,qi->qk", dn, phi) + np.einsum("qi,qki->qk", n_C, d_phi))
    keep = (var > 0.0) & np.isfinite(var) & np.isfinite(nu)
    return nu[keep], H[keep], var[keep]
