"""The fusion front end: delayed frames, pending frames, initialisation, time jumps."""
import numpy as np
import pytest

from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.sim.scenario import ScenarioConfig, simulate


@pytest.fixture(scope="module")
def run():
    return simulate(ScenarioConfig(trajectory="figure8", duration=6.0, seed=4))


def feed_in_order(run):
    est = FusionEstimator()
    out = []
    for item in run.events():
        if isinstance(item, ImuSample):
            e = est.add_imu(item)
            if e is not None:
                out.append(e)
        else:
            est.add_markers(item)
    return est, out


def feed_delayed(run, delay_s):
    """Each frame arrives ``delay_s`` after its stamp (as from a detector thread)."""
    est = FusionEstimator()
    frames = list(run.frames)
    for s in run.imu.samples():
        while frames and frames[0].t + delay_s <= s.t:
            est.add_markers(frames.pop(0))
        est.add_imu(s)
    for f in frames:                   # the last ones arrive after the last IMU sample
        est.add_markers(f)
    return est


def test_delayed_frames_reach_the_same_final_state_as_in_order(run):
    a, _ = feed_in_order(run)
    b = feed_delayed(run, 0.1)
    assert b.replayed_steps > 1000
    np.testing.assert_allclose(a.ekf.x, b.ekf.x, atol=1e-9)
    np.testing.assert_allclose(a.ekf.P, b.ekf.P, atol=1e-12)


def test_initialises_itself_and_tracks_truth(run):
    est, out = feed_in_order(run)
    assert est.initialized and est.events[0].kind == "initialized"
    k = len(run.imu) - 1
    assert np.linalg.norm(out[-1].x[0:3] - run.true_state(k)[0:3]) < 0.01
    assert not out[-1].x.flags.writeable


def test_backward_time_jump_resets_and_reinitialises(run):
    est, _ = feed_in_order(run)
    resets = est.counters["resets"]
    for item in run.events():          # the bag restarts
        if isinstance(item, ImuSample):
            est.add_imu(item)
        else:
            est.add_markers(item)
    assert est.counters["resets"] == resets + 1
    assert any(e.kind == "reset" and "jumped back" in e.message for e in est.events)
    assert est.initialized


def test_small_backward_steps_and_duplicates_are_rejected_not_reset(run):
    est, _ = feed_in_order(run)
    last = run.imu.sample(len(run.imu) - 1)
    assert est.add_imu(last) is None
    assert est.add_imu(ImuSample(last.t - 0.2, last.accel, last.gyro)) is None
    c = est.all_counters()
    assert c["imu_duplicate_stamp"] == 1 and c["imu_out_of_order"] == 1 and c["resets"] == 0


def test_frames_older_than_the_history_are_counted(run):
    est, _ = feed_in_order(run)
    old = run.frames[0]
    assert est.add_markers(old) is None
    assert est.counters["frame_older_than_history"] == 1


def test_long_imu_silence_resets(run):
    est, _ = feed_in_order(run)
    last = run.imu.sample(len(run.imu) - 1)
    est.add_imu(ImuSample(last.t + 5.0, last.accel, last.gyro))
    assert any("no IMU data" in e.message for e in est.events) and not est.initialized
