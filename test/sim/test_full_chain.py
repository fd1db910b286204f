"""The full chain: images rendered along the figure-eight -> detection -> measurement (7) ->
EKF. Told the renderer's corner noise and the simulator's IMU noise, it must reach the core
accuracy targets (1 cm, 0.3 deg, 3 cm/s) within a factor 1.5 and stay honest about its
uncertainty; with the package's defaults (chosen for real platforms) it must still reach them."""
import numpy as np
import pytest

from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.sim.profiles import RENDER_MEASUREMENT, matched_config
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate, with_rendered_frames


@pytest.fixture(scope="module")
def chain():
    # measurement (7) here; test_the_corners_measurement_on_the_same_rendered_images: corners
    run = simulate(ScenarioConfig(trajectory="figure8", duration=20.0, seed=3,
                                  estimator=matched_config(update__measurement="position"),
                                  measurement=RENDER_MEASUREMENT))
    rendered, reports = with_rendered_frames(run)
    return run, rendered, reports, run_filter(rendered)


def rmse(rec, settle_s=0.5):
    """Position, velocity [m, m/s] and attitude [deg] RMSE after ``settle_s``: the filter starts
    at the first image with velocity 0 (sigma initial.velocity_sigma), which the next images
    correct within 0.2 s."""
    e = rec.error[rec.t >= rec.t[0] + settle_s]
    return (np.sqrt(np.mean(np.sum(e[:, 0:3] ** 2, axis=1))),
            np.sqrt(np.mean(np.sum(e[:, 3:6] ** 2, axis=1))),
            np.degrees(np.sqrt(np.mean(np.sum(e[:, 6:9] ** 2, axis=1)))))


def test_detection_finds_the_markers_the_signal_model_sees(chain):
    run, rendered, reports, _ = chain
    seen_signal = sum(len(f.observations) for f in run.frames)
    seen_images = sum(len(f.observations) for f in rendered.frames)
    # the signal model counts markers fully in view with a 2 px margin; the detector needs a
    # little more border, so it may see slightly fewer
    assert seen_images >= 0.85 * seen_signal
    assert all(r.error == "" for r in reports)


def test_full_chain_reaches_the_accuracy_targets_within_1_5x(chain):
    *_, rec = chain
    pos, vel, att = rmse(rec)
    assert rec.t[0] < 0.1 and rec.t[-1] > 19.9
    assert pos <= 1.5 * 0.010, pos
    assert att <= 1.5 * 0.3, att
    assert vel <= 1.5 * 0.030, vel


def test_full_chain_is_honest_about_its_uncertainty(chain):
    *_, rec = chain
    nees = rec.nees()
    assert 5.0 < np.mean(nees) < 30.0
    nis_per_dof = np.array([n / d for _, n, d in rec.nis])
    assert 0.5 < nis_per_dof.mean() < 1.5


def test_the_package_defaults_reach_the_targets_on_rendered_images_too():
    """Defaults chosen for real platforms must not cost the ideal renders their accuracy."""
    run = simulate(ScenarioConfig(trajectory="figure8", duration=10.0, seed=3))
    rendered, _ = with_rendered_frames(run)
    rec = run_filter(rendered, FusionEstimator())
    pos, vel, att = rmse(rec)
    assert pos <= 0.010 and att <= 0.3 and vel <= 0.030, (pos, att, vel)


def test_the_corners_measurement_on_the_same_rendered_images(chain):
    """``update.measurement: corners`` over the same rendered frames (every marker carries its
    corners, so every update has 8 dof per marker): within 1.3x of (7)'s accuracy (measured
    0.128 against 0.111 mm, 0.0039 against 0.0035 deg) and not overconfident. Its NIS per dof
    sits lower than (7)'s (measured 0.48): the renders' corner model is 1.15-1.25x their true
    corner error, and (7)'s R has factors calibrated against that (MeasurementConfig.k_los,
    k_lat), the corners' noise has not, so here it weighs the corners a little low."""
    from dataclasses import replace

    run, rendered, _, rec_position = chain
    est = FusionEstimator(replace(run.estimator, update_measurement="corners"))
    rec = run_filter(rendered, est)
    assert rec.nis and all(d > 0 and d % 8 == 0 for _, _, d in rec.nis)
    pos, vel, att = rmse(rec)
    pos_7, _, att_7 = rmse(rec_position)
    assert pos <= 1.3 * pos_7 and att <= 1.3 * att_7, (pos, pos_7, att, att_7)
    assert 2.0 < np.mean(rec.nees()) < 30.0
    nis_per_dof = np.array([n / d for _, n, d in rec.nis])
    assert 0.3 < nis_per_dof.mean() < 1.5
