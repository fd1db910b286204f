"""Issue 11: start on first sight of one marker, a still start, and recovery from divergence,
on the realistic sensor profile with the default parameters."""
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame
from fiducial_ins_ros.core.rotations import euler_to_D
from fiducial_ins_ros.core.state import ATT, BIAS_GYR, POS
from fiducial_ins_ros.sim.scenario import ScenarioConfig, simulate
from fiducial_ins_ros.vision.markers import MarkerMap


def feed(run, est, fault=None, t_fault=None, gyro_step=None):
    """Run ``est`` over ``run``; at the first IMU sample at or after ``t_fault`` apply
    ``fault(x) -> x`` to the state, or from then on add ``gyro_step`` (IMU frame) to the gyro.
    Returns stamps (n,) and position errors (n,) at every output."""
    ts, errs = [], []
    k_of = {float(t): k for k, t in enumerate(run.imu.t)}
    done = False
    for item in run.events():
        if isinstance(item, ImuSample):
            if gyro_step is not None and item.t >= t_fault:
                item = ImuSample(item.t, item.accel, np.asarray(item.gyro) + gyro_step)
            out = est.add_imu(item)
            if out is None:
                continue
            if fault is not None and not done and item.t >= t_fault:
                est.start(item.t, fault(est.ekf.x.copy()), est.ekf.P)
                done = True
                out = est.estimate()
            ts.append(out.t)
            errs.append(np.linalg.norm(out.x[POS] - run.true_state(k_of[item.t])[POS]))
        else:
            est.add_markers(item)
    return np.array(ts), np.array(errs)


@pytest.fixture(scope="module")
def dense_run():
    return simulate(ScenarioConfig(trajectory="figure8", duration=12.0, seed=5,
                                   profile="realistic"))


@pytest.fixture(scope="module")
def nominal_error(dense_run):
    """The largest position error of the fault-free run after 7 s (this run's own level)."""
    est = FusionEstimator(dense_run.estimator)
    t, err = feed(dense_run, est)
    assert est.all_counters()["recoveries"] == 0
    return float(err[t >= 7.0].max())


def assert_recovered(t, err, nominal, t_fault=5.0):
    """Error < 1 cm 2 s after the fault, and no worse than the fault-free run afterwards."""
    at = (t >= t_fault + 2.0) & (t < t_fault + 2.5)
    assert np.median(err[at]) < 0.01, f"error {np.median(err[at]):.4f} m 2 s after the fault"
    assert err[t >= t_fault + 2.0].max() < nominal + 0.005


def yaw_error(x):
    x[ATT.start + 2] += np.radians(20.0)
    return x


def position_error(x):
    x[POS] = x[POS] + np.array([1.0, 0.0, 0.0])
    return x


@pytest.mark.parametrize("fault", [yaw_error, position_error], ids=["yaw_20deg", "position_1m"])
def test_an_injected_state_error_is_recovered_within_two_seconds(dense_run, nominal_error, fault):
    est = FusionEstimator(dense_run.estimator)
    t, err = feed(dense_run, est, fault=fault, t_fault=5.0)
    assert est.all_counters()["recoveries"] == 1
    assert_recovered(t, err, nominal_error)
    rec = [e for e in est.events if e.kind == "recovery"]
    assert rec and "diverged" in rec[0].message and 5.0 < rec[0].t < 6.0


@pytest.mark.parametrize("measurement", ["position", "corners"])
def test_an_unmodelled_gyro_bias_step_is_recovered_within_two_seconds(dense_run, nominal_error,
                                                                      measurement):
    """In both measurement modes: the monitor judges every marker by its position's NIS
    (:func:`.recovery.position_nis`), so the corners' extra degrees of freedom do not dilute the
    bias's signal (with their own 8-dof NIS it was 4.6 cm off 2 s after the step)."""
    est = FusionEstimator(replace(dense_run.estimator, update_measurement=measurement))
    t, err = feed(dense_run, est, t_fault=5.0, gyro_step=np.array([0.1, 0.0, 0.0]))
    assert_recovered(t, err, nominal_error)
    assert est.all_counters()["bias_inflations"] >= 1


def test_a_wrong_map_entry_triggers_no_recovery(dense_run):
    counts = {}
    for f in dense_run.frames:
        for o in f.observations:
            counts[o.marker_id] = counts.get(o.marker_id, 0) + 1
    bad = max(counts, key=counts.get)
    shift = np.array([0.5, 0.0, 0.0])
    frames = tuple(MarkerFrame(f.t, tuple(
        replace(o, r_G_iG=o.r_G_iG + shift) if o.marker_id == bad else o
        for o in f.observations)) for f in dense_run.frames)
    run = replace(dense_run, frames=frames)
    est = FusionEstimator(run.estimator)
    t, err = feed(run, est)
    assert est.all_counters()["recoveries"] == 0
    assert est.all_counters()["marker_gated"] >= 0.9 * (counts[bad] - 2)
    assert err[t >= 2.0].max() < 0.02


def start_on_one_marker(seed: int, duration: float):
    """A hover over the sparse map, where frames show one marker: (first image with a marker,
    stamps of the outputs, position errors over their sigmas (n, 3), |error| [m], estimator)."""
    run = simulate(ScenarioConfig(trajectory="hover", duration=duration, seed=seed,
                                  profile="realistic", marker_map=MarkerMap.grid(5, 5, 2.5)))
    first = next(f.t for f in run.frames if f.observations)
    assert min(len(f.observations) for f in run.frames if f.observations) == 1
    est = FusionEstimator(run.estimator)
    k_of = {float(t): k for k, t in enumerate(run.imu.t)}
    t, z, err = [], [], []
    for item in run.events():
        if isinstance(item, ImuSample):
            out = est.add_imu(item)
            if out is not None:
                t.append(out.t)
                e = out.x[POS] - run.true_state(k_of[item.t])[POS]
                z.append(e / np.sqrt(np.diag(out.P)[POS]))
                err.append(np.linalg.norm(e))
        else:
            est.add_markers(item)
    return first, np.array(t), np.abs(np.array(z)), np.array(err), est


def test_the_filter_starts_within_0_2_s_of_the_first_image_with_one_marker():
    first, t, z, err, est = start_on_one_marker(1, 4.0)
    assert t[0] - first <= 0.2
    init = [e for e in est.events if e.kind == "initialized"][0]
    assert est.last_pose_fix.n_markers == 1 and "one marker's corners" in init.message
    assert err[t >= t[0] + 1.0].max() < 0.1 and err[-1] < 0.05   # its tilt converges
    # (with one marker in view the hovering filter is overconfident, mostly in depth and tilt:
    # bench_profiles reports the sparse-map NEES; README, "Real sensors")


def test_single_marker_fixes_are_honest():
    """The first output of 8 starts on one marker: every axis inside 3 sigma in most of them
    (a single sample each; 3 of 8 outside would be far beyond chance)."""
    inside = []
    for seed in range(8):
        first, t, z, _, _ = start_on_one_marker(10 + seed, 0.6)
        assert t[0] - first <= 0.2
        inside.append(bool(np.all(z[0] <= 3.0)))
    assert sum(inside) >= 6, inside


def test_a_still_imu_gives_the_gyro_bias_and_roll_pitch_at_the_start():
    run = simulate(ScenarioConfig(trajectory="hover", duration=1.0, seed=3, profile="realistic"))
    cfg = run.estimator
    frame = next(f for f in run.frames if f.observations)
    x_true = run.true_state(0)
    # a still platform at the hover pose: gyro = bias + noise, accel = D g e3 + bias + noise
    rng = np.random.default_rng(0)
    bias_g = np.array([0.08, -0.05, 0.03])
    bias_a = np.array([0.05, -0.1, 0.1])
    f_B = euler_to_D(x_true[ATT]) @ np.array([0.0, 0.0, cfg.gravity]) + bias_a
    est = FusionEstimator(cfg)
    n = 400
    for k in range(n + 1):
        t = frame.t - 2.0 + k * 2.0 / n
        g = bias_g + rng.normal(0.0, 0.02, 3)
        a = f_B + rng.normal(0.0, 0.1, 3)
        est.add_imu(ImuSample(t, cfg.D_BI.T @ a, cfg.D_BI.T @ g))   # IMU frame readings
    assert est.last_still is not None
    first = frame.observations[:1]                                   # one marker
    est.add_markers(MarkerFrame(frame.t, first))
    est.add_imu(ImuSample(frame.t + 0.005, cfg.D_BI.T @ f_B, cfg.D_BI.T @ bias_g))
    assert est.initialized
    x, P = est.ekf.x, est.ekf.P
    sig_bg = np.sqrt(np.diag(P)[BIAS_GYR])
    assert np.all(np.abs(x[BIAS_GYR] - bias_g) < 4 * sig_bg)
    assert sig_bg.max() < 0.01                       # from 0.06 a priori
    sig_tilt = np.sqrt(np.diag(P)[ATT][:2])
    assert np.all(np.abs(x[ATT][:2] - x_true[ATT][:2]) < 4 * sig_tilt)
    assert "still IMU" in [e for e in est.events if e.kind == "initialized"][0].message


def test_a_moving_imu_is_not_taken_for_still():
    from fiducial_ins_ros.core.initialization import still_window
    t = np.linspace(0, 1, 200)
    gyro = np.column_stack((0.5 * np.sin(3 * t), np.zeros(200), np.zeros(200)))
    accel = np.tile([0.0, 0.0, 9.80665], (200, 1))
    assert still_window(t, gyro, accel, 9.80665, 0.1, 0.3) is None
    assert still_window(t, gyro * 0, accel, 9.80665, 0.1, 0.3) is not None
    assert still_window(t, gyro * 0, accel * 1.2, 9.80665, 0.1, 0.3) is None   # accelerating
