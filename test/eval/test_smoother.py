"""The RTS smoother runs over the EKF's own forward pass and is at least as accurate."""
from __future__ import annotations

import numpy as np

from fiducial_ins_ros.core.state import ATT, POS
from fiducial_ins_ros.eval.smoother import smooth_run


def test_forward_pass_reproduces_the_estimator_and_smoother_beats_it(short_run):
    run, cfg, x0, P0, rec = short_run
    fp, sm = smooth_run(run, cfg, x0, P0)
    imu_nodes = np.flatnonzero(fp.is_imu)[1:]
    assert np.array_equal(fp.t[imu_nodes], rec.t)
    # the estimator's output at an IMU stamp precedes a frame of the same stamp: the prior
    assert np.abs(fp.x_prior[imu_nodes] - rec.x).max() < 1e-9
    assert np.abs(fp.P_prior[imu_nodes] - rec.P).max() < 1e-12
    assert fp.frames_applied >= 0.9 * len(run.frames)
    truth = np.array([run.true_state(k) for k in range(1, len(run.imu.t))])
    late = rec.t >= 1.0
    e_f = rec.error[late]
    e_s = (sm.x[imu_nodes] - truth)[late]
    e_s[:, ATT] = (e_s[:, ATT] + np.pi) % (2 * np.pi) - np.pi
    rms = lambda e, s: float(np.sqrt(np.mean(np.sum(e[:, s] ** 2, axis=1))))
    assert rms(e_s, POS) <= rms(e_f, POS)
    assert rms(e_s, ATT) <= rms(e_f, ATT)
    # smoothed covariance never above the filtered one (trace), and still consistent-ish
    tr_f = np.trace(fp.P_post, axis1=1, axis2=2)
    tr_s = np.trace(sm.P, axis1=1, axis2=2)
    assert np.all(tr_s <= tr_f * (1 + 1e-9))
    assert np.allclose(sm.x[-1], fp.x_post[-1]) and np.allclose(sm.P[-1], fp.P_post[-1])
    nees = np.einsum("ni,ni->n", e_s, np.linalg.solve(sm.P[imu_nodes][late], e_s[:, :, None])[:, :, 0])
    assert 5.0 < float(np.mean(nees)) < 40.0
