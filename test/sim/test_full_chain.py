"""The full chain: images rendered along the figure-eight -> detection -> measurement (7) ->
EKF. It must reach the core accuracy targets (1 cm, 0.3 deg, 3 cm/s) within a factor 1.5, and
stay honest about its uncertainty."""
import numpy as np
import pytest

from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate, with_rendered_frames


@pytest.fixture(scope="module")
def chain():
    run = simulate(ScenarioConfig(trajectory="figure8", duration=20.0, seed=3))
    rendered, reports = with_rendered_frames(run)
    return run, rendered, reports, run_filter(rendered)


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
    e = rec.error
    pos = np.sqrt(np.mean(np.sum(e[:, 0:3] ** 2, axis=1)))
    vel = np.sqrt(np.mean(np.sum(e[:, 3:6] ** 2, axis=1)))
    att = np.degrees(np.sqrt(np.mean(np.sum(e[:, 6:9] ** 2, axis=1))))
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
