"""IMU samples and marker frames in, states out: ordering, delayed frames, initialisation, resets.

This is the one object the ROS node, the offline ``fiducial_ins run`` and the tests all feed, so
they cannot disagree. Times are the sensors' own stamps [s].

Delayed frames. Images are detected while IMU samples keep arriving, so a marker frame usually
arrives after IMU samples newer than its stamp. The estimator keeps a short history (``history_s``)
of raw IMU samples and of the filter state after each step. A frame stamped ``t_f`` is applied at
``t_f`` exactly: restore the last state at or before ``t_f``, predict to ``t_f`` with the IMU
reading interpolated there, update, then replay the newer IMU samples. A frame newer than the last
IMU sample waits until the IMU passes its stamp. Frames older than the history are rejected
(counted as ``frame_older_than_history``).

Initialisation. The filter starts at the first frame that gives a pose fix: from
``init_min_markers`` or more markers solved together (:func:`.initialization.pose_from_markers`),
else from the best single marker's four corners (:func:`.initialization.best_single_marker_fix`,
the planar ambiguity resolved by the accelerometer's up direction), velocity zero with
``initial.velocity_sigma``. If the IMU stood still (:func:`.initialization.still_window`) over a
window before the start, the window's mean gyro gives the gyro bias, and, when the window ends at
the start, its mean specific force gives roll and pitch (:func:`.initialization.apply_still_window`).
Until then :meth:`add_imu` returns None and ``counters["init_waiting_for_markers"]`` counts the
frames that could not give a fix.

Recovery. A :class:`.recovery.RecoveryMonitor` watches every applied frame; when most markers
are gated frame after frame while the frames' own pose fixes agree, the filter restarts from those
fixes, keeping its biases with their covariance inflated by the initial one
(``counters["recoveries"]``, an event of kind ``recovery``).

Time jumps. An IMU stamp more than ``max_backward_jump_s`` before the last one (a bag restarted)
or after more than ``max_imu_gap_s`` of silence resets the estimator (logged in ``events``);
smaller backward steps and duplicates are rejected and counted, and short gaps are bridged by
the filter (``imu.max_dt``).
"""
from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from dataclasses import dataclass, replace
from typing import Callable, Deque

import numpy as np

from .adaptation import AdaptationSettings, ProcessNoiseAdapter
from .config import EstimatorConfig
from .ekf import Ekf, EkfSnapshot, FrameUpdate
from .initialization import (PoseFix, StillWindow, apply_still_window, best_single_marker_fix,
                             gravity_update, initial_state, pose_from_markers, still_window)
from .measurements import ImuSample, MarkerFrame
from .model import gravity_G
from .recovery import RecoveryMonitor
from .rotations import euler_to_D
from .state import ATT, BIAS_ACC, BIAS_GYR, N_STATE, POS

#: At a start in motion, the accelerometer's mean over 0.1 s is gravity plus an acceleration the
#: filter does not know yet: up to this much per axis (1-sigma) [m/s^2]. It still fixes a single
#: marker's tilt (several degrees off when the marker is small and seen face-on) to about 6 deg.
START_ACCEL_ALLOWANCE = 1.0
_BIASES = np.r_[BIAS_ACC, BIAS_GYR]            # both bias blocks, as state indices
_POSE = np.r_[POS, ATT]


@dataclass(frozen=True, slots=True)
class StateEstimate:
    """The filter's estimate at time t: x (15,) and P (15, 15). The arrays are read-only."""

    t: float
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True, slots=True)
class Event:
    """Something a user should be told about (a reset, an initialisation), at stamp t."""

    t: float
    kind: str
    message: str


def interpolate_imu(a: ImuSample, b: ImuSample, t: float) -> ImuSample:
    """The reading at ``a.t <= t <= b.t`` under the filter's first-order hold."""
    w = (t - a.t) / (b.t - a.t)
    return ImuSample(t, a.accel + w * (np.asarray(b.accel) - a.accel),
                     a.gyro + w * (np.asarray(b.gyro) - a.gyro))


class FusionEstimator:
    """Feeds an :class:`~.ekf.Ekf` in stamp order; see the module docstring."""

    def __init__(self, config: EstimatorConfig | None = None, *, history_s: float = 1.0,
                 init_min_markers: int = 3, max_backward_jump_s: float = 1.0,
                 max_imu_gap_s: float = 1.0, single_marker_start: bool = True,
                 recovery: bool = True, still_window_s: float = 1.0,
                 still_gyro_std: float = 0.1, still_accel_std: float = 0.3):
        self.config = config or EstimatorConfig.default()
        self.ekf = Ekf(self.config)
        self.history_s = float(history_s)
        self.init_min_markers = int(init_min_markers)
        self.max_backward_jump_s = float(max_backward_jump_s)
        self.max_imu_gap_s = float(max_imu_gap_s)
        self.counters: Counter[str] = Counter()
        self.events: Deque[Event] = deque(maxlen=200)
        self._imu: list[ImuSample] = []          # raw samples, stamp order, within the history
        self._imu_t: list[float] = []
        self._snaps: list[EkfSnapshot] = []      # filter state after each step, stamp order
        self._snap_t: list[float] = []
        self._pending: list[MarkerFrame] = []    # frames newer than the last IMU sample
        self.last_frame_update: FrameUpdate | None = None
        self.last_marker_update_t: float | None = None
        self.last_pose_fix: PoseFix | None = None
        self.single_marker_start = bool(single_marker_start)
        self._init_fix: PoseFix | None = None    # the fix to start from once the IMU passes it
        self.still_window_s = float(still_window_s)
        self.still_gyro_std = float(still_gyro_std)
        self.still_accel_std = float(still_accel_std)
        self.last_still: StillWindow | None = None
        self._still_checked_t = -math.inf
        self.recovery = RecoveryMonitor(self.config) if recovery else None
        self.last_recovery_t: float | None = None
        self.replayed_steps = 0                  # IMU steps re-run after delayed frames
        c = self.config
        #: process-noise adaptation (adapt.process_noise; None when off): see _adapt
        self.adapter = ProcessNoiseAdapter(AdaptationSettings(
            c.adapt_window, c.adapt_time_constant, *c.adapt_scale_bounds), c.map_position_sigma) \
            if c.adapt_process_noise else None
        #: called with every applied FrameUpdate (diagnostics and tests read NIS from it)
        self.on_frame_update: Callable[[FrameUpdate], None] | None = None

    # ---- state ----------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self.ekf.initialized

    @property
    def t(self) -> float | None:
        """Stamp of the latest IMU sample received (None before the first)."""
        return self._imu_t[-1] if self._imu_t else None

    def estimate(self) -> StateEstimate | None:
        if not self.ekf.initialized:
            return None
        return StateEstimate(self.ekf.t, _frozen(self.ekf.x), _frozen(self.ekf.P))

    def all_counters(self) -> Counter[str]:
        """Fusion-level and filter-level rejection/event counts by reason."""
        out = Counter(self.counters)
        out.update(self.ekf.counters)
        return out

    def _event(self, t: float, kind: str, message: str) -> None:
        self.events.append(Event(t, kind, message))

    def reset(self, reason: str = "reset requested", t: float | None = None) -> None:
        """Forget everything but the counters; the next good marker frame re-initialises."""
        self.ekf.reset()
        self._imu.clear()
        self._imu_t.clear()
        self._snaps.clear()
        self._snap_t.clear()
        self._pending.clear()
        self.last_frame_update = None
        self.last_marker_update_t = None
        self._init_fix = None
        self.last_still = None
        self._still_checked_t = -math.inf
        if self.recovery is not None:
            self.recovery.reset()
        self.counters["resets"] += 1
        self._event(math.nan if t is None else t, "reset", reason)

    # ---- IMU ------------------------------------------------------------------------------
    def add_imu(self, sample: ImuSample) -> StateEstimate | None:
        """Feed one IMU sample; returns the estimate at its stamp (None until initialised or when
        the sample is rejected)."""
        reason = self.ekf.check_imu(sample)
        if reason is not None:
            self.counters[reason] += 1
            return None
        last = self.t
        if last is not None:
            dt = sample.t - last
            if dt < -self.max_backward_jump_s:
                self.reset(f"time jumped back by {-dt:.3f} s (bag restarted?): estimator reset",
                           sample.t)
            elif dt <= 0.0:
                self.counters["imu_duplicate_stamp" if dt == 0.0 else "imu_out_of_order"] += 1
                return None
            elif dt > self.max_imu_gap_s:
                self.reset(f"no IMU data for {dt:.3f} s: estimator reset", sample.t)
        self._imu.append(sample)
        self._imu_t.append(sample.t)
        self._trim(sample.t)
        if not self.ekf.initialized:
            self._watch_still(sample.t)
            self._maybe_start()
            return self.estimate()
        res = self.ekf.predict(sample)
        if not res.accepted:        # cannot happen after the checks above; keep history consistent
            self._imu.pop()
            self._imu_t.pop()
            return None
        self._push_snapshot()
        while self._pending and self._pending[0].t <= sample.t:
            self._apply_frame(self._pending.pop(0))
        return self.estimate()

    def _push_snapshot(self) -> None:
        snap = self.ekf.snapshot()
        self._snaps.append(snap)
        self._snap_t.append(snap.t)

    def _trim(self, t_now: float) -> None:
        horizon = t_now - self.history_s
        # keep one sample at or before the horizon so that frames at the horizon interpolate
        k = bisect.bisect_right(self._imu_t, horizon) - 1
        if k > 64:
            del self._imu[:k], self._imu_t[:k]
        j = bisect.bisect_right(self._snap_t, horizon) - 1
        if j > 64:
            del self._snaps[:j], self._snap_t[:j]

    # ---- marker frames --------------------------------------------------------------------
    def add_markers(self, frame: MarkerFrame) -> FrameUpdate | None:
        """Feed one image's markers. Returns the update result when applied now, None when the
        frame waits for the IMU, initialised the filter, or was rejected (see counters)."""
        if not math.isfinite(frame.t):
            self.counters["frame_non_finite_stamp"] += 1
            return None
        frame = with_map_uncertainty(frame, self.config.map_position_sigma)
        if self.config.camera_time_offset:          # onto the IMU clock: t_IMU = t_cam + t_d
            frame = replace(frame, t=frame.t + self.config.camera_time_offset)
        if not self.ekf.initialized:
            self._try_initialize(frame)
            return None
        if frame.t > self.ekf.t:
            bisect.insort(self._pending, frame, key=lambda f: f.t)
            return None
        return self._apply_frame(frame)

    def _apply_frame(self, frame: MarkerFrame) -> FrameUpdate | None:
        k = bisect.bisect_right(self._snap_t, frame.t) - 1
        if k < 0:
            self.counters["frame_older_than_history"] += 1
            return None
        latest = self._snaps[-1]
        self.ekf.restore(self._snaps[k])
        if frame.t > self._snap_t[k]:
            i = bisect.bisect_right(self._imu_t, frame.t)      # first raw sample after frame.t
            self.ekf.predict(interpolate_imu(self._imu[i - 1], self._imu[i], frame.t))
        x_prior, P_prior = self.ekf.x, self.ekf.P
        fu = marker_update(self.ekf, frame)
        action = self.recovery.check(frame, fu) if self.recovery is not None else None
        self._adapt(frame, fu, x_prior, P_prior, action)
        if action is not None and action.kind == "inflate":
            self._inflate_biases(self.recovery.settings.inflate_fraction)
        if fu.n_accepted == 0 and action is None:   # nothing changed: leave the timeline as it was
            self.ekf.restore(latest)
        else:
            del self._snaps[k + 1:], self._snap_t[k + 1:]
            self._push_snapshot()
            self._replay_after(frame.t)
        self.last_frame_update = fu
        if self.on_frame_update is not None:
            self.on_frame_update(fu)
        if fu.n_accepted:
            self.last_marker_update_t = frame.t
        if action is not None and action.kind == "recover":
            self._recover(*action.fixes)
        return fu

    def _adapt(self, frame: MarkerFrame, fu: FrameUpdate, x_prior: np.ndarray,
               P_prior: np.ndarray, action) -> None:
        """Process-noise adaptation (:mod:`.adaptation`) from the applied frame's innovations
        against the prior ``x_prior``, ``P_prior``; the new scale applies to the filter's Q from
        the next predict on. A recovery action (bias inflation, restart) empties its window:
        recovery owns the transients, adaptation the steady level."""
        a = self.adapter
        if a is None:
            return
        if action is not None:
            a.hold()
        elif a.observe(frame, fu, x_prior, P_prior, self.config.D_CB):
            self.ekf.set_process_noise_scale(a.scale)

    def _inflate_biases(self, fraction: float) -> None:
        """Add ``fraction`` of the initial bias covariance to the current one (counted)."""
        b = np.ix_(_BIASES, _BIASES)
        P = self.ekf.P.copy()
        P[b] += fraction * self.config.initial_covariance()[b]
        self.ekf.P = P
        self.counters["bias_inflations"] += 1

    def _recover(self, previous: PoseFix, fix: PoseFix) -> None:
        """Restart from two agreeing pose fixes (velocity from their difference), keeping the
        bias estimates with their covariance plus the initial one."""
        b = np.ix_(_BIASES, _BIASES)
        x_b, P_b = self.ekf.x[_BIASES].copy(), self.ekf.P[b].copy()
        x0, P0 = initial_state(fix, self.config, previous, self._accel_G(fix))
        x0[_BIASES] = x_b
        P0[b] = P_b + self.config.initial_covariance()[b]
        reason = self.recovery.reason if self.recovery is not None else ""
        self.start(fix.t, x0, P0)
        self.counters["recoveries"] += 1
        self.last_recovery_t = fix.t
        self.last_marker_update_t = fix.t
        self._event(fix.t, "recovery",
                    f"filter diverged ({reason}): re-initialised from {fix.n_markers}-marker pose "
                    f"fixes, biases kept with inflated covariance")

    def _replay_after(self, t: float) -> None:
        for j in range(bisect.bisect_right(self._imu_t, t), len(self._imu)):
            self.ekf.predict(self._imu[j])
            self._push_snapshot()
            self.replayed_steps += 1

    def _try_initialize(self, frame: MarkerFrame) -> None:
        """A pose fix from this frame starts the filter at its stamp (module docstring)."""
        fix = None
        if len(frame.observations) >= self.init_min_markers:
            fix = pose_from_markers(frame, self.config, self.init_min_markers)
        if fix is None and self.single_marker_start:
            fix = best_single_marker_fix(frame, self.config, self._up_B(frame.t))
        if fix is None:
            self.counters["init_waiting_for_markers"] += 1
            return
        self._init_fix = fix
        self._maybe_start()

    def _maybe_start(self) -> None:
        """Start from the pending fix once the IMU has passed it (so the start does not depend
        on whether the frame or the IMU arrived first)."""
        fix = self._init_fix
        if fix is None or self.t is None or self.t < fix.t:
            return
        self._init_fix = None
        x0, P0 = initial_state(fix, self.config)
        still = self.last_still
        note = ""
        at_start = still is not None and fix.t - still.t_end <= 0.25
        if still is not None and fix.t - still.t_end <= 60.0:
            x0, P0 = apply_still_window(x0, P0, still, self.config.gravity, with_tilt=at_start)
            note = (f"; still IMU over {still.n} samples: gyro bias"
                    f"{' and roll/pitch' if at_start else ''} from it")
        if not at_start:
            up = self._up_B(fix.t)
            if up is not None:          # moving: gravity with an allowance for acceleration
                x0, P0 = gravity_update(x0, P0, up, np.eye(3) * START_ACCEL_ALLOWANCE ** 2,
                                        self.config.gravity)
        self.start(fix.t, x0, P0)
        self.last_pose_fix = fix
        self.last_marker_update_t = fix.t
        what = (f"{fix.n_markers} markers" if fix.n_markers > 1 else "one marker's corners")
        self._event(fix.t, "initialized",
                    f"initialised from {what} (position sigma "
                    f"{1000 * math.sqrt(max(fix.cov[0, 0], fix.cov[1, 1], fix.cov[2, 2])):.1f} mm, "
                    f"attitude sigma {math.degrees(math.sqrt(max(np.diag(fix.cov)[3:]))):.2f} deg)"
                    + note)

    def _body_imu(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Buffered IMU samples with t0 < t <= t1: stamps (n,), gyro and accel in B (n, 3)."""
        i0 = bisect.bisect_right(self._imu_t, t0)
        i1 = bisect.bisect_right(self._imu_t, t1)
        samples = self._imu[i0:i1]
        t = np.array(self._imu_t[i0:i1])
        if not samples:
            return t, np.zeros((0, 3)), np.zeros((0, 3))
        D_BI = self.config.D_BI
        gyro = np.array([s.gyro for s in samples], float) @ D_BI.T
        accel = np.array([s.accel for s in samples], float) @ D_BI.T
        return t, gyro, accel

    def _up_B(self, t: float) -> np.ndarray | None:
        """Mean specific force in B over the 0.1 s up to ``t``: 'up' when not accelerating."""
        _, _, accel = self._body_imu(t - 0.1, t + 1e-9)
        return accel.mean(axis=0) if len(accel) else None

    def _watch_still(self, t: float) -> None:
        """Before the start, every quarter window: is the IMU still over the last window?"""
        if t - self._still_checked_t < 0.25 * self.still_window_s:
            return
        self._still_checked_t = t
        ts, gyro, accel = self._body_imu(t - self.still_window_s, t)
        if len(ts) and ts[-1] - ts[0] >= 0.9 * self.still_window_s:
            w = still_window(ts, gyro, accel, self.config.gravity, self.still_gyro_std,
                             self.still_accel_std)
            if w is not None:
                self.last_still = w

    def _accel_G(self, fix: PoseFix) -> np.ndarray | None:
        """Acceleration in G at the fix from the buffered IMU (biases taken as 0), if it covers it."""
        i = bisect.bisect_right(self._imu_t, fix.t)
        if i == 0:
            return None
        s = self._imu[i - 1] if i == len(self._imu) else interpolate_imu(self._imu[i - 1],
                                                                          self._imu[i], fix.t)
        if abs(s.t - fix.t) > 0.05:
            return None
        D_BG = euler_to_D(fix.alpha)
        return D_BG.T @ (self.config.D_BI @ np.asarray(s.accel, float)) + gravity_G(self.config.gravity)

    def set_pose(self, t: float, r_G_BG: np.ndarray, alpha: np.ndarray, cov_pose: np.ndarray) -> None:
        """(Re)start at a given pose: ``cov_pose`` (6, 6) is the covariance of [r_G, alpha].
        Velocity restarts at 0; bias estimates are kept if the filter was running."""
        x0 = np.zeros(N_STATE)
        P0 = self.config.initial_covariance()
        if self.ekf.initialized:
            x0[_BIASES] = self.ekf.x[_BIASES]
            P0[np.ix_(_BIASES, _BIASES)] = self.ekf.P[np.ix_(_BIASES, _BIASES)]
        x0[POS], x0[ATT] = r_G_BG, alpha
        P0[np.ix_(_POSE, _POSE)] = np.asarray(cov_pose, float)
        self.start(t, x0, P0)
        self._event(t, "set_pose", "pose set externally")

    def start(self, t: float, x0: np.ndarray, P0: np.ndarray) -> None:
        """Start the filter at stamp ``t`` from ``x0`` (15,), ``P0`` (15, 15); buffered IMU samples
        after ``t`` are replayed."""
        i = bisect.bisect_right(self._imu_t, t)
        held = None
        if 0 < i < len(self._imu):
            held = interpolate_imu(self._imu[i - 1], self._imu[i], t)
        elif i > 0 and self._imu_t[i - 1] == t:
            held = self._imu[i - 1]
        self.ekf.initialize(t, x0, P0, held)
        self._init_fix = None
        if self.adapter is not None:
            self.adapter.restart(t)
        if self.recovery is not None:
            self.recovery.reset()
        self._snaps.clear()
        self._snap_t.clear()
        self._push_snapshot()
        self._pending = [f for f in self._pending if f.t > t]
        self._replay_after(t)

    # ---- reporting ------------------------------------------------------------------------
    def time_since_marker_update(self, now: float | None = None) -> float:
        """Seconds from the last accepted marker update to ``now`` (default: the latest IMU)."""
        now = self.t if now is None else now
        if self.last_marker_update_t is None or now is None:
            return math.inf
        return max(0.0, now - self.last_marker_update_t)


def marker_update(ekf: Ekf, frame: MarkerFrame) -> FrameUpdate:
    """One image's update: measurement (7) of every marker (or its corners, with
    ``update.measurement: corners``), then, if ``update.marker_yaw`` and fewer than three
    markers were accepted by their position, the in-plane rotation of those
    (:meth:`.ekf.Ekf.update_marker_yaw`): three or more positions observe yaw already (and
    computing it costs about as much as the position update), one or two leave it weak or
    unobserved. A marker measured by its corners has its whole attitude in them already, so it
    never gets the yaw term. ``frame`` already carries the map's uncertainty
    (:func:`with_map_uncertainty`). The RTS smoother's forward pass runs this same function."""
    fu = ekf.update(frame)
    if ekf.config.update_marker_yaw:
        accepted = {r.marker_id for r in fu.results if r.accepted and r.dof == 3}
        if 0 < len(accepted) < 3:
            ekf.update_marker_yaw([o for o in frame.observations if o.marker_id in accepted])
    return fu


def with_map_uncertainty(frame: MarkerFrame, sigma: float) -> MarkerFrame:
    """``frame`` with ``sigma^2 I`` added to every marker's R: an error of the mapped position
    r_G^{i/G} (isotropic, so the same in C) enters measurement (7) like measurement noise. (The
    corners' R gets it through their Jacobian, in the update: :func:`.corners.corner_noise`.)"""
    if sigma <= 0.0 or not frame.observations:
        return frame
    add = (sigma * sigma) * np.eye(3)
    return MarkerFrame(frame.t, tuple(replace(o, R_C=o.R_C + add) for o in frame.observations))


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only view: estimates share the filter's arrays, which it replaces, never edits."""
    v = a.view()
    v.flags.writeable = False
    return v
