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
    run = simulate(ScenarioConfig(trajectory="figure8", duration=20.0, seed=3,
                                  estimator=matched_config(), measurement=RENDER_MEASUREMENT))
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
