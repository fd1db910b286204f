"""A small Monte-Carlo study: the EKF beats tag-only by >= 2x and the tables say so."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.eval.metrics import EvaluationError
from fiducial_ins_ros.eval.study import StudyCase, baselines_table, run_study, study_table


def test_small_study_ekf_beats_tag_only_twice():
    case = StudyCase("figure8", 30.0, "dense")
    (summary,), wall = run_study([case], runs=2, duration=4.0, settle_s=1.0)
    ekf = np.asarray(summary.runs["ekf_pos"])
    tag = np.asarray(summary.runs["tag_pos"])
    assert len(ekf) == 2 and np.all(np.isfinite(ekf)) and np.all(np.isfinite(tag))
    assert np.all(ekf * 2.0 <= tag)                     # >= 2x better, at the IMU rate
    assert np.all(np.asarray(summary.runs["smoother_pos"]) <= ekf)
    assert np.all(np.asarray(summary.runs["imu_pos"]) > ekf)
    assert np.max(summary.runs["ekf_vs_forward"]) < 1e-9
    assert summary.mean("tag_avail") == 1.0
    table = study_table([summary])
    assert "figure8 30 Hz dense" in table and "±" in table
    ratios = baselines_table([summary])
    assert "| yes |" in ratios


def test_study_rejects_bad_arguments():
    with pytest.raises(EvaluationError, match="runs"):
        run_study([StudyCase("hover", 10.0, "dense")], runs=0)
    with pytest.raises(EvaluationError, match="settle"):
        run_study([StudyCase("hover", 10.0, "dense")], runs=1, duration=0.5, settle_s=1.0)
