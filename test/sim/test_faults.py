"""Faults at the filter level: a wrong map entry and a 5 s loss of markers."""
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.measurements import MarkerFrame, MarkerObservation
from fiducial_ins_ros.sim.profiles import matched_config
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate


def pos_rmse(rec, mask=None):
    e = rec.error[:, 0:3] if mask is None else rec.error[mask, 0:3]
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


@pytest.fixture(scope="module")
def nominal():
    run = simulate(ScenarioConfig(trajectory="figure8", duration=20.0, seed=2,
                                  estimator=matched_config()))
    return run, run_filter(run)


def test_one_map_entry_wrong_by_half_a_metre_is_gated_and_does_not_drag(nominal):
    run, rec0 = nominal
    counts = {}
    for f in run.frames:
        for o in f.observations:
            counts[o.marker_id] = counts.get(o.marker_id, 0) + 1
    bad = max(counts, key=counts.get)       # the most often seen marker, in view at the start
    frames = [MarkerFrame(f.t, tuple(
        MarkerObservation(o.marker_id, o.r_C_iC, o.R_C,
                          o.r_G_iG + (np.array([0.5, 0.0, 0.0]) if o.marker_id == bad else 0.0))
        for o in f.observations)) for f in run.frames]
    gated, applied = [], []
    est_run = replace(run, frames=tuple(frames))
    from fiducial_ins_ros.core.fusion import FusionEstimator
    est = FusionEstimator(matched_config())

    def log(fu):
        for r in fu.results:
            if r.marker_id == bad:
                (applied if r.accepted else gated).append(r.nis)
    est.on_frame_update = log
    rec = run_filter(est_run, est)
    fix = est.last_pose_fix                 # the start-up fix drops it if it was in view
    at_start = {o.marker_id for f in frames if f.t == fix.t for o in f.observations}
    assert (bad in fix.rejected_ids) == (bad in at_start)
    assert len(gated) >= 0.98 * (counts[bad] - 2) and len(applied) == 0
    assert min(gated) > 100                 # rejected by a wide margin every time
    assert pos_rmse(rec) < 2.0 * pos_rmse(rec0) + 1e-3


def test_five_seconds_without_markers_coasts_honestly_and_reconverges():
    run = simulate(ScenarioConfig(trajectory="figure8", duration=20.0, seed=2,
                                  estimator=matched_config(), camera_outages=((8.0, 13.0),)))
    rec = run_filter(run)
    e = rec.error[:, 0:3]
    sig = np.sqrt(np.einsum("nii->ni", rec.P)[:, 0:3])
    out = (rec.t >= 8.0) & (rec.t < 13.0)
    assert np.mean(np.abs(e[out]) <= 3 * sig[out]) >= 0.95
    k_before = np.searchsorted(rec.t, 7.99)
    k_end = np.searchsorted(rec.t, 12.99)
    assert sig[k_end].max() > 10 * sig[k_before].max()       # covariance grew while coasting
    assert np.linalg.norm(e[k_end]) > 0.01                    # and there was real drift
    after = (rec.t >= 14.0)                                  # within 1 s of the markers' return
    steady = pos_rmse(rec, (rec.t > 3.0) & (rec.t < 8.0))
    assert pos_rmse(rec, after) < 3 * steady + 1e-3
