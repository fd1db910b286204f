"""Evaluate an estimate against ground truth: the metrics table, a PNG report and TUM files.

``evaluate(estimate, truth)`` works on :class:`~.metrics.PoseTrajectory` objects from any
source; :func:`evaluate_bag` reads them from a bag (``fiducial_ins eval``). matplotlib is
imported lazily, with the Agg backend, only by :func:`write_png`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from .metrics import (THREE_SIGMA_PROBABILITY, AssociatedTrajectories, BiasSeries,
                      EvaluationError, PoseTrajectory, TrajectoryMetrics, associate, attitude_error_G, bias_errors, evaluate_pair,
                      pose_nees, position_error_G, write_tum)

__all__ = ["Evaluation", "evaluate", "evaluate_bag", "metrics_table", "write_png", "write_outputs"]


@dataclass
class Evaluation:
    """An associated estimate/truth pair, its metrics, the bias series if known, and the
    per-image update results (``frame_updates``: :class:`.bagio.FrameUpdates`) if known."""

    pair: AssociatedTrajectories
    metrics: TrajectoryMetrics
    bias_estimate: BiasSeries | None = None
    bias_truth: BiasSeries | None = None
    frame_updates: object | None = None

    @property
    def has_biases(self) -> bool:
        """Both the bias estimate and its truth: bias errors can be computed."""
        return self.bias_estimate is not None and self.bias_truth is not None


def evaluate(estimate: PoseTrajectory, truth: PoseTrajectory, max_gap: float = 0.05,
             bias_estimate: BiasSeries | None = None, bias_truth: BiasSeries | None = None,
             frame_updates: object | None = None) -> Evaluation:
    """Associate by stamp (truth interpolated, ``max_gap`` [s]) and compute every metric."""
    pair = associate(estimate, truth, max_gap)
    return Evaluation(pair, evaluate_pair(pair), bias_estimate, bias_truth, frame_updates)


def evaluate_bag(path: str | Path, gt_path: str | Path | None = None, max_gap: float = 0.05,
                 gt_topic: str | None = None, gt_child_frame: str | None = None,
                 gt_body_offset: tuple[float, ...] | None = None) -> Evaluation:
    """Read /fiducial_ins/odom from ``path`` and the truth from ``gt_path`` (default: the same
    bag): a TUM file (``.tum`` / ``.txt``) or the bag's ``gt_topic`` (default
    /ground_truth/odom; any of :data:`.bagio.TRUTH_TYPES`, ``gt_child_frame`` for /tf), moved
    by ``gt_body_offset`` (:func:`.bagio.apply_body_offset`) when given; plus the bias topics
    and the per-image updates when the bags hold them."""
    from .bagio import (TRUTH_TOPIC, apply_body_offset, read_biases, read_frame_updates,
                        read_odometry, read_truth)
    from .metrics import read_tum

    est = read_odometry(path)
    gt_source = Path(gt_path or path)
    tum = gt_source.suffix in (".tum", ".txt")
    if tum:
        if gt_topic or gt_child_frame:
            raise EvaluationError("--gt-topic and --gt-child-frame are for a bag, not a TUM file")
        gt = read_tum(gt_source)
    else:
        gt = read_truth(gt_source, gt_topic or TRUTH_TOPIC, gt_child_frame)
    if gt_body_offset is not None:
        gt = apply_body_offset(gt, gt_body_offset)
    b_est = read_biases(path, "estimate")
    b_true = None if tum else read_biases(gt_source, "truth")
    return evaluate(est, gt, max_gap, b_est, b_true, read_frame_updates(path))


def metrics_table(ev: Evaluation) -> str:
    """A markdown table of the metrics (units in the first column)."""
    m = ev.metrics
    rows = [("poses evaluated", f"{m.n} over {m.duration:.1f} s"
             + (f" ({m.dropped} without truth within the gap)" if m.dropped else "")),
            ("ATE, no alignment [mm]", f"{1e3 * m.ate:.3f}"),
            ("ATE after SE(3) alignment [mm]", f"{1e3 * m.ate_aligned:.3f}")]
    for d, r in sorted(m.rpe.items()):
        rows.append((f"RPE {d:g} s translation [mm]", f"{1e3 * r.translation_rmse:.3f} ({r.pairs} pairs)"))
        rows.append((f"RPE {d:g} s rotation [deg]", f"{math.degrees(r.rotation_rmse):.4f}"))
    rows.append(("attitude error RMS / max [deg]",
                 f"{math.degrees(m.attitude_rmse):.4f} / {math.degrees(m.attitude_max):.4f}"))
    if m.nees_mean is not None and m.shares is not None:
        rows.append(("pose NEES mean (6 dof; ideal 6)", f"{m.nees_mean:.2f}"))
        axes = ("x", "y", "z", "rot_x", "rot_y", "rot_z")
        rows.append(("time inside 3 sigma per axis (ideal 99.7%)",
                     ", ".join(f"{a} {100 * s:.1f}%" for a, s in zip(axes, m.shares.per_axis))))
        rows.append(("time inside 3 sigma jointly: position / pose",
                     f"{100 * m.shares.position_joint:.1f}% / {100 * m.shares.pose_joint:.1f}%"))
    else:
        rows.append(("NEES", "not available: the estimate carries no pose covariance"))
    if ev.has_biases:
        _, ea, eg = bias_errors(ev.bias_estimate, ev.bias_truth)
        rows.append(("final accel bias error [m/s^2]", f"{np.linalg.norm(ea[-1]):.2e}"))
        rows.append(("final gyro bias error [rad/s]", f"{np.linalg.norm(eg[-1]):.2e}"))
    elif ev.bias_estimate is not None:
        b = ev.bias_estimate
        rows.append(("final accel bias estimate [m/s^2]", _vec_pm(b.accel[-1], b.accel_sigma)))
        rows.append(("final gyro bias estimate [rad/s]", _vec_pm(b.gyro[-1], b.gyro_sigma)))
        rows.append(("bias errors", "not available: the truth has no bias topic"))
    else:
        rows.append(("bias errors", "not available: no bias topic (nav_msgs/Odometry has none)"))
    fu = ev.frame_updates
    if fu is not None and len(fu):
        ok = fu["accepted"] > 0
        dof = fu["nis_dof"][ok].sum()
        rows.append(("images updated / markers accepted / gated",
                     f"{len(fu)} / {int(fu['accepted'].sum())} / {int(fu['gated'].sum())}"))
        if dof > 0:
            rows.append(("NIS per dof over accepted markers (ideal 1)",
                         f"{fu['nis_accepted'][ok].sum() / dof:.3f}"))
    w = max(len(a) for a, _ in rows)
    out = [f"| {'metric'.ljust(w)} | value |", f"|{'-' * (w + 2)}|---|"]
    out += [f"| {a.ljust(w)} | {b} |" for a, b in rows]
    return "\n".join(out)


def _vec_pm(v: np.ndarray, sigma: np.ndarray | None) -> str:
    s = "" if sigma is None else " +- [" + ", ".join(f"{x:.1e}" for x in sigma[-1]) + "] (1 sigma)"
    return "[" + ", ".join(f"{x:.2e}" for x in v) + "]" + s


def write_png(path: str | Path, ev: Evaluation) -> Path:
    """The report figure: top view, per-axis position and attitude error with +-3 sigma, NEES
    over time with its 99.73% bound, the bias estimates with +-3 sigma and the truth when known
    (or a note why a panel is empty), and the NIS per image with the markers accepted and
    gated (from ``fiducial_ins run``'s /fiducial_ins/frame_updates)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pair = ev.pair
    t = pair.estimate.t - pair.estimate.t[0]
    e_r = position_error_G(pair)
    e_a = attitude_error_G(pair)
    cov = pair.estimate.cov_pose if pair.estimate.has_covariance else None
    sig = None if cov is None else np.sqrt(np.maximum(cov.diagonal(axis1=1, axis2=2), 0.0))
    fig, ax = plt.subplots(4, 2, figsize=(12, 14.5))
    a = ax[0, 0]
    a.plot(pair.truth.r_G[:, 0], pair.truth.r_G[:, 1], "k-", lw=2, label="truth")
    a.plot(pair.estimate.r_G[:, 0], pair.estimate.r_G[:, 1], "C1--", lw=1, label="estimate")
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x_G [m]"), a.set_ylabel("y_G [m]"), a.set_title("top view"), a.legend()
    for row, (err, scale, unit, labels) in enumerate(
            ((e_r, 1e3, "mm", "xyz"), (e_a, 180 / np.pi, "deg", ("rot_x", "rot_y", "rot_z")))):
        a = ax[0, 1] if row == 0 else ax[1, 0]
        for k in range(3):
            a.plot(t, err[:, k] * scale, f"C{k}", lw=0.8, label=f"{labels[k]}")
            if sig is not None:
                s = 3 * sig[:, 3 * row + k] * scale
                a.plot(t, s, f"C{k}:", lw=0.8)
                a.plot(t, -s, f"C{k}:", lw=0.8)
        a.set_xlabel("t [s]"), a.set_ylabel(f"error [{unit}]")
        a.set_title(("position" if row == 0 else "attitude (rotation vector in G)")
                    + " error, dotted: +-3 sigma")
        a.legend(fontsize=8)
    a = ax[1, 1]
    if cov is not None:
        nees = pose_nees(pair)
        a.semilogy(t, nees, "C0", lw=0.6, label="pose NEES (6 dof)")
        a.axhline(6.0, color="k", lw=0.8, label="expected 6")
        a.axhline(chi2.ppf(THREE_SIGMA_PROBABILITY, 6), color="r", ls="--", lw=0.8,
                  label="99.73% bound")
        a.legend(fontsize=8)
    else:
        a.text(0.5, 0.5, "no pose covariance: NEES not available", ha="center", transform=a.transAxes)
    a.set_xlabel("t [s]"), a.set_title("NEES over time")
    t0 = pair.estimate.t[0]
    for col, (label, unit, scale) in enumerate((("accelerometer", "m/s^2", 1.0),
                                                 ("gyro", "mrad/s", 1e3))):
        a = ax[2, col]
        be, bt = ev.bias_estimate, ev.bias_truth
        if be is not None:
            est = be.accel if col == 0 else be.gyro
            sig = be.accel_sigma if col == 0 else be.gyro_sigma
            for k in range(3):
                a.plot(be.t - t0, est[:, k] * scale, f"C{k}", lw=0.8, label=f"est {'xyz'[k]}")
                if sig is not None:
                    for sign in (1, -1):
                        a.plot(be.t - t0, (est[:, k] + sign * 3 * sig[:, k]) * scale, f"C{k}:",
                               lw=0.6)
                if bt is not None:
                    tru = bt.accel if col == 0 else bt.gyro
                    a.plot(bt.t - t0, tru[:, k] * scale, f"C{k}--", lw=0.8)
            a.set_ylabel(f"bias [{unit}]"), a.legend(fontsize=8)
            a.set_title(f"{label} bias, dotted: +-3 sigma"
                        + (", dashed: truth" if bt is not None else " (no truth in the bag)"))
        else:
            a.text(0.5, 0.5, "no bias topic in the bag\n(fiducial_ins run writes "
                   "/fiducial_ins/imu_bias)", ha="center", va="center", transform=a.transAxes)
            a.set_title(f"{label} bias: skipped")
            a.set_xticks([]), a.set_yticks([])
        a.set_xlabel("t [s]")
    fu = ev.frame_updates
    a, b = ax[3, 0], ax[3, 1]
    if fu is not None and len(fu):
        ok = fu["accepted"] > 0
        tf = fu.t - t0
        dof = fu["nis_dof"][ok]
        a.semilogy(tf[ok], fu["nis_accepted"][ok] / dof, "C0.", ms=2, label="NIS / dof, accepted")
        a.semilogy(tf[ok], chi2.ppf(THREE_SIGMA_PROBABILITY, dof) / dof, "r-", lw=0.6,
                   label="99.73% bound / dof")
        a.axhline(1.0, color="k", lw=0.8, label="expected 1")
        a.legend(fontsize=8)
        b.plot(tf, fu["accepted"], "C2", lw=0.8, label="accepted")
        b.plot(tf, fu["gated"], "C3", lw=0.8, label="gated")
        b.set_ylabel("markers per image"), b.legend(fontsize=8)
    else:
        for x in (a, b):
            x.text(0.5, 0.5, "no per-image updates in the bag\n(fiducial_ins run writes "
                   "/fiducial_ins/frame_updates)", ha="center", va="center", transform=x.transAxes)
    a.set_xlabel("t [s]"), a.set_title("NIS per image over time")
    b.set_xlabel("t [s]"), b.set_title("markers per image")
    fig.suptitle(f"{pair.estimate.name} vs {pair.truth.name}: ATE {1e3 * ev.metrics.ate:.2f} mm")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_outputs(ev: Evaluation, png: str | Path | None, tum: str | Path | None,
                  tum_truth: str | Path | None) -> list[Path]:
    """Write whichever of the PNG, the estimate's TUM file and the (associated) truth's TUM file
    are requested; returns the paths written."""
    out = []
    if png is not None:
        out.append(write_png(png, ev))
    if tum is not None:
        out.append(write_tum(tum, ev.pair.estimate))
    if tum_truth is not None:
        out.append(write_tum(tum_truth, ev.pair.truth))
    return out
