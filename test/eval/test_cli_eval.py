"""`fiducial_ins eval` and `fiducial_ins study` from the command line."""
from __future__ import annotations

import re

import numpy as np
import pytest

from fiducial_ins_ros.cli import main
from fiducial_ins_ros.eval.metrics import read_tum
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
    assert ev.metrics.nees_mean is not None and 1.0 < ev.metrics.nees_mean < 30.0
    assert "bias panel skipped" in out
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
        "/fiducial_ins/accel_bias": ("vec", rec.t, rec.x[:, 9:12]),
        "/fiducial_ins/gyro_bias": ("vec", rec.t, rec.x[:, 12:15])})
    gt_bag = bag_writer(tmp_path / "gt", {
        "/ground_truth/odom": ("odom", rec.t, rec.x_true, None),
        "/ground_truth/accel_bias": ("vec", rec.t, rec.x_true[:, 9:12]),
        "/ground_truth/gyro_bias": ("vec", rec.t, rec.x_true[:, 12:15])})
    png, tum = tmp_path / "r.png", tmp_path / "e.tum"
    assert main(["eval", str(est_bag), "--gt", str(gt_bag), "--png", str(png), "--tum", str(tum)]) == 0
    out = capsys.readouterr().out
    assert "final accel bias error" in out and "bias panel skipped" not in out
    assert png.stat().st_size > 10_000 and (tmp_path / "e_gt.tum").exists()
    ev = evaluate_bag(est_bag, gt_bag)
    e = rec.error[:, 0:3]
    # stamps are ns-rounded in the bag: the ATE equals the record's own position RMSE
    assert ev.metrics.ate == pytest.approx(np.sqrt(np.mean(np.sum(e ** 2, axis=1))), rel=1e-6)
    assert ev.has_biases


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
