"""Fixed-interval Rauch-Tung-Striebel smoother over a signal-level run: the accuracy limit of
this sensor set (IMU + markers) for the seed's model, against which the causal EKF is judged.

Forward pass: the project's :class:`~fiducial_ins_ros.core.ekf.Ekf`, fed exactly as
:class:`~fiducial_ins_ros.core.fusion.FusionEstimator` feeds it for in-order data (a frame
stamped between two IMU samples is applied at its own stamp with the IMU reading interpolated
there, by the fusion's own :func:`~fiducial_ins_ros.core.fusion.marker_update`, then the filter
predicts on to the next sample; a frame with no accepted marker leaves the timeline as it was;
the fusion's recovery policy is not part of it, and a study checks the two agree). At every step it stores the posterior ``x(k|k), P(k|k)``, the next prior
``x(k+1|k), P(k+1|k)`` and the transition matrix ``Phi_k`` of the same linearisation the EKF's
covariance predict used (:func:`~fiducial_ins_ros.core.model.F_matrix` at the start state and the
midpoint reading, :func:`~fiducial_ins_ros.core.model.transition_matrix`). No filter math is
repeated here: the priors and posteriors are the EKF's own.

Backward pass (Rauch, Tung, Striebel 1965; Bar-Shalom et al. 2001, section 8.6):

    C_k      = P(k|k) Phi_k^T P(k+1|k)^-1
    x(k|N)   = x(k|k) + C_k (x(k+1|N) - x(k+1|k))
    P(k|N)   = P(k|k) + C_k (P(k+1|N) - P(k+1|k)) C_k^T

with the Euler-angle differences wrapped to [-pi, pi).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.config import EstimatorConfig
from ..core.ekf import Ekf
from ..core.fusion import marker_update, with_map_uncertainty
from ..core.history import interpolate_imu
from ..core.measurements import ImuSample, MarkerFrame
from ..core.model import F_matrix, transition_matrix
from ..core.rotations import wrap_angle
from ..core.state import ATT, N_STATE
from ..sim.scenario import SignalRun
from .metrics import EvaluationError

__all__ = ["ForwardPass", "forward_pass", "rts_smooth", "SmootherResult", "smooth_run"]


@dataclass
class ForwardPass:
    """The EKF's record at every step node k = 0..n-1 (IMU stamps and applied frame stamps).

    t (n,) [s]; x_post (n, 15), P_post (n, 15, 15): after the update at node k (if any);
    x_prior, P_prior (n, 15)/(n, 15, 15): prediction to node k from node k-1 (node 0: the start);
    Phi (n, 15, 15): transition from node k-1 to k (Phi[0] = I); is_imu (n,) bool: node k is an
    IMU stamp (the estimator's output times).
    """

    t: np.ndarray
    x_post: np.ndarray
    P_post: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    Phi: np.ndarray
    is_imu: np.ndarray
    frames_applied: int


def _wrap_att(d: np.ndarray) -> np.ndarray:
    d[..., ATT] = wrap_angle(d[..., ATT])
    return d


def forward_pass(run: SignalRun, config: EstimatorConfig, x0: np.ndarray, P0: np.ndarray) -> ForwardPass:
    """Run the EKF over ``run`` from ``x0`` (15,), ``P0`` (15, 15) at the first IMU stamp, as
    :func:`fiducial_ins_ros.sim.scenario.run_filter` does with ``x0``/``P0``, recording every step."""
    ekf = Ekf(config)
    first = run.imu.sample(0)
    ekf.initialize(first.t, x0, P0, first)
    ts, xq, Pq, xp, Pp, Phis, imu_flag = [], [], [], [], [], [], []
    eye = np.eye(N_STATE)

    def node(prior_x, prior_P, Phi, is_imu):
        ts.append(ekf.t)
        xq.append(prior_x)
        Pq.append(prior_P)
        Phis.append(Phi)
        xp.append(ekf.x)
        Pp.append(ekf.P)
        imu_flag.append(is_imu)

    def predict(sample: ImuSample, is_imu: bool) -> None:
        snap = ekf.snapshot()
        dt = sample.t - snap.t
        if dt > config.imu_max_dt:
            raise EvaluationError(f"IMU gap of {dt:.3f} s at t = {snap.t:.3f} s: the smoother "
                                  "supports gap-free IMU data only")
        u1 = tuple((config.D_BI @ np.asarray(sample.accel, float)).tolist()
                   + (config.D_BI @ np.asarray(sample.gyro, float)).tolist())
        u0 = snap.u_last if snap.u_last is not None else u1
        Phi = transition_matrix(F_matrix(snap.x, [(a + b) * 0.5 for a, b in zip(u0, u1)]), dt)
        res = ekf.predict(sample)
        if not res.accepted:
            raise EvaluationError(f"the EKF rejected the IMU sample at t = {sample.t}: {res.reason}")
        node(ekf.x, ekf.P, Phi, is_imu)

    node(ekf.x, ekf.P, eye, True)
    pending: list[MarkerFrame] = []
    prev = first
    frames_applied = 0
    for item in run.events():
        if isinstance(item, ImuSample):
            if item.t == first.t:
                continue
            for fr in pending:                   # frames stamped inside (prev.t, item.t)
                before = ekf.snapshot()
                n_before = len(ts)
                predict(interpolate_imu(prev, item, fr.t), False)
                if marker_update(ekf, fr).n_accepted == 0:
                    ekf.restore(before)          # as FusionEstimator: timeline unchanged
                    for lst in (ts, xq, Pq, Phis, xp, Pp, imu_flag):
                        del lst[n_before:]
                else:
                    xp[-1], Pp[-1] = ekf.x, ekf.P
                    frames_applied += 1
            pending.clear()
            predict(item, True)
            prev = item
        else:
            if item.t < ekf.t:
                continue                         # before the start
            item = with_map_uncertainty(item, config.map_position_sigma)
            if item.t == ekf.t:
                if marker_update(ekf, item).n_accepted:
                    xp[-1], Pp[-1] = ekf.x, ekf.P
                    frames_applied += 1
            else:
                pending.append(item)
    return ForwardPass(np.array(ts), np.array(xp), np.array(Pp), np.array(xq), np.array(Pq),
                       np.array(Phis), np.array(imu_flag), frames_applied)


@dataclass
class SmootherResult:
    """Smoothed states x (n, 15) and covariances P (n, 15, 15) at the forward pass's nodes."""

    t: np.ndarray
    x: np.ndarray
    P: np.ndarray
    is_imu: np.ndarray


def rts_smooth(fp: ForwardPass) -> SmootherResult:
    """The RTS backward pass (module docstring) over a :class:`ForwardPass`."""
    n = len(fp.t)
    if n == 0:
        raise EvaluationError("the forward pass is empty: nothing to smooth")
    xs = np.empty_like(fp.x_post)
    Ps = np.empty_like(fp.P_post)
    xs[-1], Ps[-1] = fp.x_post[-1], fp.P_post[-1]
    for k in range(n - 2, -1, -1):
        P_kk = fp.P_post[k]
        P_pred = fp.P_prior[k + 1]
        # C = P(k|k) Phi^T P(k+1|k)^-1, via a solve with the symmetric prior
        C = np.linalg.solve(P_pred, fp.Phi[k + 1] @ P_kk).T
        dx = _wrap_att(xs[k + 1] - fp.x_prior[k + 1])
        xs[k] = fp.x_post[k] + C @ dx
        Pk = P_kk + C @ (Ps[k + 1] - P_pred) @ C.T
        Ps[k] = 0.5 * (Pk + Pk.T)
    phi, psi = ATT.start, ATT.start + 2
    xs[:, phi], xs[:, psi] = wrap_angle(xs[:, phi]), wrap_angle(xs[:, psi])
    return SmootherResult(fp.t, xs, Ps, fp.is_imu)


def smooth_run(run: SignalRun, config: EstimatorConfig, x0: np.ndarray, P0: np.ndarray,
               ) -> tuple[ForwardPass, SmootherResult]:
    """Forward EKF pass and RTS smoother over ``run`` from ``(x0, P0)`` at its first IMU stamp."""
    fp = forward_pass(run, config, x0, P0)
    return fp, rts_smooth(fp)
