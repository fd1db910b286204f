"""``update.measurement: position`` against ``corners`` (issue 12 part 3), side by side on the
same seeds: the realistic profile with the package defaults otherwise (bench_profiles' cases),
position RMSE, pose NEES (6 dof), yaw (psi) RMSE, the fraction of markers gated, the worst
final error and the recoveries.

Run: ``.venv/bin/python bench/bench_measurement.py [--runs 20] [--profile realistic]``;
``--cost``: the update's time per image of 1, 4 and 12 markers in each mode instead;
``--vision``: the marker measurement's own time per frame (``MarkerMeasurer.measure``:
IPPE, Gauss-Newton, covariances, from given corners) of 1, 7 and 20 markers instead.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_profiles import CASES, DURATION_S, SETTLE_S, TARGET_RMSE  # noqa: E402

import time  # noqa: E402

import numpy as np  # noqa: E402

from fiducial_ins_ros.core.config import EstimatorConfig  # noqa: E402
from fiducial_ins_ros.core.corners import linearize_corners  # noqa: E402
from fiducial_ins_ros.core.ekf import Ekf  # noqa: E402
from fiducial_ins_ros.core.measurements import MarkerFrame, MarkerObservation  # noqa: E402
from fiducial_ins_ros.core.model import h_markers  # noqa: E402
from fiducial_ins_ros.eval.study import run_study  # noqa: E402

MODES = ("position", "corners")


def table(runs: int, profile: str = "realistic", workers: int | None = None,
          modes: tuple[str, ...] = MODES) -> str:
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    rows = {}
    walls = {}
    for mode in modes:
        rows[mode], walls[mode] = run_study(CASES, runs=runs, duration=DURATION_S,
                                            settle_s=SETTLE_S, smoother=False, workers=workers,
                                            profile=profile, baselines=False,
                                            params={"update.measurement": mode})
    lines = [f"{profile} profile, {runs} seeded runs of {DURATION_S:g} s per case and mode "
             f"(same seeds), scored from {SETTLE_S:g} s after the first output; "
             + ", ".join(f"{m} {walls[m]:.0f} s" for m in modes) + f" on {workers} processes.\n",
             "| case | measurement | pos RMSE mean / worst [mm] | target | pose NEES (6 dof) "
             "| yaw RMSE [deg] | gated [%] | final error worst [mm] | recoveries |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for k, case in enumerate(CASES):
        for mode in modes:
            s = rows[mode][k]
            pos = s.runs["ekf_pos"]
            lines.append(
                f"| {case.trajectory} {case.map_name} | {mode} "
                f"| {1e3 * s.mean('ekf_pos'):.2f} / {1e3 * max(pos):.2f} "
                f"| <= {1e3 * TARGET_RMSE[case.map_name]:.0f} | {s.mean('ekf_pose_nees'):.2f} "
                f"| {s.mean('ekf_yaw'):.3f} | {100 * s.mean('ekf_gated'):.2f} "
                f"| {1e3 * max(s.runs['ekf_final']):.1f} | {int(sum(s.runs['ekf_recoveries']))} |")
    return "\n".join(lines)


def update_cost(counts=(1, 4, 12), repeats: int = 300) -> str:
    """Median time of ``Ekf.update`` per image of q markers 1.5 m below, each observation with
    both its position and its corners (exact, the filter at the truth), in each mode."""
    x = np.zeros(15)
    x[2], x[8] = 1.5, 0.3
    P = np.eye(15) * 1e-4
    lines = ["| markers | " + " | ".join(f"{m} [us]" for m in MODES) + " |",
             "|---:|" + "---:|" * len(MODES)]
    for q in counts:
        r_G = np.column_stack((np.linspace(-0.6, 0.6, q), np.tile([-0.3, 0.0, 0.3], q)[:q],
                               np.zeros(q)))
        cfg = {m: EstimatorConfig.from_params({"update.measurement": m}) for m in MODES}
        c = cfg["corners"]
        y = h_markers(x, r_G, c.D_CB, c.r_B_CB)
        hc, _, _ = linearize_corners(x, r_G, np.tile(np.eye(3), (q, 1, 1)), np.full(q, 0.2),
                                     c.D_CB, c.r_B_CB)
        frame = MarkerFrame(0.0, tuple(
            MarkerObservation(i, y[i], np.eye(3) * 1e-6, r_G[i], None, np.eye(3), None,
                              hc[i].reshape(4, 2), np.eye(8) * 1e-6, 0.2) for i in range(q)))
        row = []
        for m in MODES:
            ekf = Ekf(cfg[m])
            ts = []
            for _ in range(repeats):
                ekf.initialize(0.0, x, P)
                t0 = time.perf_counter()
                ekf.update(frame)
                ts.append(time.perf_counter() - t0)
            row.append(f"{1e6 * float(np.median(ts)):.0f}")
        lines.append(f"| {q} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def vision_cost(counts=(1, 7, 20), repeats: int = 300) -> str:
    """Median CPU time of ``MarkerMeasurer.measure`` per frame of q markers 1.5 m below a camera
    looking down (true corners plus 0.1 px noise), for an undistorted and a plumb_bob camera;
    the signal-level simulator (``sim.fiducials.CornerSimulator``) and the workers run it per
    frame."""
    from dataclasses import replace

    from fiducial_ins_ros.sim.render import true_corners_px
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.detector import Detections
    from fiducial_ins_ros.vision.markers import MarkerMap
    from fiducial_ins_ros.vision.measurement import MarkerMeasurer

    mm = MarkerMap.grid(9, 9, 0.3, 0.12)
    plain = CameraModel.from_fov()
    cams = {"pinhole": plain,
            "plumb_bob": replace(plain, D=np.array([-0.05, 0.01, 0.0, 0.0, 0.0]))}
    rng = np.random.default_rng(0)
    lines = ["| markers | " + " | ".join(f"{c} [ms]" for c in cams) + " |",
             "|---:|" + "---:|" * len(cams)]
    for q in counts:
        row = []
        for cam in cams.values():
            ids = mm.ids[np.argsort(np.linalg.norm(
                np.array([mm.markers[int(i)].r_G_iG for i in mm.ids])[:, :2] - 1.2, axis=1))[:q]]
            _, uv, _ = true_corners_px(mm, cam, np.diag([1.0, -1.0, -1.0]),
                                       np.array([1.2, 1.2, 1.5]), ids=ids)
            det = Detections(ids, uv + rng.normal(0.0, 0.1, uv.shape), np.ones(q, bool))
            m = MarkerMeasurer(mm, cam)
            assert len(m.measure(0.0, det)[0].observations) == q
            ts = []
            for _ in range(repeats):                # CPU time: others' time slices left out
                t0 = time.thread_time()
                m.measure(0.0, det)
                ts.append(time.thread_time() - t0)
            row.append(f"{1e3 * float(np.median(ts)):.3f}")
        lines.append(f"| {q} | " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--profile", default="realistic", choices=("realistic", "ideal"))
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--cost", action="store_true")
    ap.add_argument("--vision", action="store_true")
    a = ap.parse_args()
    print(vision_cost() if a.vision else update_cost() if a.cost
          else table(a.runs, a.profile, modes=tuple(a.modes)))
