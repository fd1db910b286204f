"""`fiducial_ins eval` and `fiducial_ins study` from the command line."""
from __future__ import annotations

import re

import numpy as np
import pytest

from fiducial_ins_ros.cli import main
from fiducial_ins_ros.eval.metrics import bias_errors, read_tum
from fiducial_ins_ros.eval.report import evaluate_bag


@pytest.fixture(scope="module")
def project_bag(tmp_path_factory):
    """A 3 s rendered-image bag from `fiducial_ins simulate`, run through `fiducial_ins run`."""
    d = tmp_path_factory.mktemp("chain")
    assert main(["simulate", "--duration", "3", "--out", str(d / "sim.mcap"), "--quiet"]) == 0
    assert main(["run", str(d / "sim.mcap"), "--out", str(d / "out.mcap"), "--quiet"]) == 0
    return d / "out.mcap"


def test_eval_on_the_project_chain(project_bag, capsys):
    assert main(["eval", str(project_bag)]) == 0
    out = capsys.readouterr().out
    ev = evaluate_bag(project_bag)
    printed = float(re.search(r"ATE, no alignment \[mm\]\s*\|\s*([0-9.]+)", out).group(1))
    assert printed == pytest.approx(1e3 * ev.metrics.ate, abs=1e-3)
    assert ev.metrics.ate < 5e-3                     # rendered images, millimetres
    # the defaults are for real IMUs (20x the simulated datasheet noise): cautious on this
    # ideal bag, so the NEES is well below its 6 dof, never above
    assert ev.metrics.nees_mean is not None and 0.05 < ev.metrics.nees_mean < 30.0
    # the run's bias estimates and per-image updates are there, and the sim's bias truth
    assert "final gyro bias error [rad/s]" in out and "bias panels" not in out
    assert "NIS per dof over accepted markers" in out and "NIS panel skipped" not in out
    assert ev.has_biases and ev.bias_estimate.gyro_sigma is not None
    assert ev.bias_truth.gyro_sigma is None                  # the truth has no covariance
    assert len(ev.frame_updates) > 80 and ev.frame_updates["accepted"].sum() > 500
    png = project_bag.with_name("out_eval.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tum = read_tum(project_bag.with_name("out.tum"))
    gt = read_tum(project_bag.with_name("out_gt.tum"))
    assert len(tum) == ev.metrics.n == len(gt)
    assert np.array_equal(tum.r_G, ev.pair.estimate.r_G)


def test_eval_with_separate_truth_bag_and_bias_topics(tmp_path, short_run, bag_writer, capsys):
    _, _, _, _, rec = short_run
    est_bag = bag_writer(tmp_path / "est", {
        "/fiducial_ins/odom": ("odom", rec.t, rec.x, rec.P),
        "/fiducial_ins/imu_bias": ("bias", rec.t, rec.x[:, 9:12], rec.x[:, 12:15],
                                   np.sqrt(np.diagonal(rec.P, axis1=1, axis2=2)[:, 9:15]))})
    gt_bag = bag_writer(tmp_path / "gt", {
        "/ground_truth/odom": ("odom", rec.t, rec.x_true, None),
        "/ground_truth/imu_bias": ("bias", rec.t, rec.x_true[:, 9:12], rec.x_true[:, 12:15],
                                   None)})
    png, tum = tmp_path / "r.png", tmp_path / "e.tum"
    assert main(["eval", str(est_bag), "--gt", str(gt_bag), "--png", str(png), "--tum", str(tum)]) == 0
    out = capsys.readouterr().out
    assert "final accel bias error" in out and "bias panels" not in out
    assert png.stat().st_size > 10_000 and (tmp_path / "e_gt.tum").exists()
    ev = evaluate_bag(est_bag, gt_bag)
    e = rec.error[:, 0:3]
    # stamps are ns-rounded in the bag: the ATE equals the record's own position RMSE
    assert ev.metrics.ate == pytest.approx(np.sqrt(np.mean(np.sum(e ** 2, axis=1))), rel=1e-6)
    assert ev.has_biases
    np.testing.assert_allclose(ev.bias_estimate.gyro_sigma,
                               np.sqrt(np.diagonal(rec.P, axis1=1, axis2=2)[:, 12:15]))
    _, ea, _ = bias_errors(ev.bias_estimate, ev.bias_truth)
    np.testing.assert_allclose(ea, rec.x[:, 9:12] - rec.x_true[:, 9:12], atol=1e-12)


def _truth_pose(rec):
    """The truth as (t, r_G, quat_xyzw) of B."""
    from scipy.spatial.transform import Rotation

    return rec.t, rec.x_true[:, 0:3], Rotation.from_euler("XYZ", rec.x_true[:, 6:9]).as_quat()


@pytest.mark.parametrize("kind", ["pose", "posecov", "tf", "tfmsg"])
def test_eval_reads_every_truth_type(tmp_path, short_run, bag_writer, kind):
    _, _, _, _, rec = short_run
    est = bag_writer(tmp_path / "est", {"/fiducial_ins/odom": ("odom", rec.t, rec.x, rec.P),
                                        "/ground_truth/odom": ("odom", rec.t, rec.x_true, None)})
    topic = "/tf" if kind == "tfmsg" else "/mocap/body"
    gt = bag_writer(tmp_path / "gt", {topic: (kind, *_truth_pose(rec))})
    ref = evaluate_bag(est)
    child = "body" if kind in ("tf", "tfmsg") else None
    # the truth's reading is the point here: no figure (drawing one takes most of a second)
    args = ["eval", str(est), "--gt", str(gt), "--gt-topic", topic, "--no-png",
            "--tum", str(tmp_path / "e.tum")] + (["--gt-child-frame", child] if child else [])
    assert main(args) == 0
    assert not list(tmp_path.rglob("*.png")) and (tmp_path / "e_gt.tum").exists()
    ev = evaluate_bag(est, gt, gt_topic=topic, gt_child_frame=child)
    assert ev.metrics.n == ref.metrics.n
    assert ev.metrics.ate == pytest.approx(ref.metrics.ate, rel=1e-9)
    assert ev.metrics.attitude_rmse == pytest.approx(ref.metrics.attitude_rmse, rel=1e-6, abs=1e-12)


def test_eval_reads_a_tum_truth_and_moves_a_rigid_body_to_base_link(tmp_path, short_run,
                                                                    bag_writer):
    """Motion capture tracks a rigid body R mounted on the robot: its poses, moved by the fixed
    R -> base_link transform, give the same errors as base_link's own truth."""
    from scipy.spatial.transform import Rotation

    from fiducial_ins_ros.eval.metrics import PoseTrajectory, write_tum

    _, _, _, _, rec = short_run
    est = bag_writer(tmp_path / "est", {"/fiducial_ins/odom": ("odom", rec.t, rec.x, rec.P),
                                        "/ground_truth/odom": ("odom", rec.t, rec.x_true, None)})
    ref = evaluate_bag(est)
    t, r_B, q_B = _truth_pose(rec)
    tum = tmp_path / "gt.tum"
    write_tum(tum, PoseTrajectory(t + 100.0, r_B, q_B))     # the bag's t0 is 100 s
    assert evaluate_bag(est, tum).metrics.ate == pytest.approx(ref.metrics.ate, rel=1e-9)
    # R = B moved by r_B_RB = (0.1, -0.05, 0.2) and turned 30 deg about z, 10 about x
    R_BR = Rotation.from_euler("zx", [30, 10], degrees=True)
    r_B_RB = np.array([0.1, -0.05, 0.2])
    R_GB = Rotation.from_quat(q_B)
    r_R, q_R = r_B + R_GB.apply(r_B_RB), (R_GB * R_BR).as_quat()
    # the offset: B in R's frame, and B's orientation relative to R
    R_RB = R_BR.inv()
    offset = [*R_RB.apply(-r_B_RB), *R_RB.as_quat()]
    gt = bag_writer(tmp_path / "gt", {"/mocap/rigid_body": ("pose", t, r_R, q_R)})
    moved = evaluate_bag(est, gt, gt_topic="/mocap/rigid_body", gt_body_offset=tuple(offset))
    assert moved.metrics.ate == pytest.approx(ref.metrics.ate, rel=1e-6)
    assert moved.metrics.attitude_rmse == pytest.approx(ref.metrics.attitude_rmse, rel=1e-4)
    unmoved = evaluate_bag(est, gt, gt_topic="/mocap/rigid_body")
    assert unmoved.metrics.ate > 0.1                          # the offset matters
    assert main(["eval", str(est), "--gt", str(gt), "--gt-topic", "/mocap/rigid_body",
                 "--gt-body-offset", *map(str, offset), "--no-png",
                 "--tum", str(tmp_path / "m.tum")]) == 0


def test_eval_truth_errors_are_one_line(tmp_path, short_run, bag_writer, capsys):
    _, _, _, _, rec = short_run
    est = bag_writer(tmp_path / "est", {"/fiducial_ins/odom": ("odom", rec.t, rec.x, rec.P),
                                        "/tf": ("tfmsg", *_truth_pose(rec))})
    cases = [(["--gt-topic", "/tf"], "--gt-child-frame"),
             (["--gt-topic", "/tf", "--gt-child-frame", "nope"],
              "child frames there: ['body', 'camera']"),
             (["--gt-topic", "/fiducial_ins/odom", "--gt-body-offset", "0", "0", "0", "0", "0",
               "0", "2"], "unit quaternion"),
             (["--gt-topic", "/none"], "no topic /none")]
    for extra, text in cases:
        assert main(["eval", str(est), *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and text in err, err


def test_eval_errors_are_one_line(tmp_path, short_run, bag_writer, capsys):
    _, _, _, _, rec = short_run
    bag = bag_writer(tmp_path / "only_est", {"/fiducial_ins/odom": ("odom", rec.t, rec.x, rec.P)})
    assert main(["eval", str(bag)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no topic /ground_truth/odom" in err
    assert main(["eval", str(tmp_path / "missing.mcap")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_study_command_prints_both_tables(capsys):
    assert main(["study", "--runs", "2", "--duration", "3", "--cases", "aggressive:30:dense",
                 "--profile", "ideal"]) == 0
    out = capsys.readouterr().out
    assert "profile ideal" in out and "| aggressive 30 Hz dense | 2 |" in out
    assert "EKF / tag-only" in out and "EKF / RTS smoother" in out
    # the default is the realistic profile: the filter starts itself; no smoother column there
    assert main(["study", "--runs", "1", "--duration", "3", "--cases", "hover:30:sparse"]) == 0
    out = capsys.readouterr().out
    assert "profile realistic" in out and "EKF pose NEES (6)" in out
    assert "| hover 30 Hz sparse | 1 |" in out and "EKF / tag-only" in out
    assert main(["study", "--cases", "loop:30:dense"]) == 1
