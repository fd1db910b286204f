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

import math
from dataclasses import dataclass

import numpy as np

from .config import EstimatorConfig
from .ekf import linear_update
from .measurements import MarkerFrame, MarkerObservation
from .model import H_markers, h_markers
from .rotations import D_to_euler, euler_partials, euler_to_D, rotvec_to_matrix, wrap_angle
from .state import ATT, BIAS_ACC, BIAS_GYR, FIX_POS, N_STATE, POS, VEL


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
    pose = np.r_[POS, ATT]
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
    pose = np.r_[POS, ATT]
    P0[np.ix_(pose, pose)] = fix.cov
    if previous is not None and fix.t > previous.t:
        dt = fix.t - previous.t
        v = (fix.r_G_BG - previous.r_G_BG) / dt
        half = 0.5 * dt
        if a_G is not None:
            v = v + np.asarray(a_G, float) * half
            extra = (config.initial_sigmas[BIAS_ACC.start] * half) ** 2   # accel bias
        else:
            extra = (2.0 * half) ** 2
        x0[VEL] = v
        P_vv = (previous.cov[FIX_POS, FIX_POS] + fix.cov[FIX_POS, FIX_POS]) / dt ** 2 + np.eye(3) * extra
        P0[VEL, VEL] = P_vv
        cross = fix.cov[:, FIX_POS] / dt            # cov([r2, alpha2], v)
        P0[pose, VEL] = cross
        P0[VEL, pose] = cross.T
    return x0, P0


# ---- one marker: its four corners fix the whole pose ------------------------------------------
def mirrored_solution(R_CM: np.ndarray, r_C_iC: np.ndarray) -> np.ndarray:
    """The other planar pose of a square seen at ``r_C_iC``: its normal reflected about the line
    of sight (the two IPPE solutions are mirror images about it; exact under weak perspective,
    which is where the two are hard to tell apart). Returns R_CM of the mirror (3, 3)."""
    u = r_C_iC / np.linalg.norm(r_C_iC)
    n1 = R_CM[:, 2]
    n2 = 2.0 * float(n1 @ u) * u - n1
    axis = np.cross(n1, n2)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return R_CM.copy()
    angle = math.atan2(s, float(n1 @ n2))
    return rotvec_to_matrix(axis / s * angle) @ R_CM


def _body_pose(R_CM: np.ndarray, r_C_iC: np.ndarray, obs: MarkerObservation,
               config: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(r_G^{B/G}, alpha) from one marker's pose in C and its mapped pose:
    D_CG = R_CM R_GM^T, r_G^{C/G} = r_G^{i/G} - D_CG^T r_C^{i/C}, then the camera mounting."""
    D_CG = R_CM @ np.asarray(obs.R_GM, float).T
    r_G_CG = np.asarray(obs.r_G_iG, float) - D_CG.T @ r_C_iC
    D_BG = config.D_CB.T @ D_CG
    return r_G_CG - D_BG.T @ config.r_B_CB, D_to_euler(D_BG)


def pose_from_single_marker(frame_t: float, obs: MarkerObservation, config: EstimatorConfig,
                            up_B: np.ndarray | None = None) -> PoseFix | None:
    """The body pose from one marker's four corners (issue 11): the marker's attitude R_CM and
    position r_C^{i/C} in the camera, composed with its mapped pose (``obs.R_GM``, default flat
    on the floor facing up) and the camera mounting.

    A square seen from afar has two planar solutions, mirror images about the line of sight
    (:func:`mirrored_solution`), and noise pushes a face-on marker's fitted tilt away from zero,
    to either side (the fit's covariance is then far too small: on simulated 40 px markers at
    1.5 m the fitted tilt is 10-15 deg off with a reported 2.4 deg). So, when the two are within
    ``MIXTURE_SEPARATION_RAD`` of each other, the fix is the pair's mean with the pair's spread
    added to the covariance and the foreshortening of that spurious tilt taken out of the range,
    and the start's gravity update (the accelerometer's up direction,
    :func:`gravity_update`) and the next images decide; farther apart, ``up_B`` (the specific
    force in body coordinates) picks the one whose up-axis agrees better (without it, the
    corners' better fit is kept), with the corners' pose covariance. The covariance is carried
    to (r_G^{B/G}, alpha) by the numerical Jacobian of the composition. None when the
    observation carries no pose."""
    if obs.R_CM is None or obs.R_GM is None or obs.pose_cov is None:
        return None
    R_CM = np.asarray(obs.R_CM, float)
    r_C = np.asarray(obs.r_C_iC, float)
    C = np.asarray(obs.pose_cov, float)
    if not (np.isfinite(R_CM).all() and np.isfinite(C).all() and np.isfinite(r_C).all()):
        return None
    candidates = [R_CM, mirrored_solution(R_CM, r_C)]
    poses = [_body_pose(R, r_C, obs, config) for R in candidates]
    ups = [euler_to_D(a)[:, 2] for _, a in poses]
    separation = math.acos(max(-1.0, min(1.0, float(ups[0] @ ups[1]))))
    pick = None
    if separation > MIXTURE_SEPARATION_RAD:
        pick = 0
        if up_B is not None and np.all(np.isfinite(up_B)) and np.linalg.norm(up_B) > 0:
            u = np.asarray(up_B, float) / np.linalg.norm(up_B)
            pick = int(np.argmax([float(v @ u) for v in ups]))
    cov = _fix_covariance(candidates[0 if pick is None else pick], r_C, obs, config, C)
    if cov is None:
        return None
    if pick is not None:
        r0, a0 = poses[pick]
    else:                                   # the two solutions' moments
        # both fitted a tilt of about half their separation that the marker need not have;
        # foreshortening along that tilt brought the fitted marker closer by about
        # (1 + cos(tilt)) / 2 (measured on simulated face-on markers: 1 % at 1.5 m, 0.8 px)
        tilt = 0.5 * separation
        r_C = r_C * (2.0 / (1.0 + math.cos(tilt)))
        poses = [_body_pose(R, r_C, obs, config) for R in candidates]
        (r1, a1), (r2, a2) = poses
        da = wrap_angle(a2 - a1)
        d = np.concatenate((r2 - r1, da))
        r0, a0 = 0.5 * (r1 + r2), a1 + 0.5 * da
        cov = cov + 0.25 * np.outer(d, d)
    cov[FIX_POS, FIX_POS] += np.eye(3) * config.map_position_sigma ** 2
    return PoseFix(frame_t, r0, a0, cov, 1, 0.0)


#: Two planar solutions closer than this in tilt are merged into one fix with their spread [rad]:
#: noise alone moves a small face-on marker's fitted tilt by 10-15 deg.
MIXTURE_SEPARATION_RAD = math.radians(40.0)


def _fix_covariance(R_sel: np.ndarray, r_C: np.ndarray, obs: MarkerObservation,
                    config: EstimatorConfig, C: np.ndarray) -> np.ndarray | None:
    """The corners' pose covariance C (6, 6) over [dphi, dt] in C carried to (r_G^{B/G}, alpha)
    through :func:`_body_pose` by central differences."""
    J = np.zeros((6, 6))
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        rp, ap = _body_pose(rotvec_to_matrix(d[:3]) @ R_sel, r_C + d[3:], obs, config)
        rm, am = _body_pose(rotvec_to_matrix(-d[:3]) @ R_sel, r_C - d[3:], obs, config)
        da = wrap_angle(ap - am)
        J[:, k] = np.concatenate((rp - rm, da)) / (2 * eps)
    cov = J @ C @ J.T
    cov = 0.5 * (cov + cov.T) + np.eye(6) * 1e-12
    return cov if np.all(np.isfinite(cov)) else None


def best_single_marker_fix(frame: MarkerFrame, config: EstimatorConfig,
                           up_B: np.ndarray | None = None) -> PoseFix | None:
    """:func:`pose_from_single_marker` of the frame's best-determined marker (smallest position
    covariance), or None if no marker carries its pose."""
    best: PoseFix | None = None
    for o in frame.observations:
        fix = pose_from_single_marker(frame.t, o, config, up_B)
        if fix is not None and (best is None or np.trace(fix.cov[FIX_POS, FIX_POS]) < np.trace(best.cov[FIX_POS, FIX_POS])):
            best = fix
    return best


# ---- a still IMU: gyro bias and the direction of gravity --------------------------------------
@dataclass(frozen=True)
class StillWindow:
    """Statistics of a window of IMU samples over which the platform stood still: the end stamp,
    the number of samples, and the means of gyro and accelerometer in body coordinates with the
    covariances of those means (sample covariance / n)."""

    t_end: float
    n: int
    gyro_mean: np.ndarray
    gyro_mean_cov: np.ndarray
    accel_mean: np.ndarray
    accel_mean_cov: np.ndarray


#: A still window's four quarter means may differ by no more than white noise lets them: per axis
#: sum_q (m_q - m)^2 / (s^2 / n_q), chi-square with 3 dof for a still sensor; this bound is its
#: 1e-4 tail (21.1). A slow turn passes the spread and mean tests (the simulator's figure-eight
#: between 1 and 2 s: gyro spread 0.06 rad/s, mean 0.11 rad/s, taken for a bias, the filter then
#: gated every marker); its quarter means gave 30-190. Still realistic-profile IMUs with their
#: vibration (20 seeds, 2300 windows of 1 s): at most 17.1.
STILL_DRIFT_CHI2 = 21.1
#: Floors of the 1-sigma of a still window's mean gyro [rad/s] and specific force [m/s^2] per axis
STILL_GYRO_FLOOR = 0.01
STILL_ACCEL_FLOOR = 0.05


def still_window(t: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray, gravity: float,
                 max_gyro_std: float, max_accel_std: float, max_gyro_mean: float = 0.2,
                 max_accel_error: float = 0.5,
                 max_drift_chi2: float = STILL_DRIFT_CHI2) -> StillWindow | None:
    """The :class:`StillWindow` of samples (n,), (n, 3), (n, 3), or None when they do not look
    still: any axis' spread above ``max_gyro_std`` [rad/s] / ``max_accel_std`` [m/s^2], a mean
    rate above ``max_gyro_mean`` (no MEMS bias is that large: the platform turns), a specific
    force whose norm differs from g by more than ``max_accel_error`` (it accelerates), or quarter
    means that drift more than white noise allows (:data:`STILL_DRIFT_CHI2`; ``inf`` for readings
    that were smoothed, whose neighbours are correlated)."""
    n = len(t)
    if n < 10:
        return None
    g_std = gyro_B.std(axis=0, ddof=1)
    a_std = accel_B.std(axis=0, ddof=1)
    g_mean = gyro_B.mean(axis=0)
    a_mean = accel_B.mean(axis=0)
    if (g_std.max() > max_gyro_std or a_std.max() > max_accel_std
            or np.linalg.norm(g_mean) > max_gyro_mean
            or abs(np.linalg.norm(a_mean) - gravity) > max_accel_error
            or _drift_chi2(gyro_B, g_std) > max_drift_chi2
            or _drift_chi2(accel_B, a_std) > max_drift_chi2):
        return None
    # the covariance of a mean is the spread over n, plus a floor for what the tests cannot see:
    # a slow turn or tilt hidden in the noise (the realistic profile's hover, which moves at
    # about 0.015 rad/s, passes as still: its 'bias' is then 2-4 x 0.005 rad/s off)
    return StillWindow(float(t[-1]), n, g_mean,
                       np.cov(gyro_B.T) / n + np.eye(3) * STILL_GYRO_FLOOR ** 2,
                       a_mean, np.cov(accel_B.T) / n + np.eye(3) * STILL_ACCEL_FLOOR ** 2)


def _drift_chi2(x: np.ndarray, std: np.ndarray) -> float:
    """The largest per-axis spread of the four quarter means of ``x`` (n, 3) in units of white
    noise of spread ``std`` (:data:`STILL_DRIFT_CHI2`)."""
    quarters = np.array_split(x, 4)
    means = np.array([q.mean(axis=0) for q in quarters])
    n_q = np.array([len(q) for q in quarters], float)[:, None]
    dev = (means - means.mean(axis=0)) ** 2 * n_q
    return float(np.max(dev.sum(axis=0) / np.maximum(std ** 2, 1e-300)))


def gravity_update(x: np.ndarray, P: np.ndarray, accel_B: np.ndarray, accel_cov: np.ndarray,
                   gravity: float, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Fuse a mean specific force ``accel_B`` (body axes) as ``D(alpha) g e3 + beta_a`` (seed (5)
    without acceleration), covariance ``accel_cov`` (its noise plus whatever acceleration it may
    hide): roll and pitch up to the accelerometer bias. Iterated (relinearised at the updated
    attitude), since a single marker's tilt can be several degrees off."""
    e3g = np.array([0.0, 0.0, gravity])
    x_lin = x.copy()
    for _ in range(max(1, iterations)):
        D = euler_to_D(x_lin[ATT])
        H = np.zeros((3, N_STATE))
        for k, dD in enumerate(euler_partials(x_lin[ATT])):
            H[:, ATT.start + k] = dD @ e3g
        H[:, BIAS_ACC] = np.eye(3)
        nu = accel_B - (D @ e3g + x_lin[BIAS_ACC]) - H @ (x - x_lin)
        x_new, P_new = linear_update(x, P, nu, H, accel_cov)
        if np.linalg.norm(x_new[ATT] - x_lin[ATT]) < 1e-9:
            x_lin = x_new
            break
        x_lin = x_new
    return x_lin, 0.5 * (P_new + P_new.T)


def apply_still_window(x: np.ndarray, P: np.ndarray, w: StillWindow, gravity: float,
                       with_tilt: bool) -> tuple[np.ndarray, np.ndarray]:
    """Fuse a still window into the start state as the EKF would: the mean gyro reading is
    ``beta_g`` (seed (3) at rest, omega = 0), and, when ``with_tilt`` (the platform is still at
    the start, not only before it), the mean specific force fixes roll and pitch
    (:func:`gravity_update`). Covariances from the window (covariance of the mean)."""
    H = np.zeros((3, N_STATE))
    H[:, BIAS_GYR] = np.eye(3)
    x, P = linear_update(x, P, w.gyro_mean - x[BIAS_GYR], H, w.gyro_mean_cov + np.eye(3) * 1e-12)
    if with_tilt:
        x, P = gravity_update(x, P, w.accel_mean, w.accel_mean_cov + np.eye(3) * 1e-8, gravity)
    return x, 0.5 * (P + P.T)
