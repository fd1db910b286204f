"""Metrics against hand-computed cases, TUM round trips, association and invalid data."""
from __future__ import annotations


import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from fiducial_ins_ros.errors import FiducialInsError
from fiducial_ins_ros.eval.metrics import (
    THREE_SIGMA_PROBABILITY, BiasSeries, EvaluationError, PoseTrajectory, align_se3, associate,
    ate, ate_aligned, attitude_error_G, bias_errors, evaluate_pair, pose_nees, read_tum, rpe,
    three_sigma_shares, write_tum)


def truth_traj(n: int = 401, rate: float = 20.0) -> PoseTrajectory:
    """A curvy path with varying attitude, (n,) samples at ``rate`` Hz."""
    t = np.arange(n) / rate
    r = np.column_stack((2 * np.sin(0.3 * t), np.cos(0.2 * t), 1.5 + 0.1 * np.sin(t)))
    alpha = np.column_stack((0.2 * np.sin(0.5 * t), 0.1 * np.cos(0.7 * t), 0.4 * t))
    return PoseTrajectory.from_euler(t, r, alpha, name="truth")


def test_constant_offset_gives_ate_equal_to_offset_and_aligns_away():
    gt = truth_traj()
    offset = np.array([0.03, -0.04, 0.012])
    est = PoseTrajectory(gt.t, gt.r_G + offset, gt.quat_xyzw, name="est")
    pair = associate(est, gt)
    assert ate(pair) == pytest.approx(np.linalg.norm(offset), rel=1e-12)
    assert ate_aligned(pair)[0] < 1e-12
    assert np.abs(attitude_error_G(pair)).max() < 1e-12


def test_rotated_translated_copy_aligns_to_zero():
    gt = truth_traj()
    R = Rotation.from_rotvec([0.1, -0.2, 0.7])
    p = np.array([1.0, -2.0, 0.5])
    est = PoseTrajectory(gt.t, R.apply(gt.r_G) + p, (R * gt.rotations).as_quat(), name="est")
    pair = associate(est, gt)
    assert ate(pair) > 0.5
    err, R_fit, p_fit = ate_aligned(pair)
    assert err < 1e-10
    assert np.allclose(R_fit, R.inv().as_matrix(), atol=1e-10)
    assert np.allclose(R_fit @ p + p_fit, 0.0, atol=1e-10)


def test_align_se3_rejects_reflection_and_few_points():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20, 3))
    mirrored = pts * np.array([1.0, 1.0, -1.0])
    R, _ = align_se3(pts, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(EvaluationError, match=">= 3 poses"):
        align_se3(pts[:2], pts[:2])


def test_rpe_on_known_translation_and_rotation_drift():
    gt = truth_traj(n=801, rate=20.0)
    v = np.array([0.002, -0.001, 0.0005])      # [m/s] drift in G
    w = 0.003                                  # [rad/s] yaw drift about G's z
    # estimate = drift applied in G: R_est = Rz(w t) R_true, r_est = r_true + v t
    Rz = Rotation.from_rotvec(np.outer(gt.t, [0.0, 0.0, w]))
    est = PoseTrajectory(gt.t, gt.r_G + np.outer(gt.t, v), (Rz * gt.rotations).as_quat(), name="est")
    pair = associate(est, gt)
    for delta in (1.0, 10.0):
        res = rpe(pair, delta)
        assert res.rotation_rmse == pytest.approx(w * delta, rel=1e-9)
        assert res.pairs == len(gt.t) - int(round(delta * 20))
    # pure translation drift: relative translation error = |v| delta exactly
    est_t = PoseTrajectory(gt.t, gt.r_G + np.outer(gt.t, v), gt.quat_xyzw, name="est")
    res = rpe(associate(est_t, gt), 10.0)
    assert res.translation_rmse == pytest.approx(np.linalg.norm(v) * 10.0, rel=1e-9)
    assert res.rotation_rmse < 1e-12
    with pytest.raises(EvaluationError, match="spans only"):
        rpe(pair, 100.0)


def test_association_interpolates_and_drops_gaps():
    gt = truth_traj(n=201, rate=10.0)                   # 0..20 s
    keep = ~((gt.t > 5.0) & (gt.t < 6.0))               # a 1 s hole in the truth
    gt_holed = gt.subset(keep)
    t_est = np.arange(0.05, 20.5, 0.1)                 # between samples, and past the end
    fine = truth_traj(n=4001, rate=200.0)
    idx = np.round(t_est * 200).astype(int)
    ok = idx < len(fine.t)
    est = fine.subset(idx[ok])
    pair = associate(est, gt_holed, max_gap=0.15)
    # stamps in the hole and beyond the truth's end are dropped
    assert not np.any((pair.estimate.t > 5.0) & (pair.estimate.t < 6.0))
    assert pair.estimate.t[-1] <= gt.t[-1]
    assert pair.dropped == len(est) - len(pair.estimate)
    assert pair.dropped >= 10
    # linear interpolation of a smooth path at 10 Hz: within a few mm of the true value
    assert np.abs(pair.truth.r_G - pair.estimate.r_G).max() < 5e-3
    with pytest.raises(EvaluationError, match="same clock"):
        associate(PoseTrajectory(gt.t + 1000, gt.r_G, gt.quat_xyzw), gt)


def test_pose_nees_and_three_sigma_by_hand():
    gt = truth_traj(n=5)
    e = np.array([[0.01, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.003, 0.0, 0.0], [0.0, 0.0, 0.04, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    sig = np.array([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
    cov = np.repeat(np.diag(sig ** 2)[None], 5, axis=0)
    R_est = Rotation.from_rotvec(e[:, 3:]) * gt.rotations
    est = PoseTrajectory(gt.t, gt.r_G + e[:, :3], R_est.as_quat(), cov, "est")
    pair = associate(est, gt)
    assert np.allclose(pose_nees(pair), [1.0, 4.0, 9.0, 16.0, 0.0], rtol=1e-9, atol=1e-12)
    s = three_sigma_shares(pair)
    # |e| <= 3 sigma on each axis except z at sample 3 (4 sigma)
    assert np.allclose(s.per_axis, [1.0, 1.0, 0.8, 1.0, 1.0, 1.0])
    # 99.73% chi2 quantiles: 3 dof 14.16, 6 dof 20.06: only NEES 16 (position) fails at 3 dof
    assert s.position_joint == pytest.approx(0.8)
    assert s.pose_joint == pytest.approx(1.0)
    assert THREE_SIGMA_PROBABILITY == pytest.approx(0.9973, abs=1e-4)
    m = evaluate_pair(pair)
    assert m.nees_mean == pytest.approx(6.0)


def test_check_says_why():
    gt = truth_traj(n=10)
    with pytest.raises(EvaluationError, match="increase strictly"):
        PoseTrajectory(gt.t[::-1], gt.r_G, gt.quat_xyzw).check()
    r = gt.r_G.copy()
    r[4, 1] = np.nan
    with pytest.raises(EvaluationError, match="not finite at sample 4"):
        PoseTrajectory(gt.t, r, gt.quat_xyzw).check()
    with pytest.raises(EvaluationError, match="norm"):
        PoseTrajectory(gt.t, gt.r_G, 2 * gt.quat_xyzw).check()
    with pytest.raises(EvaluationError, match=r"shape \(10, 3\)"):
        PoseTrajectory(gt.t, gt.r_G[:, :2], gt.quat_xyzw).check()
    with pytest.raises(FiducialInsError, match="no poses"):
        PoseTrajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))).check()
    with pytest.raises(EvaluationError, match="no pose covariance"):
        pose_nees(associate(gt, gt))


def test_bias_errors_interpolate_truth():
    t = np.linspace(0.0, 10.0, 11)
    truth = BiasSeries(t, np.outer(t, [0.01, 0.0, 0.0]), np.outer(t, [0.0, 1e-4, 0.0]))
    te = np.array([0.5, 5.25, 9.9, 12.0])
    est = BiasSeries(te, np.zeros((4, 3)), np.zeros((4, 3)))
    tt, ea, eg = bias_errors(est, truth)
    assert np.allclose(tt, te[:3])
    assert np.allclose(ea[:, 0], -0.01 * te[:3])
    assert np.allclose(eg[:, 1], -1e-4 * te[:3])
    with pytest.raises(EvaluationError, match="shape"):
        BiasSeries(t, np.zeros((3, 3)), np.zeros((11, 3))).check()


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-6, 1e4))
def test_tum_round_trip_is_exact(tmp_path_factory, n, seed, scale):
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.cumsum(rng.uniform(1e-3, 1.0, n))
    traj = PoseTrajectory(t, rng.normal(size=(n, 3)) * scale, Rotation.random(n, rng).as_quat())
    path = write_tum(tmp_path_factory.mktemp("tum") / "x.tum", traj)
    back = read_tum(path)
    assert np.array_equal(back.t, traj.t)
    assert np.array_equal(back.r_G, traj.r_G)
    assert np.array_equal(back.quat_xyzw, traj.quat_xyzw)


def test_read_tum_rejects_bad_files(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(EvaluationError, match="8 columns"):
        read_tum(p)
    with pytest.raises(EvaluationError, match="cannot read"):
        read_tum(tmp_path / "missing.tum")
    p.write_text("0 1 2 3 0 0 0 1\n0 1 2 3 0 0 0 1\n")
    with pytest.raises(EvaluationError, match="increase"):
        read_tum(p)
