"""The output while frames wait for t_d's gyro window: the waiting frames applied ahead.

With t_d estimated (``camera.estimate_time_offset``) a frame's update waits until the IMU has
passed ``camera.time_offset_rate_window`` beyond it, so that the gyro mean in t_d's Jacobian is
centred on the image (:mod:`.time_offset`; one-sided windows bias t_d by tens of ms). The filter
itself must wait; its output need not. :class:`WaitingFramesPreview` applies the frames that
wait, and whose stamps the IMU has reached, to a second :class:`~.ekf.Ekf` started from the
filter's own state before the first of them (t_d's column from the gyro reading at each frame's
stamp: the provisional update must not depend on when it was made, and its t_d estimate is
thrown away), and predicts it to the latest sample. The estimate published at an IMU
sample is the preview's while frames wait; the filter's own update of each frame, once its window
is complete, replaces the provisional one (the preview is then rebuilt from the filter). Nothing
the preview does reaches the filter: its state, t_d's estimate and the counters stay the
filter's own, so the filter's path (and everything replayed from it) is the same with it.

Without it the output lagged the images by the window: on the realistic figure-eight, with t_d
held at the truth (prior sigma 1e-6), the wait alone took the position RMSE from 4.43 to 5.89 mm
(README, "Camera-IMU time offset").

Cost: each rebuild replays the IMU samples from the first waiting frame (about the window), and
a frame that arrives (or whose stamp the IMU reaches) replays from its stamp; between those, one
predict per sample. Its snapshots (one per IMU step since the last rebuild) go at the next.
The process-noise scale of the adaptation is the filter's (:meth:`.fusion.FusionEstimator.
_update_preview` hands it over).
"""
from __future__ import annotations

import bisect
from typing import Callable, Sequence

from .ekf import Ekf, EkfSnapshot, FrameUpdate
from .history import FilterHistory, interpolate_imu
from .measurements import MarkerFrame

#: ``apply(ekf, frame, rate) -> FrameUpdate``: one frame's update, the filter's own
#: (:func:`.fusion.marker_update`); the preview passes ``rate=None`` (t_d's column from the
#: reading at the stamp, :meth:`.ekf.Ekf.motion`). A frame that accepted nothing is undone, as
#: the filter undoes it (:meth:`.history.FilterHistory.undo`), so that the IMU step it fell in
#: is not split at its stamp.
ApplyFrame = Callable[..., FrameUpdate]


class WaitingFramesPreview:
    """The filter's state with the waiting frames applied ahead (module docstring).

    ``ekf``: the preview's own filter; ``history``: the filter's
    :class:`~.history.FilterHistory` (read only); ``apply``: the frame update the filter runs."""

    def __init__(self, ekf: Ekf, history: FilterHistory, apply: ApplyFrame):
        self.ekf = ekf
        self.history = history
        self.apply = apply
        self._generation = -1
        self._frames: list[MarkerFrame] = []      # applied, in stamp order
        self._snaps: list[EkfSnapshot] = []       # after each IMU step of the preview
        self._snap_t: list[float] = []
        self._snap_applied: list[int] = []        # frames applied before each of them
        self.rebuilds = 0                         # from the filter's own state
        self.replayed_steps = 0

    def clear(self) -> None:
        self._generation = -1
        self._frames.clear()
        self._snaps.clear()
        self._snap_t.clear()
        self._snap_applied.clear()

    def update(self, ready: Sequence[MarkerFrame], generation: int) -> EkfSnapshot | None:
        """The preview at the latest IMU sample with ``ready`` (the waiting frames the IMU has
        reached, stamp order) applied; ``generation`` counts the filter's changes other than IMU
        steps (a change rebuilds from the filter). Frames older than the filter's history are
        left out; None (and cleared) without frames, or where no kept IMU sample is at or
        before one (:meth:`_replay`)."""
        ready = list(ready)
        while ready and self.history.snapshot_at(ready[0].t) is None:
            ready.pop(0)                 # older than the history: the filter will refuse it
        if not ready:
            self.clear()
            return None
        n = 0
        if generation == self._generation and self._snaps:
            while n < min(len(ready), len(self._frames)) and ready[n] is self._frames[n]:
                n += 1
            if n == len(ready) == len(self._frames):
                return self._advance()
            base = self._own_snapshot(ready[n].t, n) if n == len(self._frames) else None
        else:
            base = None
        if base is None:                 # from the filter's own state before the first frame
            n = 0
            base = self.history.snapshot_at(ready[0].t)      # there is one (above)
            self.clear()
            self.rebuilds += 1
        else:                            # keep the preview up to the new frames
            k = bisect.bisect_right(self._snap_t, base.t)
            del self._snaps[k:], self._snap_t[k:], self._snap_applied[k:]
            del self._frames[n:]
        self._generation = generation
        snap = self._replay(base, ready[n:])
        if snap is None:
            self.clear()
        return snap

    # ---- the replay -----------------------------------------------------------------------
    def _own_snapshot(self, t: float, applied: int) -> EkfSnapshot | None:
        """The preview's last snapshot at or before ``t`` holding exactly its first ``applied``
        frames (None: a rebuild from the filter is needed)."""
        k = bisect.bisect_right(self._snap_t, t) - 1
        if k < 0 or self._snap_applied[k] != applied:
            return None
        return self._snaps[k]

    def _push(self) -> None:
        snap = self.ekf.snapshot()
        self._snaps.append(snap)
        self._snap_t.append(snap.t)
        self._snap_applied.append(len(self._frames))

    def _step(self, sample) -> None:
        self.ekf.predict(sample, checked=True)
        self.replayed_steps += 1
        self._push()

    def _replay(self, base: EkfSnapshot, frames: list[MarkerFrame]) -> EkfSnapshot | None:
        """From ``base``, the frames applied at their stamps between the kept IMU samples, up
        to the latest sample; None where no kept sample is at or before a frame (as
        :meth:`.history.FilterHistory.roll_back` refuses)."""
        imu, imu_t, ekf = self.history.samples, self.history.sample_times, self.ekf
        ekf.restore(base)
        i = bisect.bisect_right(imu_t, base.t)
        for f in frames:
            while i < len(imu) and imu_t[i] <= f.t:
                self._step(imu[i])
                i += 1
            before = ekf.snapshot()
            if ekf.t < f.t:                                  # to the stamp, the filter's hold
                if not 0 < i < len(imu):
                    return None
                ekf.predict(interpolate_imu(imu[i - 1], imu[i], f.t), checked=True)
            fu = self.apply(ekf, f, None)    # t_d's column: the reading at the stamp
            if not fu.n_accepted:            # it changed nothing: as the filter, no step split
                ekf.restore(before)
            self._frames.append(f)
        while i < len(imu):
            self._step(imu[i])
            i += 1
        if self._snap_t[-1:] != [ekf.t] or self._snap_applied[-1] != len(self._frames):
            self._push()                 # the last frame was at the latest sample's stamp
        return self._snaps[-1]

    def _advance(self) -> EkfSnapshot:
        """One more IMU sample, no new frame."""
        imu, imu_t = self.history.samples, self.history.sample_times
        self.ekf.restore(self._snaps[-1])
        i = bisect.bisect_right(imu_t, self.ekf.t)
        while i < len(imu):
            self._step(imu[i])
            i += 1
        return self._snaps[-1]
