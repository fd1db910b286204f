"""The filter's recent past, for frames that arrive late: roll back to a stamp, update, replay.

Images are detected while IMU samples keep arriving, so a marker frame usually arrives after IMU
samples newer than its stamp. :class:`FilterHistory` keeps the raw IMU samples and the filter
state after each step over the last ``history.seconds``. A frame stamped ``t_f`` is applied at
``t_f`` exactly: :meth:`~FilterHistory.roll_back` restores the last state at or before ``t_f``
and predicts to ``t_f`` with the reading interpolated there (the filter's first-order hold);
after the update :meth:`~FilterHistory.keep` replays the newer IMU samples, or
:meth:`~FilterHistory.undo` puts the timeline back when the update changed nothing.
Times [s], the sensors' own stamps.
"""
from __future__ import annotations

import bisect

import numpy as np

from .ekf import Ekf, EkfSnapshot
from .measurements import ImuSample


def interpolate_imu(a: ImuSample, b: ImuSample, t: float) -> ImuSample:
    """The reading at ``a.t <= t <= b.t`` under the filter's first-order hold."""
    w = (t - a.t) / (b.t - a.t)
    return ImuSample(t, a.accel + w * (np.asarray(b.accel) - a.accel),
                     a.gyro + w * (np.asarray(b.gyro) - a.gyro))


class FilterHistory:
    """Raw IMU samples (stamp order) and :class:`~.ekf.EkfSnapshot` after each filter step of
    ``ekf``, over the last ``seconds``; trimmed in batches of ``extra_samples``."""

    def __init__(self, ekf: Ekf, seconds: float, extra_samples: int):
        self.ekf = ekf
        self.seconds = float(seconds)
        self.extra_samples = int(extra_samples)
        self._imu: list[ImuSample] = []
        self._imu_t: list[float] = []
        self._snaps: list[EkfSnapshot] = []
        self._snap_t: list[float] = []
        self._rolled_back_to = -1         # index of the snapshot roll_back restored
        self.replayed_steps = 0           # IMU steps re-run after delayed frames

    @property
    def latest_t(self) -> float | None:
        """Stamp of the latest IMU sample (None when empty)."""
        return self._imu_t[-1] if self._imu_t else None

    @property
    def samples(self) -> list[ImuSample]:
        """The kept IMU samples, stamp order (read only; :attr:`sample_times` their stamps)."""
        return self._imu

    @property
    def sample_times(self) -> list[float]:
        return self._imu_t

    def snapshot_at(self, t: float) -> EkfSnapshot | None:
        """The last kept filter state at or before ``t`` (None: the history starts later)."""
        k = bisect.bisect_right(self._snap_t, t) - 1
        return self._snaps[k] if k >= 0 else None

    def clear(self) -> None:
        self._imu.clear()
        self._imu_t.clear()
        self._snaps.clear()
        self._snap_t.clear()

    # ---- IMU samples ----------------------------------------------------------------------
    def add_sample(self, sample: ImuSample) -> None:
        """Keep ``sample`` (newer than every kept one, its reading passed
        :meth:`.ekf.Ekf.check_imu`) and forget what fell out of the window."""
        self._imu.append(sample)
        self._imu_t.append(sample.t)
        self._trim(sample.t)

    def step(self, sample: ImuSample) -> bool:
        """Predict the filter with the sample just added and keep the state after it; False
        (and the sample forgotten) when the filter refused it."""
        if not self.ekf.predict(sample, checked=True).accepted:
            self._imu.pop()
            self._imu_t.pop()
            return False
        self._push_snapshot()
        return True

    def _trim(self, t_now: float) -> None:
        horizon = t_now - self.seconds
        # keep one sample at or before the horizon so that frames at the horizon interpolate;
        # trimmed once more than extra_samples + 1 are at or before it (looked up only then:
        # this runs at every sample)
        e = self.extra_samples + 1
        imu_t, snap_t = self._imu_t, self._snap_t
        if len(imu_t) > e and imu_t[e] <= horizon:
            k = bisect.bisect_right(imu_t, horizon) - 1
            del self._imu[:k], imu_t[:k]
        if len(snap_t) > e and snap_t[e] <= horizon:
            j = bisect.bisect_right(snap_t, horizon) - 1
            del self._snaps[:j], snap_t[:j]

    def reading_at(self, t: float, hold_last: bool = False) -> ImuSample | None:
        """The reading at ``t``: interpolated between the kept samples around it, the sample
        itself at its stamp; with ``hold_last`` the latest sample when ``t`` is after it. None
        when no kept sample is at or before ``t``."""
        i = bisect.bisect_right(self._imu_t, t)
        if 0 < i < len(self._imu):
            return interpolate_imu(self._imu[i - 1], self._imu[i], t)
        if i > 0 and (hold_last or self._imu_t[i - 1] == t):
            return self._imu[i - 1]
        return None

    def body_imu(self, t0: float, t1: float, D_BI: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Kept samples with t0 < t <= t1: stamps (n,), gyro and accel in B (n, 3)."""
        i0 = bisect.bisect_right(self._imu_t, t0)
        i1 = bisect.bisect_right(self._imu_t, t1)
        samples = self._imu[i0:i1]
        t = np.array(self._imu_t[i0:i1])
        if not samples:
            return t, np.zeros((0, 3)), np.zeros((0, 3))
        gyro = np.array([s.gyro for s in samples], float) @ D_BI.T
        accel = np.array([s.accel for s in samples], float) @ D_BI.T
        return t, gyro, accel

    def mean_body_rate(self, t: float, half_window: float, D_BI: np.ndarray) -> np.ndarray | None:
        """The gyro's mean over the kept samples within ``half_window`` of ``t``, in body
        coordinates (3,); the reading at ``t`` when none is inside; None without one
        (:mod:`.time_offset`: the rate in t_d's Jacobian)."""
        _, gyro, _ = self.body_imu(t - half_window, t + half_window, D_BI)
        if gyro.shape[0]:
            return gyro.mean(axis=0)
        s = self.reading_at(t, hold_last=True)
        return None if s is None else D_BI @ np.asarray(s.gyro, float)

    # ---- filter states: start, roll back, replay ------------------------------------------
    def _push_snapshot(self) -> None:
        snap = self.ekf.snapshot()
        self._snaps.append(snap)
        self._snap_t.append(snap.t)

    def restart(self, t: float) -> None:
        """The filter was (re)started at ``t``: its state is the only one kept, and the kept
        samples after ``t`` are replayed."""
        self._snaps.clear()
        self._snap_t.clear()
        self._push_snapshot()
        self._replay_after(t)

    def roll_back(self, t: float) -> EkfSnapshot | None:
        """Put the filter at stamp ``t`` (the last state at or before it, predicted to ``t``);
        the latest state, for :meth:`undo`. None (filter untouched) when ``t`` is older than
        the history, or no kept IMU sample is at or before it to predict with."""
        k = bisect.bisect_right(self._snap_t, t) - 1
        if k < 0:
            return None
        reading = self.reading_at(t) if t > self._snap_t[k] else None
        if t > self._snap_t[k] and reading is None:
            return None                 # no kept IMU sample at or before t: nothing to predict with
        latest = self._snaps[-1]
        self.ekf.restore(self._snaps[k])
        if reading is not None:
            self.ekf.predict(reading, checked=True)
        self._rolled_back_to = k
        return latest

    def keep(self, t: float) -> None:
        """After :meth:`roll_back` to ``t`` and a change there: the states after it are
        replaced by the replay of the newer samples."""
        k = self._rolled_back_to
        del self._snaps[k + 1:], self._snap_t[k + 1:]
        self._push_snapshot()
        self._replay_after(t)

    def undo(self, latest: EkfSnapshot) -> None:
        """After :meth:`roll_back` and nothing changed: back to the ``latest`` state."""
        self.ekf.restore(latest)

    def _replay_after(self, t: float) -> None:
        for j in range(bisect.bisect_right(self._imu_t, t), len(self._imu)):
            self.ekf.predict(self._imu[j], checked=True)
            self._push_snapshot()
            self.replayed_steps += 1
