"""Issue 12 part 2, statistically: the IMU noise densities started 10x too small and 10x too
large, process-noise adaptation brings the run-averaged pose NEES back inside [0.5, 2] x its dof
within 20 s on the realistic profile (figure-eight, dense map) and keeps the accuracy within 1.5x
of the well-tuned filter's; without it the same runs are far outside. Over the sparse map (one
marker in view: the lag terms alone) the same for densities 0.1x."""
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.config import ESTIMATOR_PARAMS, EstimatorConfig
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.eval.study import StudyCase, pose_nees
from fiducial_ins_ros.sim.scenario import run_filter, simulate

SEEDS = range(4)
DURATION = 30.0
GRID = np.arange(0.0, DURATION, 0.25)
NOISE = ("imu.gyro_noise_density", "imu.accel_noise_density", "imu.gyro_bias_random_walk",
         "imu.accel_bias_random_walk")
DEFAULTS = {s.name: s.default for s in ESTIMATOR_PARAMS}


@pytest.fixture(scope="module")
def runs():
    """The 4 simulated runs, once: what is simulated does not depend on the filter's noise
    parameters (only on the seed, the profile and the mountings), so every filter below is fed
    the same data (simulating was about half of each run's time)."""
    return [simulate(StudyCase("figure8", 30.0, "dense").scenario(seed, DURATION, "realistic"))
            for seed in SEEDS]


def monte_carlo(runs, factor: float, adapt: bool):
    """Run-averaged pose NEES on GRID, mean position RMSE [m] and the final density scales."""
    curves, rmse, scales = [], [], []
    for run in runs:
        params = {k: DEFAULTS[k] * factor for k in NOISE}
        params["adapt.process_noise"] = adapt
        # this run's IMU mounting (the profile drew it) under the filter's parameters
        config = replace(EstimatorConfig.from_params(params), D_BI=run.estimator.D_BI)
        assert np.array_equal(config.D_CB, run.estimator.D_CB)
        rec = run_filter(run, FusionEstimator(config))
        t = rec.t - run.imu.t[0]
        curves.append(np.interp(GRID, t, pose_nees(rec)))
        keep = t >= t[0] + 1.0
        rmse.append(np.sqrt(np.mean(np.sum(rec.error[keep, 0:3] ** 2, axis=1))))
        scales.append(rec.estimator.adapter.density_scale if adapt else 1.0)
    return np.mean(curves, axis=0), float(np.mean(rmse)), scales


@pytest.fixture(scope="module")
def tuned(runs):
    return monte_carlo(runs, 1.0, False)


@pytest.mark.parametrize("factor", [0.1, 10.0])
def test_adaptation_brings_the_nees_back_within_20_s(runs, tuned, factor):
    nees, rmse, scales = monte_carlo(runs, factor, True)
    late = nees[GRID >= 20.0]
    # the run-averaged NEES (6 dof) over 20-25 s and over 25-30 s inside [3, 12] (4 runs: a
    # second's average still swings by +-30 %, the well-tuned filter's as well)
    blocks = late.reshape(2, -1).mean(axis=1)
    assert np.all((blocks >= 3.0) & (blocks <= 12.0)), blocks
    assert rmse <= 1.5 * tuned[1], (rmse, tuned[1])
    # the factor went the right way, most of the 10x back
    assert all((s > 3.0) if factor < 1 else (s < 0.3) for s in scales), scales
    # and without adaptation the same runs are inconsistent (a gross failure: two runs show it,
    # 101.9 and 0.8 over 20-30 s for the two factors)
    off, _, _ = monte_carlo(runs[:2], factor, False)
    off_late = off[GRID >= 20.0].mean()
    assert off_late > 24.0 if factor < 1 else off_late < 1.5, off_late


@pytest.fixture(scope="module")
def sparse_runs():
    """Two 25 s hovers over the sparse map: one marker in view at a time, no cross term."""
    return [simulate(StudyCase("hover", 30.0, "sparse").scenario(seed, 25.0, "realistic"))
            for seed in range(2)]


def test_one_marker_in_view_the_lag_terms_bring_too_small_densities_back(sparse_runs):
    """Densities 0.1x over the sparse map, where the cross term never exists: the lag terms of
    the one marker's successive innovations (core/adaptation.py) move the factor up and the
    run-averaged pose NEES over 18-25 s back inside [0.5, 2] x dof; without adaptation the first
    of the runs stays far outside."""
    grid = np.arange(0.0, 25.0, 0.25)
    late = grid >= 18.0

    def nees(adapt, runs):
        curves, scales, pairs = [], [], []
        for run in runs:
            params = {k: DEFAULTS[k] * 0.1 for k in NOISE}
            params["adapt.process_noise"] = adapt
            config = replace(EstimatorConfig.from_params(params), D_BI=run.estimator.D_BI)
            rec = run_filter(run, FusionEstimator(config))
            curves.append(np.interp(grid, rec.t - run.imu.t[0], pose_nees(rec)))
            if adapt:
                scales.append(rec.estimator.adapter.density_scale)
                pairs.append(rec.estimator.adapter.lag_pairs)
        return float(np.mean(curves, axis=0)[late].mean()), scales, pairs

    on, scales, pairs = nees(True, sparse_runs)
    assert all(p > 400 for p in pairs), pairs          # the lag terms were there
    assert all(s > 3.0 for s in scales), scales
    assert 3.0 <= on <= 12.0, on
    # (6.2 with factors 10.8 and 6.9; one run unadapted: 82)
    off, _, _ = nees(False, sparse_runs[:1])
    assert off > 3.0 * on, (off, on)


def test_lag_terms_with_the_time_offset_estimated(sparse_runs):
    """t_d estimated and the adaptation on over the sparse map: the lag terms read the
    posterior with t_d appended, as the prior (a 15-state posterior against the 16-state
    prior raised ValueError at the first one-marker frame, found in review)."""
    run = sparse_runs[0]
    params = {"adapt.process_noise": True, "camera.estimate_time_offset": True}
    config = replace(EstimatorConfig.from_params(params), D_BI=run.estimator.D_BI)
    rec = run_filter(run, FusionEstimator(config))
    adapter = rec.estimator.adapter
    assert adapter.lag_pairs > 100, adapter.lag_pairs
    assert np.isfinite(rec.x).all() and np.isfinite(adapter.density_scale)
    assert rec.estimator.ekf.time_offset is not None
    # the honest filter's factor stays near 1 (no cross term here: the lag terms alone)
    assert 0.3 < adapter.density_scale < 3.0, adapter.density_scale
