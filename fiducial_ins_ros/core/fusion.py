"""IMU samples and marker frames in, states out: the estimator the node, ``fiducial_ins run``
and the tests all feed, so they cannot disagree. Times are the sensors' own stamps [s].

:class:`FusionEstimator` is a composition of four parts, each with its module:

* the :class:`~.ekf.Ekf` (predict (8), update (7)/(9));
* :class:`~.history.FilterHistory`: IMU samples and filter states over ``history.seconds``, so a
  delayed frame is applied at its own stamp (roll back, update, replay). A frame newer than the
  last IMU sample waits until the IMU passes its stamp; frames older than the history are
  rejected (counted as ``frame_older_than_history``);
* :class:`~.startup.Startup`: the first pose fix and the IMU before it give the initial state;
  until then :meth:`FusionEstimator.add_imu` returns None and
  ``counters["init_waiting_for_markers"]`` counts the frames that could not give a fix;
* :class:`~.policy.FaultPolicy` and :func:`~.policy.imu_stamp_verdict`: resets on time jumps,
  recovery from divergence (``counters["recoveries"]``, an event of kind ``recovery``), bias
  inflation and process-noise adaptation.

Their numbers are the ``history.``, ``init.``, ``time.``, ``recovery.`` and ``adapt.`` keys of
the one :class:`~.config.EstimatorConfig`.
"""
from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from dataclasses import dataclass, replace
from operator import attrgetter
from typing import Callable, Deque

import numpy as np

from .config import EstimatorConfig
from .ekf import Ekf, FrameUpdate
from .history import FilterHistory
from .initialization import PoseFix
from .measurements import ImuSample, MarkerFrame, replace_observation
from .policy import FaultPolicy, imu_stamp_verdict, with_biases_of
from .preview import WaitingFramesPreview
from .startup import Startup, describe_start
from .state import ATT, N_STATE, POS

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


class FusionEstimator:
    """Feeds an :class:`~.ekf.Ekf` in stamp order; see the module docstring."""

    def __init__(self, config: EstimatorConfig | None = None, *, recovery: bool = True):
        self.config = config or EstimatorConfig.default()
        self.ekf = Ekf(self.config)
        self.history = FilterHistory(self.ekf, self.config.history_s,
                                     self.config.history_extra_samples)
        self.startup = Startup(self.config, self.history)
        self.counters: Counter[str] = Counter()
        self.policy = FaultPolicy(self.config, self.counters, recovery)
        self.events: Deque[Event] = deque(maxlen=200)
        self._pending: list[MarkerFrame] = []    # frames newer than the last IMU sample
        #: with t_d estimated a frame waits until the IMU has passed the window of the gyro mean
        #: in t_d's Jacobian (:mod:`.time_offset`), so that the window is centred on it
        self._wait = (self.config.camera_time_offset_rate_window
                      if self.config.camera_estimate_time_offset else 0.0)
        #: the output while frames wait (:mod:`.preview`); ``_generation`` counts the filter's
        #: changes other than IMU steps, after which the preview is rebuilt
        self.preview = (WaitingFramesPreview(Ekf(preview_config(self.config)), self.history,
                                             marker_update)
                        if self._wait > 0.0 else None)
        self._generation = 0
        self._preview_out: StateEstimate | None = None
        self._preview_generation = -1
        self.last_frame_update: FrameUpdate | None = None
        self.last_marker_update_t: float | None = None
        self.last_pose_fix: PoseFix | None = None
        self.last_recovery_t: float | None = None
        #: called with every applied FrameUpdate (diagnostics and tests read NIS from it)
        self.on_frame_update: Callable[[FrameUpdate], None] | None = None

    # ---- state ----------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self.ekf.initialized

    @property
    def t(self) -> float | None:
        """Stamp of the latest IMU sample received (None before the first)."""
        return self.history.latest_t

    @property
    def recovery(self):
        """The divergence monitor (:class:`.recovery.RecoveryMonitor`), None when off."""
        return self.policy.recovery

    @property
    def adapter(self):
        """The process-noise adaptation (:class:`.adaptation.ProcessNoiseAdapter`); None: off."""
        return self.policy.adapter

    @property
    def last_still(self):
        """The last still IMU window before the start (:class:`.initialization.StillWindow`)."""
        return self.startup.last_still

    @property
    def replayed_steps(self) -> int:
        """IMU steps re-run after delayed frames."""
        return self.history.replayed_steps

    def estimate(self) -> StateEstimate | None:
        """The estimate at the latest IMU sample: the filter's, or while frames wait for t_d's
        gyro window, the filter's with them applied ahead (:mod:`.preview`)."""
        if not self.ekf.initialized:
            return None
        out = self._preview_out
        if out is not None and self._preview_generation == self._generation:
            return out
        return StateEstimate(self.ekf.t, _frozen(self.ekf.x), _frozen(self.ekf.P))

    def _update_preview(self, t: float) -> None:
        """The preview at IMU stamp ``t`` from the waiting frames the IMU has reached."""
        self._preview_out = None
        if self.preview is None:
            return
        ready = self._pending[:bisect.bisect_right(self._pending, t, key=attrgetter("t"))]
        if self.preview.ekf.process_noise_scale != self.ekf.process_noise_scale:
            self.preview.ekf.set_process_noise_scale(self.ekf.process_noise_scale)  # adaptation
        snap = self.preview.update(ready, self._generation)
        if snap is not None:
            self._preview_out = StateEstimate(snap.t, _frozen(snap.x), _frozen(snap.P))
            self._preview_generation = self._generation

    def all_counters(self) -> Counter[str]:
        """Fusion-level and filter-level rejection/event counts by reason."""
        out = Counter(self.counters)
        out.update(self.ekf.counters)
        return out

    def _event(self, t: float, kind: str, message: str) -> None:
        self.events.append(Event(t, kind, message))

    def reset(self, reason: str = "reset requested", t: float | None = None) -> None:
        """Forget everything but the counters; the next good marker frame re-initialises."""
        self._generation += 1
        self.ekf.reset()
        self.history.clear()
        self._pending.clear()
        self.last_frame_update = None
        self.last_marker_update_t = None
        self.startup.reset()
        self.policy.forget()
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
        last = self.history.latest_t
        if last is not None:
            reset, rejection = imu_stamp_verdict(sample.t - last, self.config)
            if rejection is not None:
                self.counters[rejection] += 1
                return None
            if reset is not None:
                self.reset(reset, sample.t)
        self.history.add_sample(sample)
        if not self.ekf.initialized:
            self.startup.watch_still(sample.t)
            self._maybe_start()
            return self.estimate()
        if not self.history.step(sample):   # cannot happen after the checks above
            return None
        while self._pending and self._pending[0].t + self._wait <= sample.t:
            self._apply_frame(self._pending.pop(0))
        if self.preview is not None:          # without one there is never a preview to drop
            self._update_preview(sample.t)
        return self.estimate()

    # ---- marker frames --------------------------------------------------------------------
    def camera_shift(self) -> float:
        """t_d [s], what a camera stamp gets added to reach the IMU clock now: the estimate
        (:mod:`.time_offset`) or ``camera.time_offset``."""
        td = self.ekf.time_offset
        return self.config.camera_time_offset if td is None else td.mean

    def add_markers(self, frame: MarkerFrame) -> FrameUpdate | None:
        """Feed one image's markers. Returns the update result when applied now, None when the
        frame waits for the IMU, initialised the filter, or was rejected (see counters)."""
        if not math.isfinite(frame.t):
            self.counters["frame_non_finite_stamp"] += 1
            return None
        frame = with_map_uncertainty(frame, self.config.map_position_sigma)
        shift = self.camera_shift()
        if shift:                                   # onto the IMU clock: t_IMU = t_cam + t_d
            frame = replace(frame, t=frame.t + shift, time_offset=frame.time_offset + shift)
        if not self.ekf.initialized:
            if self.startup.offer(frame):
                self._maybe_start()
            else:
                self.counters["init_waiting_for_markers"] += 1
            return None
        if frame.t + self._wait > self.ekf.t:
            bisect.insort(self._pending, frame, key=lambda f: f.t)
            return None
        return self._apply_frame(frame)

    def _apply_frame(self, frame: MarkerFrame) -> FrameUpdate | None:
        """The frame's update at its stamp (:mod:`.history`), watched by the policy."""
        self._generation += 1
        latest = self.history.roll_back(frame.t)
        if latest is None:
            self.counters["frame_older_than_history"] += 1
            return None
        # the prior, t_d's included, and t_d's motion: the policy judges the frame by them
        x_prior, P_prior, td_prior = self.ekf.x, self.ekf.P, self.ekf.time_offset
        rate = None
        if td_prior is not None:
            rate = self.history.mean_body_rate(frame.t, self._wait, self.config.D_BI)
        motion = self.ekf.motion(frame, rate)
        fu = marker_update(self.ekf, frame, rate)
        action = self.policy.after_update(self.ekf, frame, fu, x_prior, P_prior, td_prior,
                                          motion)
        if fu.n_accepted == 0 and action is None:   # nothing changed: leave the timeline as it was
            self.history.undo(latest)
        else:
            self.history.keep(frame.t)
        self.last_frame_update = fu
        if self.on_frame_update is not None:
            self.on_frame_update(fu)
        if fu.n_accepted:
            self.last_marker_update_t = frame.t
        if action is not None and action.kind == "recover":
            self._recover(*action.fixes)
        return fu

    def _recover(self, previous: PoseFix, fix: PoseFix) -> None:
        """Restart from two agreeing pose fixes (:meth:`.policy.FaultPolicy.recovery_start`)."""
        s = self.history.reading_at(fix.t, hold_last=True)
        near = s is not None and abs(s.t - fix.t) <= self.config.recovery.accel_at_fix_max_s
        accel = s.accel if near else None
        x0, P0 = self.policy.recovery_start(self.ekf, previous, fix, accel)
        self.start(fix.t, x0, P0)
        self.counters["recoveries"] += 1
        self.last_recovery_t = fix.t
        self.last_marker_update_t = fix.t
        self._event(fix.t, "recovery",
                    f"filter diverged ({self.recovery.reason}): re-initialised from "
                    f"{fix.n_markers}-marker pose fixes, biases kept with inflated covariance")

    def _maybe_start(self) -> None:
        """Start from the pending fix once the IMU has passed it (:mod:`.startup`)."""
        fix = self.startup.take(self.t)
        if fix is None:
            return
        x0, P0, note = self.startup.initial_state(fix)
        self.start(fix.t, x0, P0)
        self.last_pose_fix = fix
        self.last_marker_update_t = fix.t
        self._event(fix.t, "initialized", describe_start(fix, note))

    def set_pose(self, t: float, r_G_BG: np.ndarray, alpha: np.ndarray, cov_pose: np.ndarray) -> None:
        """(Re)start at a given pose: ``cov_pose`` (6, 6) is the covariance of [r_G, alpha].
        Velocity restarts at 0; bias estimates are kept if the filter was running."""
        x0 = np.zeros(N_STATE)
        P0 = self.config.initial_covariance()
        if self.ekf.initialized:
            x0, P0 = with_biases_of(self.ekf, x0, P0, inflate=False)
        x0[POS], x0[ATT] = r_G_BG, alpha
        P0[np.ix_(_POSE, _POSE)] = np.asarray(cov_pose, float)
        self.start(t, x0, P0)
        self._event(t, "set_pose", "pose set externally")

    def start(self, t: float, x0: np.ndarray, P0: np.ndarray) -> None:
        """Start the filter at stamp ``t`` from ``x0`` (15,), ``P0`` (15, 15); buffered IMU samples
        after ``t`` are replayed."""
        self._generation += 1
        self.ekf.initialize(t, x0, P0, self.history.reading_at(t))
        self.startup.pending = None
        self.policy.restart(t)
        self._pending = [f for f in self._pending if f.t > t]
        self.history.restart(t)

    # ---- reporting ------------------------------------------------------------------------
    def time_since_marker_update(self, now: float | None = None) -> float:
        """Seconds from the last accepted marker update to ``now`` (default: the latest IMU)."""
        now = self.t if now is None else now
        if self.last_marker_update_t is None or now is None:
            return math.inf
        return max(0.0, now - self.last_marker_update_t)


def preview_config(config: EstimatorConfig) -> EstimatorConfig:
    """The preview's filter (:mod:`.preview`): the filter's, its measurement included, with
    the provisional updates in one linearisation (a frame counts there for about 0.1 s before
    the filter's own update replaces it; by the markers' positions (7) instead of the default
    corners the one seed measured gave 4.97 mm against 4.43)."""
    return replace(config, update_max_iterations=1)


def marker_update(ekf: Ekf, frame: MarkerFrame, rate: np.ndarray | None = None) -> FrameUpdate:
    """One image's update: measurement (7) of every marker (or its corners, with
    ``update.measurement: corners``), then, if ``update.marker_yaw`` and fewer than three
    markers were accepted by their position, the in-plane rotation of those
    (:meth:`.ekf.Ekf.update_marker_yaw`): three or more positions observe yaw already (and
    computing it costs about as much as the position update), one or two leave it weak or
    unobserved. A marker measured by its corners has its whole attitude in them already, so it
    never gets the yaw term. ``frame`` already carries the map's uncertainty
    (:func:`with_map_uncertainty`); ``rate``: see :meth:`.ekf.Ekf.update`. The RTS smoother's
    forward pass runs this same function."""
    fu = ekf.update(frame, rate)
    if ekf.config.update_marker_yaw:
        accepted = {r.marker_id for r in fu.results if r.accepted and r.dof == 3}
        if 0 < len(accepted) < 3:
            ekf.update_marker_yaw([o for o in frame.observations if o.marker_id in accepted])
    return fu


def with_map_uncertainty(frame: MarkerFrame, sigma: float) -> MarkerFrame:
    """``frame`` with ``sigma^2 I`` added to every marker's R: an error of the mapped position
    r_G^{i/G} (isotropic, so the same in C) enters measurement (7) like measurement noise. (The
    corners' R gets it through their Jacobian, in the update: :func:`.corners.corner_noise`.)"""
    obs = frame.observations
    if sigma <= 0.0 or not obs:
        return frame
    add = (sigma * sigma) * np.eye(3)
    try:
        R_C = np.array([o.R_C for o in obs], float)
    except (ValueError, TypeError):
        R_C = None
    if R_C is not None and R_C.shape == (len(obs), 3, 3):
        R_C = R_C + add
    else:                                # a malformed R_C is kept: the update rejects it by reason
        R_C = [o.R_C + add if np.shape(o.R_C) == (3, 3) else o.R_C for o in obs]
    return replace(frame, observations=tuple(replace_observation(o, R_C=R)
                                                     for o, R in zip(obs, R_C)))


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only view: estimates share the filter's arrays, which it replaces, never edits."""
    v = a.view()
    v.flags.writeable = False
    return v
