"""evo (the `eval` extra) reads our TUM files and computes the same ATE."""
from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from fiducial_ins_ros.eval.metrics import PoseTrajectory, associate, ate, ate_aligned, write_tum


def test_evo_reads_our_tum_and_agrees_on_ate(tmp_path, short_run):
    run, _, _, _, rec = short_run
    est = PoseTrajectory.from_euler(rec.t + 1.7e9, rec.x[:, 0:3], rec.x[:, 6:9], name="ekf")
    truth_t = np.asarray(run.imu.t, float)
    truth = np.array([run.true_state(k) for k in range(len(truth_t))])
    gt = PoseTrajectory.from_euler(truth_t + 1.7e9, truth[:, 0:3], truth[:, 6:9], name="truth")
    pair = associate(est, gt)
    ours = ate(pair)
    assert 1e-4 < ours < 1e-2                       # millimetres: a real, non-trivial error
    write_tum(tmp_path / "est.tum", pair.estimate)
    write_tum(tmp_path / "gt.tum", pair.truth)
    traj_est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    traj_ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    assert traj_est.num_poses == len(pair.estimate)
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=1e-6)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    theirs = ape.get_statistic(evo_metrics.StatisticsType.rmse)
    assert theirs == pytest.approx(ours, rel=1e-6)
    # and after SE(3) alignment (no scale), as `evo_ape tum ... -a`
    traj_est.align(traj_ref, correct_scale=False)
    ape.process_data((traj_ref, traj_est))
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(ate_aligned(pair)[0],
                                                                             rel=1e-6)
