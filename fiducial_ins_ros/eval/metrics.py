"""Trajectory metrics: ATE, aligned ATE, RPE, attitude error, NEES and 3-sigma shares, biases.

numpy/scipy only. Conventions (MODEL.md, README):

* A :class:`PoseTrajectory` holds stamps ``t`` (n,) [s], positions ``r_G`` (n, 3) [m] of the body
  B in the map frame G, and attitudes ``quat_xyzw`` (n, 4) rotating body vectors into G
  (geometry_msgs), i.e. the quaternion of ``R_GB = D(alpha)^T``. Optionally the 6x6 pose
  covariance ``cov_pose`` (n, 6, 6) over ``[r_G, theta_G]``, where ``theta_G`` is a small
  rotation vector about G's axes: ``R_GB_est = exp([theta_G x]) R_GB_true`` (nav_msgs/Odometry,
  as :mod:`fiducial_ins_ros.ros.conversions` publishes it).
* Errors are estimate minus truth: ``e_r = r_est - r_true`` [m], ``e_theta_G =
  log(R_GB_est R_GB_true^T)`` [rad] (a rotation vector in G, the same convention as the
  covariance, so the 6-dof pose NEES ``e^T cov_pose^-1 e`` is chi-square(6) for a consistent
  filter).
* ATE (absolute trajectory error) is the RMS of ``|e_r|``: both trajectories live in G, so no
  alignment is needed; :func:`align_se3` gives the rigid (no scale) Umeyama/Horn alignment for the
  "after SE(3) alignment" figure that tools such as evo report.
* RPE (relative pose error) over ``delta`` seconds (Sturm et al. 2012, the TUM benchmark):
  ``E_ij = (T_true_i^-1 T_true_j)^-1 (T_est_i^-1 T_est_j)`` for every i with j the sample
  nearest ``t_i + delta``; RMS of the translation norm [m] and of the rotation angle [rad].

Invalid data raise :class:`EvaluationError` saying what is wrong (:meth:`PoseTrajectory.check`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from ..errors import FiducialInsError

__all__ = [
    "EvaluationError", "PoseTrajectory", "AssociatedTrajectories", "associate", "ate", "align_se3",
    "ate_aligned", "RpeResult", "rpe", "attitude_error_G", "position_error_G", "pose_nees",
    "ThreeSigmaShares", "three_sigma_shares", "BiasSeries", "bias_errors", "write_tum", "read_tum",
    "rmse", "THREE_SIGMA_PROBABILITY",
]

#: P(|x| <= 3 sigma) for a Gaussian: the joint "inside 3 sigma" test uses this chi-square quantile.
THREE_SIGMA_PROBABILITY = math.erf(3.0 / math.sqrt(2.0))


class EvaluationError(FiducialInsError, ValueError):
    """Trajectories or files that cannot be evaluated; the message says why and what to do."""


def rmse(values: np.ndarray) -> float:
    """Root mean square of ``values`` (n,) or of the row norms of ``values`` (n, k)."""
    v = np.asarray(values, float)
    if v.ndim == 2:
        v = np.linalg.norm(v, axis=1)
    if v.size == 0:
        raise EvaluationError("no samples to compute an RMS over")
    return float(np.sqrt(np.mean(v * v)))


@dataclass(frozen=True)
class PoseTrajectory:
    """Stamped poses of B in G: t (n,) [s], r_G (n, 3) [m], quat_xyzw (n, 4) (R_GB), optional
    cov_pose (n, 6, 6) over [r_G, theta_G] [m^2, rad^2] (module docstring)."""

    t: np.ndarray
    r_G: np.ndarray
    quat_xyzw: np.ndarray
    cov_pose: np.ndarray | None = None
    name: str = "trajectory"

    def check(self) -> None:
        """Raise :class:`EvaluationError` saying why the data is invalid (no-op when valid)."""
        n = np.shape(self.t)[0] if np.ndim(self.t) == 1 else -1
        what = f"{self.name}:"
        if n < 0:
            raise EvaluationError(f"{what} stamps must be a 1-D array, got shape {np.shape(self.t)}")
        if n == 0:
            raise EvaluationError(f"{what} holds no poses (is the topic empty or missing?)")
        if np.shape(self.r_G) != (n, 3):
            raise EvaluationError(f"{what} positions must have shape ({n}, 3), got {np.shape(self.r_G)}")
        if np.shape(self.quat_xyzw) != (n, 4):
            raise EvaluationError(f"{what} quaternions must have shape ({n}, 4), got "
                                  f"{np.shape(self.quat_xyzw)}")
        for label, a in (("stamps", self.t), ("positions", self.r_G), ("quaternions", self.quat_xyzw)):
            bad = ~np.isfinite(np.asarray(a, float))
            if bad.any():
                k = int(np.flatnonzero(bad.reshape(n, -1).any(axis=1))[0])
                raise EvaluationError(f"{what} {label} are not finite at sample {k} (t = {self.t[k]})")
        norms = np.linalg.norm(self.quat_xyzw, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            k = int(np.argmax(np.abs(norms - 1.0)))
            raise EvaluationError(f"{what} quaternion {k} has norm {norms[k]:.6f}, not 1")
        dt = np.diff(self.t)
        if np.any(dt <= 0.0):
            k = int(np.flatnonzero(dt <= 0.0)[0])
            raise EvaluationError(f"{what} stamps must increase strictly; sample {k + 1} "
                                  f"(t = {self.t[k + 1]}) is not after sample {k} (t = {self.t[k]})")
        if self.cov_pose is not None:
            if np.shape(self.cov_pose) != (n, 6, 6):
                raise EvaluationError(f"{what} pose covariances must have shape ({n}, 6, 6), got "
                                      f"{np.shape(self.cov_pose)}")
            if not np.all(np.isfinite(self.cov_pose)):
                raise EvaluationError(f"{what} pose covariances are not finite")

    @property
    def rotations(self) -> Rotation:
        """R_GB as a scipy Rotation (n rotations)."""
        return Rotation.from_quat(self.quat_xyzw)

    @property
    def has_covariance(self) -> bool:
        """True when a usable (non-zero) pose covariance is attached."""
        return self.cov_pose is not None and bool(np.any(self.cov_pose.diagonal(axis1=1, axis2=2) > 0))

    def __len__(self) -> int:
        return int(np.shape(self.t)[0])

    def subset(self, index: np.ndarray) -> "PoseTrajectory":
        """The samples at ``index`` (boolean mask or integer indices)."""
        return PoseTrajectory(self.t[index], self.r_G[index], self.quat_xyzw[index],
                              None if self.cov_pose is None else self.cov_pose[index], self.name)

    @staticmethod
    def from_euler(t: np.ndarray, r_G: np.ndarray, alpha: np.ndarray,
                   cov_pose: np.ndarray | None = None, name: str = "trajectory") -> "PoseTrajectory":
        """From Euler 1-2-3 angles alpha (n, 3) [rad]: ``R_GB = D(alpha)^T = from_euler('XYZ')``."""
        q = Rotation.from_euler("XYZ", np.asarray(alpha, float)).as_quat()
        return PoseTrajectory(np.asarray(t, float), np.asarray(r_G, float), q, cov_pose, name)


@dataclass(frozen=True)
class AssociatedTrajectories:
    """An estimate and the truth interpolated onto its stamps (same length, same stamps)."""

    estimate: PoseTrajectory
    truth: PoseTrajectory
    dropped: int = 0          # estimate samples without a truth within the gap limit


def associate(estimate: PoseTrajectory, truth: PoseTrajectory, max_gap: float = 0.05,
              ) -> AssociatedTrajectories:
    """Truth interpolated onto the estimate's stamps (linear in position, slerp in attitude).

    An estimate stamp is kept only if it lies within the truth's time span and the two truth
    samples around it are at most ``max_gap`` [s] apart (or one of them is at the very stamp);
    the others are dropped and counted. EvaluationError if nothing is left.
    """
    estimate.check()
    truth.check()
    t = estimate.t
    tt = truth.t
    j = np.searchsorted(tt, t, side="left")            # first truth stamp >= t
    exact = (j < len(tt)) & (tt[np.minimum(j, len(tt) - 1)] == t)
    inside = (j > 0) & (j < len(tt))
    jj = np.clip(j, 1, len(tt) - 1)
    gap_ok = (tt[jj] - tt[jj - 1]) <= max_gap
    keep = exact | (inside & gap_ok)
    if not keep.any():
        raise EvaluationError(
            f"no estimate stamp has a ground-truth sample within {max_gap} s (estimate spans "
            f"{t[0]:.3f}..{t[-1]:.3f} s, truth {tt[0]:.3f}..{tt[-1]:.3f} s): are both on the "
            "same clock?")
    est = estimate.subset(keep)
    tk = est.t
    if len(tt) == 1:
        r = np.repeat(truth.r_G, len(tk), axis=0)
        q = np.repeat(truth.quat_xyzw, len(tk), axis=0)
    else:
        r = np.column_stack([np.interp(tk, tt, truth.r_G[:, k]) for k in range(3)])
        q = Slerp(tt, truth.rotations)(np.clip(tk, tt[0], tt[-1])).as_quat()
    gt = PoseTrajectory(tk.copy(), r, q, None, truth.name)
    return AssociatedTrajectories(est, gt, int((~keep).sum()))


def position_error_G(pair: AssociatedTrajectories) -> np.ndarray:
    """``r_est - r_true`` (n, 3) [m] in G."""
    return pair.estimate.r_G - pair.truth.r_G


def attitude_error_G(pair: AssociatedTrajectories) -> np.ndarray:
    """``theta_G = log(R_GB_est R_GB_true^T)`` (n, 3) [rad]: the attitude error as a rotation
    vector in G (its norm is the error angle)."""
    return (pair.estimate.rotations * pair.truth.rotations.inv()).as_rotvec()


def ate(pair: AssociatedTrajectories) -> float:
    """Absolute trajectory error [m]: RMS of ``|r_est - r_true|``, no alignment (both in G)."""
    return rmse(position_error_G(pair))


def align_se3(source_G: np.ndarray, target_G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid alignment (Umeyama 1991 without scale, = Horn 1987): ``R`` (3, 3), ``p`` (3,)
    minimising ``sum |R s_i + p - t_i|^2`` for points s (n, 3) and t (n, 3)."""
    s = np.asarray(source_G, float)
    g = np.asarray(target_G, float)
    if s.shape != g.shape or s.ndim != 2 or s.shape[1] != 3:
        raise EvaluationError(f"alignment needs two (n, 3) point sets, got {s.shape} and {g.shape}")
    if len(s) < 3:
        raise EvaluationError(f"SE(3) alignment needs >= 3 poses, got {len(s)}")
    mu_s, mu_g = s.mean(axis=0), g.mean(axis=0)
    C = (g - mu_g).T @ (s - mu_s) / len(s)             # cross-covariance (Umeyama eq. 38)
    U, _, Vt = np.linalg.svd(C)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    return R, mu_g - R @ mu_s


def ate_aligned(pair: AssociatedTrajectories) -> tuple[float, np.ndarray, np.ndarray]:
    """ATE [m] after moving the estimate by the best rigid transform onto the truth; also
    returns that transform ``(R (3, 3), p (3,))``."""
    R, p = align_se3(pair.estimate.r_G, pair.truth.r_G)
    moved = pair.estimate.r_G @ R.T + p
    return rmse(moved - pair.truth.r_G), R, p


@dataclass(frozen=True)
class RpeResult:
    """RPE over ``delta`` [s]: RMS translation [m] and rotation [rad] over ``pairs`` pose pairs."""

    delta: float
    translation_rmse: float
    rotation_rmse: float
    pairs: int


def rpe(pair: AssociatedTrajectories, delta: float, tolerance: float | None = None) -> RpeResult:
    """Relative pose error over ``delta`` seconds (module docstring).

    For each sample i, j is the sample whose stamp is nearest ``t_i + delta``; the pair is used
    if ``|t_j - t_i - delta| <= tolerance`` [s] (default: half the median sample interval, so
    that on a regular grid only pairs exactly delta apart count). EvaluationError when the
    trajectory is shorter than delta.
    """
    t = pair.estimate.t
    if tolerance is not None:
        tol = tolerance
    else:
        tol = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    j = np.searchsorted(t, t + delta)
    j = np.clip(j, 0, len(t) - 1)
    jm = np.clip(j - 1, 0, len(t) - 1)
    j = np.where(np.abs(t[jm] - t - delta) < np.abs(t[j] - t - delta), jm, j)
    i = np.arange(len(t))
    ok = (np.abs(t[j] - t[i] - delta) <= tol) & (j > i)
    if not ok.any():
        raise EvaluationError(f"no pose pair {delta} s apart: the trajectory spans only "
                              f"{t[-1] - t[0]:.3f} s")
    i, j = i[ok], j[ok]
    Re, Rt = pair.estimate.rotations, pair.truth.rotations
    re, rt = pair.estimate.r_G, pair.truth.r_G
    # relative motions in the frame of pose i: R_i^T R_j and R_i^T (r_j - r_i)
    dRe = Re[i].inv() * Re[j]
    dRt = Rt[i].inv() * Rt[j]
    dre = Re[i].inv().apply(re[j] - re[i])
    drt = Rt[i].inv().apply(rt[j] - rt[i])
    # E = dT_true^-1 dT_est: rotation dRt^T dRe, translation dRt^T (dre - drt)
    E_rot = dRt.inv() * dRe
    E_trans = dRt.inv().apply(dre - drt)
    return RpeResult(float(delta), rmse(E_trans), rmse(E_rot.magnitude()), int(len(i)))


def pose_nees(pair: AssociatedTrajectories) -> np.ndarray:
    """6-dof NEES (n,) of ``[e_r, e_theta_G]`` against the estimate's pose covariance.

    Chi-square(6) distributed for a consistent estimator. EvaluationError without covariance.
    """
    cov = pair.estimate.cov_pose
    if cov is None or not pair.estimate.has_covariance:
        raise EvaluationError(f"{pair.estimate.name} carries no pose covariance: NEES needs it")
    e = np.concatenate((position_error_G(pair), attitude_error_G(pair)), axis=1)
    try:
        sol = np.linalg.solve(cov, e[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        raise EvaluationError("a pose covariance is singular; NEES is undefined") from None
    return np.einsum("ni,ni->n", e, sol)


@dataclass(frozen=True)
class ThreeSigmaShares:
    """Shares of time [0..1]: per axis of [x, y, z, rot_x, rot_y, rot_z] the error inside
    ``3 sqrt(cov_ii)`` (6,), and jointly the NEES inside the 99.73% chi-square(dof) quantile,
    for the position (3 dof) and the whole pose (6 dof). Ideal: 0.9973 each."""

    per_axis: np.ndarray
    position_joint: float
    pose_joint: float


def three_sigma_shares(pair: AssociatedTrajectories) -> ThreeSigmaShares:
    """See :class:`ThreeSigmaShares`."""
    cov = pair.estimate.cov_pose
    if cov is None or not pair.estimate.has_covariance:
        raise EvaluationError(f"{pair.estimate.name} carries no pose covariance")
    e = np.concatenate((position_error_G(pair), attitude_error_G(pair)), axis=1)
    sig = np.sqrt(np.maximum(cov.diagonal(axis1=1, axis2=2), 0.0))
    per_axis = np.mean(np.abs(e) <= 3.0 * sig, axis=0)
    e_r = e[:, :3, None]
    nees_r = np.einsum("ni,ni->n", e[:, :3], np.linalg.solve(cov[:, :3, :3], e_r)[:, :, 0])
    nees = pose_nees(pair)
    p = THREE_SIGMA_PROBABILITY
    return ThreeSigmaShares(per_axis, float(np.mean(nees_r <= chi2.ppf(p, 3))),
                            float(np.mean(nees <= chi2.ppf(p, 6))))


@dataclass(frozen=True)
class BiasSeries:
    """IMU bias estimates over time: t (n,) [s], accel (n, 3) [m/s^2], gyro (n, 3) [rad/s], body
    axes (seed (3)-(6)); optional 1-sigma per axis of each (n, 3)."""

    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    accel_sigma: np.ndarray | None = None
    gyro_sigma: np.ndarray | None = None

    def check(self) -> None:
        """Raise EvaluationError saying why the data is invalid."""
        n = len(self.t)
        if n == 0:
            raise EvaluationError("bias series holds no samples")
        for label, a in (("accel", self.accel), ("gyro", self.gyro),
                         ("accel_sigma", self.accel_sigma), ("gyro_sigma", self.gyro_sigma)):
            if a is not None and np.shape(a) != (n, 3):
                raise EvaluationError(f"bias {label} must have shape ({n}, 3), got {np.shape(a)}")
            if a is not None and not np.all(np.isfinite(a)):
                raise EvaluationError(f"bias {label} is not finite")


def bias_errors(estimate: BiasSeries, truth: BiasSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t (n,), accel error (n, 3), gyro error (n, 3))``: estimate minus the truth
    interpolated onto the estimate's stamps (stamps outside the truth's span are dropped)."""
    estimate.check()
    truth.check()
    keep = (estimate.t >= truth.t[0]) & (estimate.t <= truth.t[-1])
    if not keep.any():
        raise EvaluationError("bias estimate and truth do not overlap in time")
    t = estimate.t[keep]
    ta = np.column_stack([np.interp(t, truth.t, truth.accel[:, k]) for k in range(3)])
    tg = np.column_stack([np.interp(t, truth.t, truth.gyro[:, k]) for k in range(3)])
    return t, estimate.accel[keep] - ta, estimate.gyro[keep] - tg


# ---- TUM trajectory files ------------------------------------------------------------------------
def write_tum(path: str | Path, traj: PoseTrajectory) -> Path:
    """Write ``t x y z qx qy qz qw`` lines (the TUM RGB-D format evo reads), full precision."""
    traj.check()
    path = Path(path)
    data = np.column_stack((traj.t, traj.r_G, traj.quat_xyzw))
    try:
        np.savetxt(path, data, fmt="%.17g", header="timestamp tx ty tz qx qy qz qw")
    except OSError as e:
        raise EvaluationError(f"cannot write TUM file {path}: {e.strerror}") from None
    return path


def read_tum(path: str | Path, name: str | None = None) -> PoseTrajectory:
    """Read a TUM trajectory file (``#`` comments allowed); EvaluationError if malformed."""
    path = Path(path)
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except OSError as e:
        raise EvaluationError(f"cannot read TUM file {path}: {e.strerror}") from None
    except ValueError as e:
        raise EvaluationError(f"TUM file {path} is malformed: {e}") from None
    if data.shape[1] != 8:
        raise EvaluationError(f"TUM file {path} must have 8 columns (t x y z qx qy qz qw), "
                              f"has {data.shape[1]}")
    traj = PoseTrajectory(data[:, 0], data[:, 1:4], data[:, 4:8], None, name or path.stem)
    traj.check()
    return traj


@dataclass
class TrajectoryMetrics:
    """Everything :func:`evaluate_pair` computes for one estimate against the truth."""

    n: int
    duration: float
    dropped: int
    ate: float
    ate_aligned: float
    rpe: dict[float, RpeResult]
    attitude_rmse: float
    attitude_max: float
    nees_mean: float | None = None
    shares: ThreeSigmaShares | None = None
    extra: dict[str, float] = field(default_factory=dict)


def evaluate_pair(pair: AssociatedTrajectories, rpe_deltas: tuple[float, ...] = (1.0, 10.0),
                  ) -> TrajectoryMetrics:
    """ATE (plain and aligned), RPE per delta (skipped, i.e. absent, when the run is shorter),
    attitude RMS/max [rad], and mean NEES with 3-sigma shares if a covariance is attached."""
    att = np.linalg.norm(attitude_error_G(pair), axis=1)
    rp = {}
    for d in rpe_deltas:
        if pair.estimate.t[-1] - pair.estimate.t[0] >= d:
            rp[d] = rpe(pair, d)
    m = TrajectoryMetrics(len(pair.estimate), float(pair.estimate.t[-1] - pair.estimate.t[0]),
                          pair.dropped, ate(pair),
                          ate_aligned(pair)[0] if len(pair.estimate) >= 3 else math.nan,
                          rp, rmse(att), float(att.max()))
    if pair.estimate.has_covariance:
        m.nees_mean = float(np.mean(pose_nees(pair)))
        m.shares = three_sigma_shares(pair)
    return m


__all__ += ["TrajectoryMetrics", "evaluate_pair"]
