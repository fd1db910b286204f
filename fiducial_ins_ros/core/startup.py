"""The filter's start: from the first frames that give a pose fix and the IMU before them.

The filter starts at the first frame that gives a pose fix: from ``init.min_markers`` or more
markers solved together (:func:`.initialization.pose_from_markers`), else (``init.single_marker``)
from the best single marker's four corners (:func:`.initialization.best_single_marker_fix`, the
planar ambiguity resolved by the accelerometer's up direction), velocity zero with
``initial.velocity_sigma``. The start waits until the IMU has passed the fix's stamp, so it does
not depend on whether the frame or the IMU arrived first.

Before the start, every quarter of ``init.still_window``, the IMU is checked for standing still
over the last window (:func:`.initialization.still_window`). A still window that ended at most
``init.still_max_age`` before the start gives the gyro bias, and, when it ended at most
``init.still_at_start`` before it, roll and pitch from its mean specific force
(:func:`.initialization.apply_still_window`). Otherwise the mean specific force over the last
``init.up_window`` is gravity plus an acceleration the filter does not know yet, up to
``init.start_accel_allowance`` per axis (:func:`.initialization.gravity_update`).
"""
from __future__ import annotations

import math

import numpy as np

from .config import EstimatorConfig
from .history import FilterHistory
from .initialization import (PoseFix, StillWindow, apply_still_window, best_single_marker_fix,
                             gravity_update, initial_state, pose_from_markers, still_window)
from .measurements import MarkerFrame
from .state import FIX_ATT


class Startup:
    """Waits for a pose fix and watches the IMU before it; see the module docstring."""

    def __init__(self, config: EstimatorConfig, history: FilterHistory):
        self.config = config
        self.history = history
        self.pending: PoseFix | None = None      # the fix to start from once the IMU passes it
        self.last_still: StillWindow | None = None
        self._still_checked_t = -math.inf

    def reset(self) -> None:
        self.pending = None
        self.last_still = None
        self._still_checked_t = -math.inf

    def up_B(self, t: float) -> np.ndarray | None:
        """Mean specific force in B over ``init.up_window`` up to ``t``: 'up' when not
        accelerating (None without samples there)."""
        _, _, accel = self.history.body_imu(t - self.config.up_window_s, t + 1e-9,
                                            self.config.D_BI)
        return accel.mean(axis=0) if len(accel) else None

    def watch_still(self, t: float) -> None:
        """Before the start, every quarter window: is the IMU still over the last window?"""
        c = self.config
        if t - self._still_checked_t < c.still_check_fraction * c.still_window_s:
            return
        self._still_checked_t = t
        ts, gyro, accel = self.history.body_imu(t - c.still_window_s, t, c.D_BI)
        if len(ts) and ts[-1] - ts[0] >= c.still_coverage_fraction * c.still_window_s:
            w = still_window(ts, gyro, accel, c.gravity, c.still_gyro_std, c.still_accel_std)
            if w is not None:
                self.last_still = w

    def offer(self, frame: MarkerFrame) -> bool:
        """A pose fix from ``frame`` becomes the pending start; False when it gives none."""
        c = self.config
        fix = None
        if len(frame.observations) >= c.init_min_markers:
            fix = pose_from_markers(frame, c, c.init_min_markers)
        if fix is None and c.init_single_marker:
            fix = best_single_marker_fix(frame, c, self.up_B(frame.t))
        if fix is None:
            return False
        self.pending = fix
        return True

    def take(self, t_imu: float | None) -> PoseFix | None:
        """The pending fix once the IMU (latest stamp ``t_imu``) has passed it, else None."""
        fix = self.pending
        if fix is None or t_imu is None or t_imu < fix.t:
            return None
        self.pending = None
        return fix

    def initial_state(self, fix: PoseFix) -> tuple[np.ndarray, np.ndarray, str]:
        """``x0`` (15,), ``P0`` (15, 15) at ``fix`` with the IMU before it, and a note saying
        what the IMU gave."""
        c = self.config
        x0, P0 = initial_state(fix, c)
        still = self.last_still
        note = ""
        at_start = still is not None and fix.t - still.t_end <= c.still_at_start_s
        if still is not None and fix.t - still.t_end <= c.still_max_age_s:
            x0, P0 = apply_still_window(x0, P0, still, c.gravity, with_tilt=at_start)
            note = (f"; still IMU over {still.n} samples: gyro bias"
                    f"{' and roll/pitch' if at_start else ''} from it")
        if not at_start:
            up = self.up_B(fix.t)
            if up is not None:          # moving: gravity with an allowance for acceleration
                x0, P0 = gravity_update(x0, P0, up, np.eye(3) * c.start_accel_allowance ** 2,
                                        c.gravity)
        return x0, P0, note


def describe_start(fix: PoseFix, note: str) -> str:
    """The ``initialized`` event's message: what the fix came from and its sigmas."""
    what = f"{fix.n_markers} markers" if fix.n_markers > 1 else "one marker's corners"
    sigma_r = math.sqrt(max(fix.cov[0, 0], fix.cov[1, 1], fix.cov[2, 2]))
    sigma_alpha = math.sqrt(max(np.diag(fix.cov)[FIX_ATT]))
    return (f"initialised from {what} (position sigma {1000 * sigma_r:.1f} mm, "
            f"attitude sigma {math.degrees(sigma_alpha):.2f} deg)" + note)
