"""``update.measurement: position`` against ``corners`` (issue 12 part 3), side by side on the
same seeds: the realistic profile with the package defaults otherwise (bench_profiles' cases),
position RMSE, pose NEES (6 dof), yaw (psi) RMSE, the fraction of markers gated, the worst
final error and the recoveries.

Run: ``.venv/bin/python bench/bench_measurement.py [--runs 20] [--profile realistic]``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_profiles import CASES, DURATION_S, SETTLE_S, TARGET_RMSE  # noqa: E402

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


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--profile", default="realistic", choices=("realistic", "ideal"))
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    a = ap.parse_args()
    print(table(a.runs, a.profile, modes=tuple(a.modes)))
