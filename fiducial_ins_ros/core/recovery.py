"""Divergence detection and automatic recovery (issue 11): the policy, apart from the filter.

A filter whose state has left the truth gates every marker it sees, frame after frame: the
markers are fine, the prediction is not. :class:`RecoveryMonitor` watches the applied frames and
says when to re-initialise (its numbers, named below by their
:class:`~.config.RecoverySettings` fields, are the ``recovery.`` keys of the configuration;
:mod:`.policy` carries out what it asks):

* *most* of a frame's usable markers gated (more than ``fail_fraction``) for ``min_frames``
  frames in a row, or the windowed NIS per degree of freedom of the accepted markers above
  ``max_window_nis`` over the last ``window_frames`` frames (its chi-square band is about
  0.7-1.4 for 15 frames of a few markers; each marker counts by its position's NIS, 3 dof,
  also where the corners measured it: :func:`position_nis`), and
* a fresh pose fix from those same frames is self-consistent: at least two markers support it
  (``init.min_markers`` (3) or more solved together with their residuals inside the gate, or
  two single-marker fixes that agree), and the fixes of the last two failing frames agree with each other; after
  ``min_frames_single`` failing frames in a row a frame that shows one marker only may give it
  (a sparse map: there a diverged filter may not see two markers at once for a long time).

The second condition is what keeps one wrong map entry (issue 6 case 7) from firing it: among
others it is a minority of the frame (not failing), beside one other marker the two
single-marker fixes disagree, and alone in view it must be all the filter sees, and gated, for
``min_frames_single`` frames (half a second at 30 Hz) before it counts. After a recovery the monitor
waits ``holdoff_s`` before it may fire again, twice as long after each recovery that followed
the previous one within five hold-off times (up to ``max_holdoff_s``), so it cannot oscillate.

What PX4's EKF2 does, and what was taken: EKF2 counts the time since each aiding source last
passed its innovation test; when external-vision position has failed its test continuously for
longer than ``EKF2_NOAID_TOUT`` / ``reset_timeout_max`` (several seconds) while it is the only
aiding source, it resets the position (and velocity) states to the vision measurement and keeps
the rest of the state, bumping the reset counters that downstream consumers read. Taken: reset to
the measurement after persistent innovation-test failure, keep the biases (here with their
covariance inflated, since a diverged filter's biases are suspect), count every reset and report
it. Not taken: the fixed timeout alone, because markers give a full pose fix whose own
consistency can be checked, and a timeout of seconds is long at the speeds of issue 11's tests
(2 s to recover), so the trigger is a few frames of failure plus a self-consistent fix.
"""
from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from .config import EstimatorConfig
from .ekf import FrameUpdate, position_innovations
from .initialization import PoseFix, pose_from_markers, pose_from_single_marker
from .measurements import MarkerFrame
from .rotations import euler_to_D, wrap_angle
from .state import FIX_ATT, FIX_POS
from .update_kernel import gate_blocks_c


class Action(NamedTuple):
    """What the monitor asks for: ``"inflate"`` the bias covariance (by ``inflate_fraction`` of
    the initial one) or ``"recover"`` from ``fixes`` (previous, latest)."""

    kind: str
    fixes: tuple[PoseFix, PoseFix] | None = None


def chi2_upper(dof: float, z: float) -> float:
    """Upper quantile of chi-square with ``dof`` degrees of freedom at ``z`` standard normal
    deviates (Wilson-Hilferty: within a few per cent for dof >= 3, ample for a trigger)."""
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


def position_nis(x: np.ndarray, P: np.ndarray, observations, config: EstimatorConfig
                 ) -> np.ndarray:
    """The NIS (q,) of measurement (7) (each marker's position, 3 dof) of ``observations``
    against the state ``x``, ``P`` (:func:`.ekf.position_innovations`). Where a marker is
    measured by its corners (8 dof) the monitor uses this instead of the update's own NIS: an
    attitude or gyro-bias error shows in the position as much as in the corners, but the
    corners' other five degrees of freedom add their chi-square spread without adding to the
    signal, so the window's NIS per dof rises about half as much (a 0.1 rad/s gyro bias step
    then went unnoticed for more than 2 s)."""
    nu, S, _ = position_innovations(x, P, observations, config.D_CB, config.r_B_CB)
    return gate_blocks_c(np.ascontiguousarray(S), np.ascontiguousarray(nu), math.inf)[0]


def supported_fix(frame: MarkerFrame, config: EstimatorConfig,
                  allow_single: bool = False) -> PoseFix | None:
    """A pose fix of the frame that at least two of its markers support, else None: the
    multi-marker solution (>= ``init.min_markers``, outliers dropped, residuals inside the gate),
    or two single-marker fixes whose poses agree within their covariances (chi-square, 6 dof, at the
    filter's gate probability scaled to 6 dof), fused by their information. With
    ``allow_single``, a frame that shows one marker only gives that marker's fix."""
    fix = pose_from_markers(frame, config, config.init_min_markers)
    if fix is not None and fix.n_markers >= config.init_min_markers:
        return fix
    singles = [f for f in (pose_from_single_marker(frame.t, o, config) for o in frame.observations)
               if f is not None]
    best, gate_6 = None, config.gate_nis_dof(6)
    for i in range(len(singles)):
        for j in range(i + 1, len(singles)):
            a, b = singles[i], singles[j]
            d = np.concatenate((a.r_G_BG - b.r_G_BG, wrap_angle(a.alpha - b.alpha)))
            S = a.cov + b.cov
            try:
                m2 = float(d @ np.linalg.solve(S, d))
            except np.linalg.LinAlgError:
                continue
            if m2 > gate_6:
                continue
            Ia, Ib = np.linalg.inv(a.cov), np.linalg.inv(b.cov)
            cov = np.linalg.inv(Ia + Ib)
            x_a = np.concatenate((a.r_G_BG, a.alpha))
            x = cov @ (Ia @ x_a + Ib @ (x_a - d))          # x_a - d: b on a's branch of angles
            cand = PoseFix(frame.t, x[FIX_POS], x[FIX_ATT], 0.5 * (cov + cov.T), 2, 0.0)
            if best is None or (np.trace(cand.cov[FIX_POS, FIX_POS])
                                < np.trace(best.cov[FIX_POS, FIX_POS])):
                best = cand
    if best is None and allow_single and len(frame.observations) == 1 and singles:
        return singles[0]
    return best


class RecoveryMonitor:
    """Fed every applied frame with its update result; :meth:`check` returns an
    :class:`Action` or None.

    Besides recovery, a softer response: when the accepted markers' windowed NIS is above its
    chi-square quantile at ``inflate_tail_z`` standard normal deviates (about 1e-6; their
    innovations are consistently larger than the filter expects, but not so large that the gate
    rejects them: an unmodelled bias step does this) the bias covariance is inflated once per
    window, so that the markers can move the biases again. On the realistic profile with its
    corner noise measured, the fault-free window NIS per dof stays below 1.1 (quantile: 1.35 for
    the 450 dof of a dense map's window); a 0.1 rad/s gyro bias step lifts it to 1.5-2.0
    (test/core/test_recovery.py)."""

    def __init__(self, config: EstimatorConfig):
        self.config = config
        self.settings = config.recovery
        self._failed = 0
        self._window: deque[tuple[float, int]] = deque(maxlen=self.settings.window_frames)
        self._fixes: deque[PoseFix] = deque(maxlen=2)
        self._last_recovery_t = -np.inf
        self._holdoff = self.settings.holdoff_s
        self.reason = ""

    def reset(self) -> None:
        self._failed = 0
        self._window.clear()
        self._fixes.clear()

    def _accepted_nis(self, usable, prior, innovations=None) -> tuple[float, int]:
        """(NIS, dof) of the accepted markers among ``usable`` (result, observation) pairs:
        those measured by their corners by their position's NIS when ``prior`` is given
        (from ``innovations``, :meth:`check`, when the caller has them)."""
        accepted = [(r, o) for r, o in usable if r.accepted]
        own = [r for r, _ in accepted if r.dof == 3 or prior is None]
        nis, dof = sum(r.nis for r in own), sum(r.dof for r in own)
        if len(own) == len(accepted):
            return nis, dof
        if innovations is None:
            by_corners = [o for r, o in accepted if r.dof != 3]
            nis += float(position_nis(prior[0], prior[1], by_corners, self.config).sum())
        else:
            rows = [k for k, (r, _) in enumerate(accepted) if r.dof != 3]
            nu, S = innovations[0][rows], innovations[1][rows]
            nis += float(gate_blocks_c(S, nu, math.inf)[0].sum())
        return nis, dof + 3 * (len(accepted) - len(own))

    def check(self, frame: MarkerFrame, fu: FrameUpdate,
              prior: tuple[np.ndarray, np.ndarray] | None = None,
              innovations=None) -> Action | None:
        """``prior``: the state and covariance the frame was applied to (with t_d estimated,
        the update's augmented prior, and ``innovations`` given); with it, markers
        measured by their corners count in the window by their position's NIS
        (:func:`position_nis`). ``innovations``: measurement (7)'s ``(nu, S, H)`` of the
        frame's accepted markers at that prior, in their order, if the caller has them."""
        s = self.settings
        usable = [(r, o) for r, o in zip(fu.results, frame.observations)
                  if r.accepted or r.reason == "marker_gated"]
        if not usable:
            return None
        gated = sum(1 for r, _ in usable if not r.accepted)
        # the window holds the accepted markers' NIS: a gated outlier (one wrong map entry) is
        # the gate's business, a filter that accepts markers far outside their band is not fine
        self._window.append(self._accepted_nis(usable, prior, innovations))
        failing = gated > s.fail_fraction * len(usable)
        self._failed = self._failed + 1 if failing else 0
        nis, dof = map(sum, zip(*self._window))
        window_high = (len(self._window) == s.window_frames and dof > 0
                       and nis / dof > s.max_window_nis)
        if not failing and not window_high:
            self._fixes.clear()
            if (len(self._window) == s.window_frames and dof > 0
                    and nis > chi2_upper(dof, s.inflate_tail_z)):
                self._window.clear()              # once per window
                return Action("inflate")
            return None
        # one marker alone is trusted only after three times as long a failure: over a sparse
        # map a diverged filter may see no two markers at once for a long time, and a lone wrong
        # map entry is then indistinguishable from drift
        single = self._failed >= s.min_frames_single
        fix = supported_fix(frame, self.config, allow_single=single)
        if fix is None:
            self._fixes.clear()
            return None
        self._fixes.append(fix)
        since = frame.t - self._last_recovery_t
        if since < self._holdoff:
            return None
        if not (self._failed >= s.min_frames or window_high) or len(self._fixes) < 2:
            return None
        a, b = self._fixes
        dr = float(np.linalg.norm(b.r_G_BG - a.r_G_BG))
        dR = euler_to_D(b.alpha) @ euler_to_D(a.alpha).T
        angle = float(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))
        if dr > s.fix_agreement_m or angle > s.fix_agreement_rad:
            return None
        self.reason = (f"{self._failed} frames in a row with most markers gated"
                       if self._failed >= s.min_frames else
                       f"NIS per dof {nis / dof:.1f} over the last {len(self._window)} frames")
        # a recovery soon after the last one did not hold: wait twice as long before the next
        self._holdoff = (min(s.holdoff_growth * self._holdoff, s.max_holdoff_s)
                         if since < s.holdoff_reset_after * self._holdoff else s.holdoff_s)
        self._last_recovery_t = frame.t
        self.reset()
        return Action("recover", (a, b))
