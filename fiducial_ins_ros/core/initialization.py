"""Position and attitude from one image's marker observations, with an honest covariance.

1. Kabsch/Horn: the rotation and translation that best map the mapped marker positions
   r_G^{i/G} onto the measured r_C^{i/C} (needs >= 3 markers not on one line).
2. Gauss-Newton on seed (9) over the pose (r_G^{B/G}, alpha), weighted by each marker's R:
   a few iterations from the Kabsch solution give the maximum-likelihood pose.
3. Covariance: the inverse of the Fisher information ``sum_i H_i^T R_i^-1 H_i`` (pose block
   of seed (9)'s Jacobian), so that few, distant or nearly collinear markers give a large,
   correctly shaped uncertainty.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EstimatorConfig
from .measurements import MarkerFrame
from .model import H_markers, h_markers
from .rotations import D_to_euler, euler_to_D
from .state import ATT, N_STATE, POS, VEL


@dataclass(frozen=True)
class PoseFix:
    """A pose solved from markers: r_G^{B/G} (3,), alpha (3,), covariance of [r, alpha] (6, 6),
    the number of markers used, the RMS residual [m] and the ids dropped as outliers."""

    t: float
    r_G_BG: np.ndarray
    alpha: np.ndarray
    cov: np.ndarray
    n_markers: int
    rms_residual: float
    rejected_ids: tuple[int, ...] = ()


def kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) minimising ``sum |R p_i + t - q_i|^2``."""
    p0, q0 = P.mean(axis=0), Q.mean(axis=0)
    Hm = (P - p0).T @ (Q - q0)
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, q0 - R @ p0


def pose_from_markers(frame: MarkerFrame, config: EstimatorConfig, min_markers: int = 3,
                      max_condition: float = 1e8, iterations: int = 5) -> PoseFix | None:
    """The body pose at ``frame.t`` from its markers, or None if they do not determine it
    (fewer than ``min_markers``, or collinear: information matrix condition > max_condition).

    Outliers (a wrong map entry, a misdetection) are removed one at a time: while the worst
    marker's normalised residual exceeds the filter's chi-square gate (3 dof), it is dropped and
    the pose solved again, as long as ``min_markers`` remain. Their ids are in ``rejected_ids``.
    """
    obs = [o for o in frame.observations
           if np.all(np.isfinite(o.r_C_iC)) and np.all(np.isfinite(o.r_G_iG))]
    gate = config.gate_nis
    rejected: list[int] = []
    while len(obs) >= max(3, min_markers):
        sol = _solve_pose(obs, config, max_condition, iterations)
        if sol is None:
            return None
        x, cov, res = sol
        nis = np.array([r @ np.linalg.solve(o.R_C, r) for r, o in zip(res, obs)])
        worst = int(np.argmax(nis))
        if nis[worst] > gate and len(obs) > max(3, min_markers):
            rejected.append(obs[worst].marker_id)
            del obs[worst]
            continue
        if nis[worst] > gate:
            return None              # cannot tell which marker is wrong
        return PoseFix(frame.t, x[POS].copy(), x[ATT].copy(), cov, len(obs),
                       float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))), tuple(rejected))
    return None


def _solve_pose(obs, config: EstimatorConfig, max_condition: float, iterations: int):
    """(x with the pose filled in, pose covariance (6, 6), residuals (q, 3)) or None."""
    r_G = np.array([o.r_G_iG for o in obs])
    y = np.array([o.r_C_iC for o in obs])
    spread = np.linalg.svd(r_G - r_G.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-3:            # all on one line: attitude about it undetermined
        return None
    # (1) r_C = D_CG (r_G_i - r_G_CG) = D_CG r_G_i + t  ->  Kabsch
    D_CG, t = kabsch(r_G, y)
    D_BG = config.D_CB.T @ D_CG
    r_G_CG = -D_CG.T @ t
    x = np.zeros(N_STATE)
    x[POS] = r_G_CG - D_BG.T @ config.r_B_CB
    x[ATT] = D_to_euler(D_BG)
    W = np.zeros((3 * len(obs), 3 * len(obs)))
    for i, o in enumerate(obs):
        W[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.linalg.inv(o.R_C)
    pose = np.r_[0:3, 6:9]
    # (2) Gauss-Newton on the pose
    for _ in range(iterations):
        H = H_markers(x, r_G, config.D_CB)[:, pose]
        res = (y - h_markers(x, r_G, config.D_CB, config.r_B_CB)).ravel()
        info = H.T @ W @ H
        try:
            step = np.linalg.solve(info, H.T @ W @ res)
        except np.linalg.LinAlgError:
            return None
        x[pose] += step
        if np.linalg.norm(step) < 1e-10:
            break
    H = H_markers(x, r_G, config.D_CB)[:, pose]
    info = H.T @ W @ H
    if not np.all(np.isfinite(info)) or np.linalg.cond(info) > max_condition:
        return None
    cov = np.linalg.inv(info)                                      # (3)
    x[ATT] = D_to_euler(euler_to_D(x[ATT]))                        # principal range
    return x, 0.5 * (cov + cov.T), y - h_markers(x, r_G, config.D_CB, config.r_B_CB)


def initial_state(fix: PoseFix, config: EstimatorConfig, previous: PoseFix | None = None,
                  a_G: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """x0 (15,) and P0 (15, 15) at ``fix.t``: the pose block from the fix, biases 0 with their
    configured sigmas.

    Velocity: with an earlier fix ``previous`` (a few frames before), the finite difference
    ``(r2 - r1) / dt`` is the mean velocity over the interval; adding ``a_G dt / 2`` (the IMU's
    acceleration in G, if given) moves it to ``fix.t``. Its covariance ``(P1 + P2) / dt^2`` and
    its correlation with r2 are carried into P0, plus the accelerometer-bias share and, without
    ``a_G``, an unknown acceleration of up to 2 m/s^2. Without ``previous``: at rest, with
    ``initial.velocity_sigma``.
    """
    x0 = np.zeros(N_STATE)
    x0[POS] = fix.r_G_BG
    x0[ATT] = fix.alpha
    P0 = config.initial_covariance()
    pose = np.r_[0:3, 6:9]
    P0[np.ix_(pose, pose)] = fix.cov
    if previous is not None and fix.t > previous.t:
        dt = fix.t - previous.t
        v = (fix.r_G_BG - previous.r_G_BG) / dt
        half = 0.5 * dt
        if a_G is not None:
            v = v + np.asarray(a_G, float) * half
            extra = (config.initial_sigmas[9] * half) ** 2           # accel bias
        else:
            extra = (2.0 * half) ** 2
        x0[VEL] = v
        P_vv = (previous.cov[:3, :3] + fix.cov[:3, :3]) / dt ** 2 + np.eye(3) * extra
        P0[VEL, VEL] = P_vv
        cross = fix.cov[:, :3] / dt                 # cov([r2, alpha2], v)
        P0[pose, 3:6] = cross
        P0[3:6, pose] = cross.T
    return x0, P0
