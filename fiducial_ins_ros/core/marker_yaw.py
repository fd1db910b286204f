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
"""
from __future__ import annotations

import math

import numpy as np

from .measurements import MarkerObservation
from .rotations import euler_to_D
from .state import ATT, N_STATE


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
    """``n_C . log(R_CM,meas R_CM(alpha)^T)`` [rad] (module docstring)."""
    R_pred = D_CB @ euler_to_D(alpha) @ np.asarray(obs.R_GM, float)
    phi = rotation_vector(np.asarray(obs.R_CM, float) @ R_pred.T)
    return float(R_pred[:, 2] @ phi)


def has_attitude(obs: MarkerObservation) -> bool:
    return (obs.R_CM is not None and obs.R_GM is not None and obs.pose_cov is not None
            and bool(np.isfinite(obs.R_CM).all()) and bool(np.isfinite(obs.pose_cov).all()))


def yaw_measurements(x: np.ndarray, observations, D_CB: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked residuals nu (q,), Jacobian H (q, 15) (``nu(x + d) = nu(x) - H d``) and variances
    (q,) of the observations that carry an attitude."""
    alpha = np.asarray(x[ATT], float)
    nus, Hs, var = [], [], []
    eps = 1e-6
    for o in observations:
        if not has_attitude(o):
            continue
        R_pred = D_CB @ euler_to_D(alpha) @ np.asarray(o.R_GM, float)
        n_C = R_pred[:, 2]
        v = float(n_C @ np.asarray(o.pose_cov, float)[:3, :3] @ n_C)
        if not (v > 0.0 and math.isfinite(v)):
            continue
        H = np.zeros(N_STATE)
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            H[ATT.start + k] = -(yaw_residual(alpha + d, o, D_CB)
                                 - yaw_residual(alpha - d, o, D_CB)) / (2 * eps)
        nus.append(yaw_residual(alpha, o, D_CB))
        Hs.append(H)
        var.append(v)
    return np.array(nus), np.array(Hs).reshape(-1, N_STATE), np.array(var)
