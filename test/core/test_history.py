"""The filter's recent past (core/history.py): trimming, the reading at a stamp, and roll back,
keep and undo against a filter that never went back."""
from dataclasses import replace

import numpy as np

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.history import FilterHistory, interpolate_imu
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.core.state import N_STATE

CFG = EstimatorConfig.default()
G = CFG.gravity


def sample(t: float) -> ImuSample:
    return ImuSample(t, np.array([0.1 * np.sin(t), 0.05, G + 0.2 * np.cos(3 * t)]),
                     np.array([0.01, -0.02 * t, 0.03]))


def started(seconds=1.0, extra=64) -> FilterHistory:
    ekf = Ekf(CFG)
    h = FilterHistory(ekf, seconds, extra)
    ekf.initialize(0.0, np.zeros(N_STATE), CFG.initial_covariance())
    h.add_sample(sample(0.0))
    h.restart(0.0)
    return h


def run(h: FilterHistory, n: int, dt: float = 0.005, t0: float = 0.0) -> None:
    for k in range(1, n + 1):
        h.add_sample(sample(t0 + k * dt))
        assert h.step(sample(t0 + k * dt))


def test_the_history_keeps_its_window_and_trims_in_batches():
    h = started(seconds=0.1, extra=8)
    run(h, 100)                                     # 0.5 s at 200 Hz
    t = np.array(h._imu_t)
    # one sample at or before the horizon is kept, at most ``extra`` more before it
    horizon = h.latest_t - 0.1
    assert (t <= horizon).sum() <= 8 + 1 and t[0] <= horizon
    assert len(h._snaps) == len(h._snap_t) and h._snap_t[-1] == h.latest_t


def test_reading_at_interpolates_and_holds():
    h = started()
    run(h, 4)
    a, b = sample(0.005), sample(0.010)
    r = h.reading_at(0.0075)
    np.testing.assert_allclose(r.accel, interpolate_imu(a, b, 0.0075).accel)
    inner = h.reading_at(0.010)                                 # a sample's own stamp
    assert inner.t == 0.010 and np.array_equal(inner.accel, b.accel)
    assert h.reading_at(h.latest_t) is h._imu[-1]              # the latest: the sample itself
    assert h.reading_at(0.5) is None and h.reading_at(0.5, hold_last=True) is h._imu[-1]
    assert h.reading_at(-1.0) is None


def test_roll_back_then_keep_replays_and_undo_restores():
    h = started()
    run(h, 40)
    latest_x, latest_P = h.ekf.x.copy(), h.ekf.P.copy()
    steps = h.replayed_steps
    snap = h.roll_back(0.1025)                      # between two samples
    assert snap is not None and h.ekf.t == 0.1025
    h.undo(snap)
    assert np.array_equal(h.ekf.x, latest_x) and np.array_equal(h.ekf.P, latest_P)
    # a change at 0.1025, kept: the newer samples are replayed from there
    h.roll_back(0.1025)
    P = h.ekf.P.copy()
    P[0, 0] *= 0.5
    h.ekf.P = P
    h.keep(0.1025)
    assert h.replayed_steps - steps == 20           # the samples at 0.105 ... 0.200
    assert h.ekf.t == 0.2 and h.ekf.P[0, 0] < latest_P[0, 0]
    assert h.roll_back(-1.0) is None                # older than the history: untouched
    assert h.ekf.t == 0.2


def test_the_trim_batch_is_the_configured_key():
    c = EstimatorConfig.from_params({"history.extra_samples": 5, "history.seconds": 0.2})
    assert (c.history_s, c.history_extra_samples) == (0.2, 5)
    assert replace(CFG).history_extra_samples == 64


def test_roll_back_without_a_sample_before_the_stamp_leaves_the_filter():
    """Started by a frame before the first IMU sample, a later frame between the two: there
    is no reading to predict with, so the roll back is refused (it raised AttributeError)."""
    ekf = Ekf(CFG)
    h = FilterHistory(ekf, 1.0, 64)
    ekf.initialize(0.0, np.zeros(N_STATE), CFG.initial_covariance())
    h.restart(0.0)                                  # the start's state only, no sample yet
    h.add_sample(sample(0.05))
    assert h.step(sample(0.05))
    x, t = ekf.x.copy(), ekf.t
    assert h.roll_back(0.02) is None
    assert ekf.t == t and np.array_equal(ekf.x, x)
