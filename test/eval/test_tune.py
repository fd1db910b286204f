"""``fiducial_ins tune``: Allan deviation, the innovation likelihood over a measured bag, the
same answer on a Dask LocalCluster as in local processes, the params file, bad input.

The bag: `fiducial_ins simulate`'s ideal profile (ADIS16448 densities: gyro 1.7e-4 rad/s/sqrt(Hz),
accel 2.0e-3 m/s^2/sqrt(Hz)), still for 3 s, then 5 s of the aggressive trajectory (its fast
turns make 1 ms of time offset visible in 5 s; a figure-eight needs longer), the images stamped
20 ms late (camera.time_offset -0.02 undoes it). The tuner starts from the package's defaults
(densities 20x, corner noise 4-8x the renders', a 3 mm map sigma for an exact map, no offset).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from fiducial_ins_ros.core.config import load_yaml
from fiducial_ins_ros.errors import BagError, ConfigError
from fiducial_ins_ros.eval import tune as T
from fiducial_ins_ros.offline import load_params_file, simulate_bag
from fiducial_ins_ros.sim.imu import ImuNoiseModel

TRUE_GYRO = ImuNoiseModel().gyro_noise_density
TRUE_ACCEL = ImuNoiseModel().accel_noise_density
DELAY = 0.02


def test_allan_deviation_of_white_noise_and_random_walk():
    """Synthetic white noise N plus a random walk K: the fit gives both within 10 %."""
    rate, n = 10.0, 400_000                        # 40000 s: the random walk shows past tau ~ 30 s
    N, K = 2e-3, 2e-4
    rng = np.random.default_rng(1)
    y = rng.normal(0, N * math.sqrt(rate), (n, 2)) \
        + np.cumsum(rng.normal(0, K / math.sqrt(rate), (n, 2)), axis=0)
    tau, adev, clusters = T.allan_deviation(y, rate)
    assert tau[0] == pytest.approx(1 / rate) and adev.shape == (tau.size, 2)
    for k in range(2):
        fit = T.fit_allan(tau, adev[:, k], clusters, n / rate)
        assert fit.white == pytest.approx(N, rel=0.1)
        assert fit.random_walk == pytest.approx(K, rel=0.1)
    # white noise alone: the slope -1/2, the density read at tau = 1 s
    w = rng.normal(0, N * math.sqrt(rate), 20_000)
    tau, adev, _ = T.allan_deviation(w, rate, taus=np.array([0.1, 1.0]))
    assert adev[1] == pytest.approx(N, rel=0.1)
    assert adev[0] / adev[1] == pytest.approx(math.sqrt(10), rel=0.1)


def test_still_segments_find_the_still_part():
    rate = 200.0
    t = np.arange(0, 10, 1 / rate)
    rng = np.random.default_rng(2)
    gyro = rng.normal(0, 0.002, (t.size, 3))
    accel = rng.normal(0, 0.02, (t.size, 3)) + [0, 0, 9.81]
    moving = (t >= 4.0) & (t < 7.0)
    gyro[moving] += np.sin(3 * t[moving])[:, None] * [1.0, 0.5, 0.2]
    segs = T.still_segments(t, gyro, accel, 9.81)
    (a0, a1), (b0, b1) = segs[:2]
    assert t[a0] == 0.0 and t[a1 - 1] == pytest.approx(4.0, abs=1.01)
    assert t[b0] == pytest.approx(7.0, abs=1.01) and t[b1 - 1] == t[-1]
    assert T.still_segments(t[:5], gyro[:5], accel[:5], 9.81) == []


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    from fiducial_ins_ros.ros.sim_source import SimSettings

    path = tmp_path_factory.mktemp("tune") / "still_late.mcap"
    simulate_bag(path, SimSettings(scenario="aggressive", duration_s=8.0, still_s=3.0,
                                   camera_delay_s=DELAY, seed=4), progress=False)
    return path


@pytest.fixture(scope="module")
def data(bag):
    return T.measure_bag(bag, load_params_file(None))


#: the search's rounds in these tests: the first finds the offset and the densities (within 11 %
#: on this bag), the second moves the corner scale and the map sigma; later rounds move the
#: objective by < 1 % of the first's gain (5 rounds took 40 s on a loaded machine, 2 take 16 s)
ROUNDS = 2


@pytest.fixture(scope="module")
def tuned(bag, data):
    return T.tune(bag, data.values, workers=2, data=data, max_rounds=ROUNDS, log=lambda s: None)


def test_tune_recovers_densities_and_time_offset(data, tuned):
    assert data.images > 200 and data.markers > 2000 and data.truth_t is not None
    a = tuned.allan
    assert a is not None and a.t0 == pytest.approx(data.imu[0].t) and a.duration_s > 2.5
    assert a.gyro == pytest.approx(TRUE_GYRO, rel=0.15)
    assert a.accel == pytest.approx(TRUE_ACCEL, rel=0.15)
    after = tuned.after
    assert after["imu.gyro_noise_density"] == pytest.approx(TRUE_GYRO, rel=0.3)
    assert after["imu.accel_noise_density"] == pytest.approx(TRUE_ACCEL, rel=0.3)
    assert abs(after["camera.time_offset"] + DELAY) < 1e-3
    # fast turns pin t_d (95 % half width under 0.1 ms): whether the file holds it or estimates
    # it online from the value found (time_offset_mode, unit-tested above) is here a comparison
    # of 0.11-0.13 mm against the filter's 0.10-0.15 mm position sigma, which the corner scale
    # and map sigma found move; either way the file says why, and the prior is the value found
    how = tuned.how["camera.estimate_time_offset"]
    if after["camera.estimate_time_offset"]:
        assert how.startswith("estimated online") and "+-0.0" in how
        assert after["camera.time_offset_sigma"] == T.TIME_OFFSET_SIGMA_FLOOR
    else:
        assert how.startswith("held") and "+-0.0" in how
    # the tuned filter is consistent on the innovations, the defaults' was not
    assert tuned.eval_before.nis_per_dof < 0.5
    assert 0.5 < tuned.eval_after.nis_per_dof < 2.0
    assert tuned.eval_after.nees < tuned.eval_before.nees
    assert tuned.search.objective < tuned.search.start_objective - 1000
    # the corner model scales as one: both terms by the same factor
    k = after["vision.sigma_px"] / tuned.before["vision.sigma_px"]
    assert after["vision.sigma_edge_px"] / tuned.before["vision.sigma_edge_px"] == \
        pytest.approx(k)
    assert 0.02 < k < 0.5


def test_a_dask_local_cluster_gives_the_same_answer(bag, data, tuned):
    distributed = pytest.importorskip("distributed")
    local = tuned                                   # on 2 local processes
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        dask = T.tune(bag, data.values, scheduler=cluster.scheduler_address, data=data,
                      max_rounds=ROUNDS, log=lambda s: None)
    assert dask.where.startswith("dask scheduler")
    assert dask.search.values == local.search.values
    assert dask.search.objective == local.search.objective
    assert dask.after == local.after


def test_params_file_keeps_the_users_keys_and_says_how(tmp_path, tuned):
    user = {"frames.world": "odom", "imu.gyro_noise_density": 1e-3, "vision.corner_noise": "auto"}
    text = T.params_file_text(tuned, user, "my.mcap")
    out = tmp_path / "tuned.yaml"
    out.write_text(text)
    values = load_params_file(out)                  # a valid params file
    assert values["frames.world"] == "odom"
    assert values["vision.corner_noise"] == "fixed"
    for k in T.TUNED_KEYS:
        assert values[k] == pytest.approx(tuned.after[k], rel=1e-5)     # 6 digits
    lines = text.splitlines()
    for key in ("gyro_noise_density", "time_offset", "sigma_px", "position_sigma"):
        i = next(i for i, ln in enumerate(lines) if ln.strip().startswith(key + ":"))
        assert "->" in lines[i - 1] and lines[i - 1].strip().startswith("#")
    assert "NIS per dof" in text and "NEES" in text
    assert set(load_yaml(out)) == set(user) | set(T.TUNED_KEYS)


def test_bad_input_gives_a_clear_error(tmp_path, bag):
    values = load_params_file(None)
    not_bag = tmp_path / "notes.mcap"
    not_bag.write_text("not a bag")
    with pytest.raises(BagError, match="cannot open bag"):
        T.measure_bag(not_bag, values)
    with pytest.raises(BagError, match="does not exist"):
        T.measure_bag(tmp_path / "missing.mcap", values)
    with pytest.raises(BagError, match="has no /no/imu topic"):
        T.measure_bag(bag, values, remap={"/imu/data": "/no/imu"})
    with pytest.raises(BagError, match="tune needs the camera images"):
        T.measure_bag(bag, values, remap={"/camera/image_raw": "/no/images"})
    # a map without the bag's markers
    other = tmp_path / "map.yaml"
    other.write_text("dictionary: DICT_APRILTAG_36h11\ndefault_size: 0.2\nmarkers:\n"
                     "  500:\n    position: [40.0, 40.0, 0.0]\n")
    with pytest.raises(BagError, match="not one mapped marker"):
        T.measure_bag(bag, dict(values, marker_map=str(other)))


def test_cli_tune_errors_before_work(tmp_path, bag):
    from fiducial_ins_ros.cli import main

    out = tmp_path / "exists.yaml"
    out.write_text("x: 1\n")
    assert main(["tune", str(bag), "--out", str(out)]) == 1
    assert main(["tune", str(bag), "--out", str(tmp_path / "no" / "dir.yaml")]) == 1
    assert main(["tune", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o.yaml")]) == 1
    with pytest.raises(ConfigError):
        T.allan_deviation(np.zeros(5), 100.0)


def test_imu_noise_from_a_still_imu():
    """A still IMU: the white densities within 10 %; the random walk read only from 30 s on."""
    from fiducial_ins_ros.core.measurements import ImuSample

    rate = 100.0
    rng = np.random.default_rng(5)

    def still(seconds):
        n = int(seconds * rate)
        g = rng.normal(0, 1e-3 * math.sqrt(rate), (n, 3))
        a = rng.normal(0, 1e-2 * math.sqrt(rate), (n, 3)) + [0.0, 0.0, 9.80665]
        return [ImuSample(k / rate, a[k], g[k]) for k in range(n)]

    short = T.imu_noise_from_still(still(10.0), 9.80665)
    assert short.gyro == pytest.approx(1e-3, rel=0.1)
    assert short.accel == pytest.approx(1e-2, rel=0.1)
    assert short.gyro_random_walk is None and "not read" in T.allan_text(short)
    long = T.imu_noise_from_still(still(40.0), 9.80665)
    assert long.gyro_random_walk is not None and long.duration_s > 39.0
    assert "bias random walk gyro" in T.allan_text(long)
    assert T.imu_noise_from_still(still(1.5), 9.80665) is None       # under MIN_STILL_S
    assert "no still segment" in T.allan_text(None)


def test_a_vibrating_still_vehicle_is_still():
    """Motor vibration (75 Hz, 0.5 m/s^2 and 0.02 rad/s RMS) does not hide a still segment, and
    the Allan fit still reads the white noise under it (a tone is not white: the search over
    the innovations raises the densities for it in motion)."""
    from fiducial_ins_ros.core.measurements import ImuSample

    rate = 200.0
    t = np.arange(0, 6, 1 / rate)
    rng = np.random.default_rng(6)
    vib = np.sin(2 * np.pi * 75.0 * t)[:, None] * math.sqrt(2)
    g = rng.normal(0, 1e-3 * math.sqrt(rate), (t.size, 3)) + 0.02 * vib
    a = rng.normal(0, 1e-2 * math.sqrt(rate), (t.size, 3)) + 0.5 * vib + [0, 0, 9.80665]
    assert T.still_segments(t, g, a, 9.80665, smooth_s=0.0) == []     # the raw test: moving
    fit = T.imu_noise_from_still([ImuSample(t[k], a[k], g[k]) for k in range(t.size)], 9.80665)
    assert fit is not None and fit.duration_s > 5.0
    assert fit.accel == pytest.approx(1e-2, rel=0.2)
    assert fit.gyro == pytest.approx(1e-3, rel=0.2)


def test_tune_scores_the_position_measurement_whatever_the_update_mode(data):
    """The tuned parameters serve both update.measurement modes; the score is (7)'s, so a user's
    `corners` params give the same evaluation (and never the 8-number innovations); the time
    offset being one of the candidates, the filter holds it fixed even when the user's params
    estimate it."""
    from dataclasses import replace

    position = replace(data, values={**data.values, "update.measurement": "position"})
    corners = replace(data, values={**data.values, "update.measurement": "corners"})
    estimating = replace(data, values={**data.values, "camera.estimate_time_offset": True})
    a, b, c = T.evaluate(position, {}), T.evaluate(corners, {}), T.evaluate(estimating, {})
    assert a.accepted > 1000 and a.objective == b.objective and a.nis == b.nis and a.dof == b.dof
    assert c.objective == a.objective and c.nis == a.nis


def _held(speed: float, sigma: float) -> T.Evaluation:
    return T.Evaluation(0.0, 1, 1, 0, 3.0, 3, speed_rms=speed, position_sigma=sigma)


def test_time_offset_mode_estimates_t_d_online_where_its_interval_matters():
    """The figure-eight's ideal bag (BENCHMARKS): 1 m/s, position sigma 0.07 mm, t_d's half
    width 0.48 ms (it was 1.7 ms off): online, from the value found, sigma at least 2 ms."""
    sigma, how = T.time_offset_mode(4.8e-4, _held(1.0, 7e-5), None)
    assert sigma == T.TIME_OFFSET_SIGMA_FLOOR and how.startswith("estimated online")
    sigma, _ = T.time_offset_mode(5e-3, _held(1.0, 7e-5), None)
    assert sigma == 5e-3                              # a wider interval is its own prior
    # the aggressive bag: 2.2 m/s over +-0.03 ms moves the markers less than the sigma: held
    sigma, how = T.time_offset_mode(3e-5, _held(2.2, 9e-5), None)
    assert sigma is None and how.startswith("held")
    # the user's own online estimate stays on with their sigma where t_d does not matter,
    # and takes the interval found where it does
    assert T.time_offset_mode(3e-5, _held(2.2, 9e-5), 0.01)[0] == 0.01
    assert T.time_offset_mode(5e-3, _held(1.0, 7e-5), 0.01)[0] == 5e-3
    # not identified (no curvature): online from the params' prior sigma; no output to judge
    # by: online with the interval found
    sigma, how = T.time_offset_mode(math.inf, _held(2.2, 9e-5), None, 0.02)
    assert sigma == 0.02 and "not identified" in how and "inf" not in how
    assert T.time_offset_mode(math.inf, _held(2.2, 9e-5), 0.05, 0.05)[0] == 0.05
    no_output = T.Evaluation(0.0, 0, 0, 0, 0.0, 0)
    assert T.time_offset_mode(3e-5, no_output, None)[0] == T.TIME_OFFSET_SIGMA_FLOOR


def _profile_batch(objective, seen):
    def batch(cands):
        seen.extend(cands)
        return [objective(c["camera.time_offset"]) for c in cands]
    return batch


def test_time_offset_profile_fits_the_smooth_likelihood_with_the_gate_open():
    """t_d's profile: a parabola over a grid, not the search's own value and +-1 ms curvature.
    The realistic figure-eight's objective along t_d (issue 12) stepped by 80 where a few markers
    changed sides of the gate; a step straddled by the search's probes made its half width
    0.3 ms at 11 ms off. Here: a -2 log L with its minimum at -20 ms and a 95 % half width of
    3 ms, plus a small ripple; the candidate starts 11 ms off."""
    seen: list = []
    true_td, half = -0.020, 0.003
    f = lambda td: CHI2 * ((td - true_td) / half) ** 2 + 0.3 * math.sin(td / 7e-4)  # noqa: E731
    cand = {"imu.gyro_noise_density": 1e-3, "corner_scale": 0.5, "camera.time_offset": -0.031}
    td, hw = T.profile_time_offset(cand, _profile_batch(f, seen))
    assert td == pytest.approx(true_td, abs=3e-4)
    assert hw == pytest.approx(half, rel=0.1)
    # every run has the gate open and the other parameters as given
    assert all(c["gate.probability"] == T.TIME_OFFSET_PROFILE_GATE for c in seen)
    assert all(c["imu.gyro_noise_density"] == 1e-3 and c["corner_scale"] == 0.5 for c in seen)
    # 11 ms off, beyond the first grid's +-8 ms: the grid moved once, then the fine fit
    assert len(seen) == 3 * (2 * T.TIME_OFFSET_PROFILE_POINTS + 1)
    # a narrow likelihood (the aggressive bag) is refitted over twice its half width
    seen.clear()
    g = lambda td: CHI2 * ((td - true_td) / 3e-4) ** 2  # noqa: E731
    td, hw = T.profile_time_offset({**cand, "camera.time_offset": -0.0215}, _profile_batch(g, seen))
    assert td == pytest.approx(true_td, abs=2e-5) and hw == pytest.approx(3e-4, rel=0.05)
    assert max(c["camera.time_offset"] for c in seen[-17:]) - td == pytest.approx(6e-4, abs=2e-5)


def test_time_offset_profile_moves_its_grid_to_the_minimum_and_says_when_flat():
    seen: list = []
    f = lambda td: 100.0 * (td + 0.020) ** 2 / 1e-4  # noqa: E731
    td, hw = T.profile_time_offset({"camera.time_offset": 0.0}, _profile_batch(f, seen))
    assert td == pytest.approx(-0.020, abs=1e-4)      # 20 ms off: the grid moved twice
    assert min(c["camera.time_offset"] for c in seen) < -0.020
    td, hw = T.profile_time_offset({"camera.time_offset": -0.01}, _profile_batch(lambda t: 5.0,
                                                                                []))
    assert (td, hw) == (-0.01, math.inf)             # flat: not identified, not moved
    # not one finite objective: not identified, the candidate's t_d kept
    td, hw = T.profile_time_offset({"camera.time_offset": -0.01},
                                   _profile_batch(lambda t: math.inf, []))
    assert (td, hw) == (-0.01, math.inf)


def test_time_offset_profile_beyond_its_grids_or_ragged_narrow_is_not_overconfident():
    """Review findings: a minimum beyond the grid's last move (40 ms off) gave the vertex
    clipped to the edge with a finite +-1 ms; now not identified. A narrow refit that finds no
    curvature (a step in the objective) discarded the wider fit; now the wider fit stands."""
    f = lambda td: CHI2 * ((td + 0.020) / 0.001) ** 2  # noqa: E731
    td, hw = T.profile_time_offset({"camera.time_offset": 0.020}, _profile_batch(f, []))
    assert (td, hw) == (0.020, math.inf)
    # a wide parabola (half width 1.5 ms) that is flat within +-0.6 ms of its minimum: the
    # first fit is finite, the narrow refit over +-3 ms sees no curvature in its middle
    seen: list = []
    wide = lambda td: CHI2 * ((td + 0.020) / 0.0015) ** 2  # noqa: E731
    g = lambda td: 0.0 if abs(td + 0.020) < 0.0031 else wide(td)  # noqa: E731
    td, hw = T.profile_time_offset({"camera.time_offset": -0.020}, _profile_batch(g, seen))
    assert math.isfinite(hw) and td == pytest.approx(-0.020, abs=1e-3)


CHI2 = T.CHI2_1_95
