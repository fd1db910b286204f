"""The output while frames wait for t_d's gyro window (core/preview.py): the filter's own path is
untouched by it, each output is the filter's state with the waiting frames applied (checked
against the filter's own roll-back machinery on a copy), frames that arrive late and out of
order, and what it buys."""
import copy
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate


@pytest.fixture(scope="module")
def late_run():
    """6 s of the realistic aggressive trajectory, the camera 20 ms late, t_d estimated."""
    run = simulate(ScenarioConfig(trajectory="aggressive", duration=6.0, seed=2,
                                  profile="realistic", camera_delay=0.02))
    cfg = replace(run.estimator, camera_estimate_time_offset=True)
    return replace(run, estimator=cfg)


def delivered_late(run, seed=5, on_imu_stamps=False):
    """The run's events with every frame delivered 5-60 ms after its stamp (so out of order
    where the delays cross), as detection delivers them. ``on_imu_stamps``: every frame
    stamped at an IMU sample's stamp instead, and some delivered up to 10 ms before the IMU
    reaches them (a frame then waits exactly at the latest sample's stamp)."""
    rng = np.random.default_rng(seed)
    imu = [e for e in run.events() if isinstance(e, ImuSample)]
    frames = list(run.frames)
    delay = (0.005, 0.06)
    if on_imu_stamps:
        t_imu = np.array([s.t for s in imu])
        frames = [replace(f, t=float(t_imu[np.argmin(np.abs(t_imu - f.t))])) for f in frames]
        delay = (-0.01, 0.03)
    frames = sorted(((f.t + rng.uniform(*delay), k, f) for k, f in enumerate(frames)),
                    key=lambda d: d[:2])
    out, j = [], 0
    for s in imu:
        while j < len(frames) and frames[j][0] <= s.t:
            out.append(frames[j][2])
            j += 1
        out.append(s)
    return out


def feed(est, events, each=None):
    outs = []
    for e in events:
        if isinstance(e, ImuSample):
            outs.append(est.add_imu(e))
            if each is not None:
                each(est, outs[-1])
        else:
            est.add_markers(e)
    return outs


def test_the_filter_is_the_same_with_and_without_the_preview(late_run):
    events = delivered_late(late_run)
    a = FusionEstimator(late_run.estimator)
    b = FusionEstimator(late_run.estimator)
    b.preview = None
    path_a, path_b = [], []
    feed(a, events, lambda est, out: path_a.append((est.ekf.t, est.ekf.x)))
    outs_b = feed(b, events, lambda est, out: path_b.append((est.ekf.t, est.ekf.x)))
    assert len(path_a) == len(path_b)
    for (ta, xa), (tb, xb) in zip(path_a, path_b):
        assert ta == tb and (xa is None and xb is None or np.array_equal(xa, xb))
    assert a.all_counters() == b.all_counters()
    assert a.ekf.time_offset.mean == b.ekf.time_offset.mean
    # without it the output is the filter's own state
    assert all(o is None or o.t == t and np.array_equal(o.x, x)
               for o, (t, x) in zip(outs_b, path_b))
    assert a.preview.rebuilds > 100 and b.preview is None


def reference(est: FusionEstimator):
    """The output with the waiting frames applied, by the filter's own machinery on a copy:
    each waiting frame the IMU has reached rolled back to, updated (one linearisation, t_d's
    column from the gyro reading at its stamp) and replayed, as the filter would do at once."""
    c = copy.deepcopy(est)
    c.preview = None
    c.ekf._max_iterations = 1
    c.history.mean_body_rate = lambda t, half_window, D_BI: None   # Ekf.motion: the reading
    c.policy.recovery = c.policy.adapter = None      # the output only: nothing watches it
    t = c.t
    ready = [f for f in c._pending if f.t <= t]
    for f in ready:
        c._apply_frame(f)
    return c.ekf.x, c.ekf.P, len(ready)


@pytest.mark.parametrize("adapt, on_imu_stamps", [(False, False), (True, True)])
def test_each_output_is_the_filter_with_the_waiting_frames_applied(late_run, adapt,
                                                                   on_imu_stamps):
    """Also with the process-noise adaptation moving Q (the preview predicts with the filter's
    scale) and with frames waiting exactly at the latest IMU sample's stamp."""
    cfg = replace(late_run.estimator, adapt_process_noise=adapt)
    est = FusionEstimator(cfg, recovery=False)                # nothing acts but the filter
    checked = []
    step = [0]

    def check(e, out):
        step[0] += 1
        if out is None or step[0] % 23:
            return
        x, P, n = reference(e)
        assert np.allclose(out.x, x, rtol=0, atol=1e-9), step[0]
        assert np.allclose(out.P, P, rtol=0, atol=1e-12), step[0]
        checked.append(n)
    feed(est, delivered_late(late_run, on_imu_stamps=on_imu_stamps), check)
    assert len(checked) > 40
    assert sum(n > 0 for n in checked) > 0.8 * len(checked)   # frames were waiting
    assert max(checked) >= 3
    if adapt:
        assert est.adapter.updates > 0 and est.ekf.process_noise_scale != 1.0
        assert est.preview.ekf.process_noise_scale == est.ekf.process_noise_scale


def test_the_preview_takes_the_wait_out_of_the_output(late_run):
    """t_d known (prior at the truth, sigma 1e-6): only the wait differs. Measured on this run:
    position RMSE from 1 s 3.6 mm with the preview, 6.0 mm without."""
    cfg = replace(late_run.estimator, camera_time_offset=-0.02, camera_time_offset_sigma=1e-6)
    run = replace(late_run, estimator=cfg)
    errors = []
    for on in (True, False):
        est = FusionEstimator(cfg)
        if not on:
            est.preview = None
        rec = run_filter(run, est)
        keep = rec.t >= rec.t[0] + 1.0
        errors.append(float(np.sqrt(np.mean(np.sum(rec.error[keep, 0:3] ** 2, axis=1)))))
    assert errors[0] < 0.8 * errors[1], errors


def test_no_preview_where_frames_do_not_wait(late_run):
    est = FusionEstimator(replace(late_run.estimator, camera_estimate_time_offset=False))
    assert est.preview is None


def test_after_a_restart_and_a_recovery_the_output_is_the_filter_with_the_waiting_frames(
        late_run):
    """A 1 m position error put into the filter at 3 s (a restart), which the divergence
    monitor then recovers from (another restart) while frames wait: before, between and after,
    each output checked is the filter's state with the waiting frames applied, and none is left
    over from before a restart."""
    est = FusionEstimator(late_run.estimator)
    events = delivered_late(late_run)
    faulted, checked, step = False, [], 0
    for e in events:
        if not isinstance(e, ImuSample):
            est.add_markers(e)
            continue
        out = est.add_imu(e)
        if out is None:
            continue
        if not faulted and e.t >= 3.0:
            x = est.ekf.x.copy()
            x[0] += 1.0
            est.start(e.t, x, est.ekf.P)
            faulted = True
            out = est.estimate()
            assert out.t == e.t and out.x[0] == x[0]     # the restarted filter, no old preview
        step += 1
        if step % 7 == 0:
            x_ref, _, n = reference(est)
            assert np.allclose(out.x, x_ref, rtol=0, atol=1e-9), e.t
            checked.append((e.t, n))
    recoveries = [ev.t for ev in est.events if ev.kind == "recovery"]
    assert est.all_counters()["recoveries"] >= 1 and recoveries[0] > 3.0
    after = [n for t, n in checked if t > recoveries[0] + 0.2]
    assert len(after) > 20 and sum(n > 0 for n in after) > 0.5 * len(after)
