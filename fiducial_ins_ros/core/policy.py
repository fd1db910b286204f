"""What the estimator does about its inputs' and its own faults: resets, recoveries, adaptation.

Time jumps. An IMU stamp more than ``time.max_backward_jump`` before the last one (a bag
restarted) or after more than ``time.max_imu_gap`` of silence resets the estimator (logged as
an event); smaller backward steps and duplicates are rejected and counted, and short gaps are
bridged by the filter (``imu.max_dt``).

Divergence. A :class:`.recovery.RecoveryMonitor` watches every applied frame; when most markers
are gated frame after frame while the frames' own pose fixes agree, the filter restarts from
those fixes, keeping its biases with their covariance inflated by the initial one; when the
accepted markers' innovations are persistently too large, the bias covariance is inflated.

Adaptation. With ``adapt.process_noise`` a :class:`.adaptation.ProcessNoiseAdapter` scales Q
from the innovations of every applied frame; a recovery action empties its window (recovery
owns the transients, adaptation the steady level).
"""
from __future__ import annotations

import numpy as np

from .adaptation import ProcessNoiseAdapter
from .config import EstimatorConfig
from .ekf import Ekf, FrameUpdate, position_innovations
from .initialization import PoseFix, initial_state
from .measurements import MarkerFrame
from .model import gravity_G
from .recovery import Action, RecoveryMonitor
from .rotations import euler_to_D
from .state import BIAS_ACC, BIAS_GYR
from .time_offset import TimeOffset, augmented

_BIASES = np.r_[BIAS_ACC, BIAS_GYR]            # both bias blocks, as state indices
_BIAS_BLOCK = np.ix_(_BIASES, _BIASES)


def imu_stamp_verdict(dt: float, config: EstimatorConfig) -> tuple[str | None, str | None]:
    """For an IMU sample ``dt`` [s] after the last one: ``(reset_reason, rejection)``, either
    or both None (module docstring, time jumps)."""
    if dt < -config.max_backward_jump_s:
        return f"time jumped back by {-dt:.3f} s (bag restarted?): estimator reset", None
    if dt <= 0.0:
        return None, "imu_duplicate_stamp" if dt == 0.0 else "imu_out_of_order"
    if dt > config.max_imu_gap_s:
        return f"no IMU data for {dt:.3f} s: estimator reset", None
    return None, None


def with_biases_of(ekf: Ekf, x0: np.ndarray, P0: np.ndarray, inflate: bool
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``x0``, ``P0`` with the running filter's bias estimates and their covariance (plus the
    initial one with ``inflate``: a diverged filter's biases are suspect)."""
    x0, P0 = x0.copy(), P0.copy()
    x0[_BIASES] = ekf.x[_BIASES]
    P0[_BIAS_BLOCK] = ekf.P[_BIAS_BLOCK]
    if inflate:
        P0[_BIAS_BLOCK] += ekf.config.initial_covariance()[_BIAS_BLOCK]
    return x0, P0


class FaultPolicy:
    """Divergence recovery and process-noise adaptation around the frames the filter applies
    (module docstring); ``counters`` gets ``bias_inflations``. ``recovery`` False: no
    divergence monitor (the tuner's objective, which its discrete restarts would make jump)."""

    def __init__(self, config: EstimatorConfig, counters, recovery: bool = True):
        self.config = config
        self.counters = counters
        self.recovery = RecoveryMonitor(config) if recovery else None
        #: process-noise adaptation (adapt.process_noise; None when off)
        self.adapter = ProcessNoiseAdapter(config) if config.adapt_process_noise else None

    def restart(self, t: float) -> None:
        """The filter (re)started at ``t``."""
        if self.adapter is not None:
            self.adapter.restart(t)
        self.forget()

    def forget(self) -> None:
        """The estimator was reset: the monitor's frames are of another timeline."""
        if self.recovery is not None:
            self.recovery.reset()

    def after_update(self, ekf: Ekf, frame: MarkerFrame, fu: FrameUpdate, x_prior: np.ndarray,
                     P_prior: np.ndarray, time_offset: TimeOffset | None = None,
                     motion=None) -> Action | None:
        """Watch the update ``fu`` of ``frame`` (from the prior ``x_prior``, ``P_prior``, and
        with t_d estimated its prior ``time_offset`` and the update's ``motion``,
        :meth:`.ekf.Ekf.motion`): adapt Q, inflate the bias covariance when asked; the monitor's
        action (a ``recover`` is the caller's to carry out, :meth:`recovery_start`). With t_d
        both judge the frame on the augmented prior the update used (:func:`.time_offset.
        augmented`, :func:`.ekf.position_innovations`)."""
        P_post = ekf.P
        if time_offset is not None:       # the prior and the posterior both with t_d appended
            x_prior, P_prior = augmented(x_prior, P_prior, time_offset)
            P_post = augmented(ekf.x, ekf.P, ekf.time_offset)[1]
        inn = self._accepted_innovations(frame, fu, x_prior, P_prior, motion)
        action = (self.recovery.check(frame, fu, (x_prior, P_prior), inn)
                  if self.recovery is not None else None)
        a = self.adapter
        if a is not None:
            if action is not None:
                a.hold()
            elif a.observe(frame, fu, x_prior, P_prior, self.config.D_CB, inn, P_post):
                ekf.set_process_noise_scale(a.scale)
        if action is not None and action.kind == "inflate":
            self._inflate_biases(ekf)
        return action

    def _accepted_innovations(self, frame: MarkerFrame, fu: FrameUpdate, x_prior: np.ndarray,
                              P_prior: np.ndarray, motion=None):
        """Measurement (7)'s ``(nu, S, H)`` of the accepted markers at the prior
        (:func:`.ekf.position_innovations`; t_d appended and its ``motion`` when estimated),
        computed once for the monitor and the adaptation (both judge every marker by it); None
        when neither needs them."""
        accepted = [o for r, o in zip(fu.results, frame.observations) if r.accepted]
        need = ((self.adapter is not None and accepted)
                or (self.recovery is not None
                    and any(r.accepted and r.dof != 3 for r in fu.results)))
        if not need:
            return None
        return position_innovations(x_prior, P_prior, accepted, self.config.D_CB,
                                    self.config.r_B_CB, motion)

    def _inflate_biases(self, ekf: Ekf) -> None:
        """Add ``recovery.inflate_fraction`` of the initial bias covariance to the current one."""
        P = ekf.P.copy()
        P[_BIAS_BLOCK] += (self.config.recovery.inflate_fraction
                           * self.config.initial_covariance()[_BIAS_BLOCK])
        ekf.P = P
        self.counters["bias_inflations"] += 1

    def recovery_start(self, ekf: Ekf, previous: PoseFix, fix: PoseFix,
                       accel_B: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The state to restart from two agreeing pose fixes (velocity from their difference,
        the acceleration from ``accel_B``, a raw IMU reading at the fix, if there is one),
        keeping the bias estimates with their covariance plus the initial one."""
        accel_G = None
        if accel_B is not None:
            D_BG = euler_to_D(fix.alpha)
            accel_G = (D_BG.T @ (self.config.D_BI @ np.asarray(accel_B, float))
                       + gravity_G(self.config.gravity))
        x0, P0 = initial_state(fix, self.config, previous, accel_G)
        return with_biases_of(ekf, x0, P0, inflate=True)
