"""Statistical proof that the filter is right: Monte-Carlo NEES and NIS inside chi-square bands.

30 seeded runs of 20 s on the figure-eight; each filter starts from x0 ~ N(x_true, P0). The
run-averaged NEES (15 dof) and NIS must lie inside the two-sided 95% band (Bar-Shalom et al.
2001, 5.4.2) at >= 95% of the time steps; a filter told the IMU is 3x quieter than it is must
fail the same test.
"""
import numpy as np
import pytest

from fiducial_ins_ros.eval.consistency import monte_carlo
from fiducial_ins_ros.sim.profiles import matched_config
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate

# the filter told the simulator's own noise (the package defaults are for real platforms)
BASE = ScenarioConfig(trajectory="figure8", duration=20.0, estimator=matched_config())
RUNS = 30


@pytest.fixture(scope="module")
def nominal():
    return monte_carlo(BASE, RUNS)


def test_nees_is_inside_the_95_percent_band(nominal):
    assert nominal.runs == RUNS and nominal.t[-1] >= 19.99
    assert nominal.nees_inside >= 0.95, f"NEES inside the band at {nominal.nees_inside:.1%}"
    assert 14.0 < nominal.nees.mean() < 16.0


def test_nis_is_inside_the_95_percent_band(nominal):
    assert nominal.nis.size > 500
    assert nominal.nis_inside >= 0.95, f"NIS inside the band at {nominal.nis_inside:.1%}"


def test_an_overconfident_filter_fails():
    # a gross failure: 5 runs show it (their chi-square band is wider than 30 runs' and still
    # far below: inside 2.4 % of the time, mean NEES 78; 10 runs gave 2.5 % and 80)
    over = monte_carlo(BASE, 5, estimator=matched_config(
        imu__gyro_noise_density=1.7e-4 / 3, imu__accel_noise_density=2.0e-3 / 3,
        imu__gyro_bias_random_walk=1.9e-5 / 3, imu__accel_bias_random_walk=3.0e-3 / 3))
    assert over.nees_inside < 0.5
    assert over.nees.mean() > 30


def test_biases_are_estimated_within_30s_of_the_figure_eight():
    for seed in (0, 1, 2):
        run = simulate(ScenarioConfig(trajectory="figure8", duration=30.0, seed=seed,
                                      estimator=matched_config()))
        rec = run_filter(run)
        err = rec.error[-1]
        assert np.abs(err[12:15]).max() < 2e-3, f"gyro bias error {err[12:15]}"
        assert np.abs(err[9:12]).max() < 0.05, f"accel bias error {err[9:12]}"
