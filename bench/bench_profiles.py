"""Sensor profiles (issue 11): the Monte-Carlo study on the realistic and the ideal profile, with
the estimator's default parameters unchanged, and the verdicts against the issue's targets.

Realistic: every run draws its own IMU errors (10-30x datasheet noise with vibration, turn-on
biases up to 0.1 rad/s and 0.2 m/s^2, scale factor, misalignment, a random 3-D mounting), corner
noise 0.3-1 px measured through the vision's own code, lens distortion, dropped frames and map
errors (sim/profiles.py), and the EKF starts itself from the markers. Ideal: the profile the
package was developed on, the EKF started from x0 ~ N(x_true, P0) as the study always did.

Run: ``make bench`` or ``.venv/bin/python bench/bench_profiles.py [--runs 50]``;
``fiducial_ins study --profile realistic --runs 50 --cases figure8:30:dense ...`` gives the same
rows (same seeds).

Issue 12's self-calibration rows (``--robustness``): the realistic table repeated with the four
IMU noise densities 0.1x and 10x the defaults and with the camera stamped 20 ms late, each
with and without ``adapt.process_noise``, against the well-tuned case (the defaults). Options
for one such table: ``--noise-factor F`` (the four densities times F), ``--camera-delay S``
(stamps late by S seconds), ``--adapt`` (``adapt.process_noise: true``), ``--estimate-time-offset``
(``camera.estimate_time_offset: true``), ``--cases
figure8:dense,hover:sparse``, ``--settle S`` (scored from S seconds after the first output, not
1; alone: the well-tuned realistic table so scored).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.core.config import ESTIMATOR_PARAMS  # noqa: E402
from fiducial_ins_ros.eval.study import StudyCase, run_study  # noqa: E402
from fiducial_ins_ros.sim.profiles import matched_params  # noqa: E402

RUNS = 50
DURATION_S = 30.0
SETTLE_S = 1.0
CASES = [StudyCase(tr, 30.0, m) for tr in ("hover", "figure8", "aggressive")
         for m in ("dense", "sparse")]
TARGET_RMSE = {"dense": 0.005, "sparse": 0.015}


#: the IMU noise parameters --noise-factor multiplies
NOISE_KEYS = ("imu.gyro_noise_density", "imu.accel_noise_density", "imu.gyro_bias_random_walk",
              "imu.accel_bias_random_walk")


def off_params(noise_factor: float = 1.0, adapt: bool = False,
               estimate_time_offset: bool = False) -> dict:
    """Estimator parameters over the defaults: the IMU noise densities times ``noise_factor``,
    process-noise adaptation on or off, the camera-IMU time offset estimated or not."""
    defaults = {s.name: s.default for s in ESTIMATOR_PARAMS}
    p = {k: defaults[k] * noise_factor for k in NOISE_KEYS}
    p["adapt.process_noise"] = adapt
    p["camera.estimate_time_offset"] = estimate_time_offset
    return p


def parse_cases(text: str) -> list[StudyCase]:
    """``figure8:dense,hover:sparse`` -> the 30 Hz cases."""
    return [StudyCase(tr, 30.0, m) for tr, m in (c.split(":") for c in text.split(","))]


def profile_table(profile: str, runs: int, workers: int, params: dict | None = None,
                  cases: list[StudyCase] | None = None, settle_s: float = SETTLE_S
                  ) -> tuple[str, list]:
    summaries, wall = run_study(cases or CASES, runs=runs, duration=DURATION_S, settle_s=settle_s,
                                smoother=False, workers=workers, profile=profile,
                                baselines=False, params=params)
    lines = [f"{runs} seeded runs of {DURATION_S:g} s per case, 30 Hz camera, scored from "
             f"{settle_s:g} s after the EKF's first output; {wall:.0f} s on {workers} processes.\n",
             "| case | runs | pos RMSE mean / worst [mm] | target | att RMSE [deg] | pose NEES "
             "(6 dof) mean, target [3, 12] | final error worst [mm] (divergence: > 50) "
             "| recoveries | first output [s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in summaries:
        pos = s.runs["ekf_pos"]
        lines.append(
            f"| {s.case.trajectory} {s.case.map_name} | {len(pos)} "
            f"| {1e3 * s.mean('ekf_pos'):.2f} / {1e3 * max(pos):.2f} "
            f"| <= {1e3 * TARGET_RMSE[s.case.map_name]:.0f} "
            f"| {s.mean('ekf_att'):.3f} | {s.mean('ekf_pose_nees'):.2f} "
            f"| {1e3 * max(s.runs['ekf_final']):.1f} "
            f"| {int(sum(s.runs['ekf_recoveries']))} | {max(s.runs['ekf_start']):.3f} |")
    return "\n".join(lines), summaries


def verdicts(summaries) -> str:
    out = []
    for s in summaries:
        label = f"{s.case.trajectory} {s.case.map_name}"
        checks = [("no divergence", max(s.runs["ekf_final"]) < 0.05),
                  ("pose NEES in [3, 12]", 3.0 <= s.mean("ekf_pose_nees") <= 12.0),
                  ("RMSE target", s.mean("ekf_pos") <= TARGET_RMSE[s.case.map_name])]
        out.append(f"- {label}: " + ", ".join(f"{n} {'met' if ok else 'MISSED'}"
                                             for n, ok in checks))
    return "\n".join(out)


def ratios(new, old) -> str:
    lines = ["| case | pos RMSE, defaults / matched [mm] | ratio (target <= 2) | att RMSE ratio |",
             "|---|---:|---:|---:|"]
    for a, b in zip(new, old):
        r = a.mean("ekf_pos") / b.mean("ekf_pos")
        lines.append(f"| {a.case.trajectory} {a.case.map_name} | {1e3 * a.mean('ekf_pos'):.2f} / "
                     f"{1e3 * b.mean('ekf_pos'):.2f} | {r:.2f} {'met' if r <= 2.0 else 'MISSED'} "
                     f"| {a.mean('ekf_att') / b.mean('ekf_att'):.2f} |")
    return "\n".join(lines)


def robustness(runs: int, cases: list[StudyCase], workers: int) -> str:
    """Issue 12's done-when: NEES within [0.5, 2] x dof and RMSE within 1.5x of the well-tuned
    case, with the noise parameters 10x off either way and with a 20 ms late camera."""
    delayed = [StudyCase(c.trajectory, c.camera_rate, c.map_name, 0.02) for c in cases]
    _, tuned = profile_table("realistic", runs, workers, off_params(1.0), cases)
    rows = [("well tuned (defaults)", tuned)]
    for label, params, cs in (("densities 0.1x", off_params(0.1), cases),
                              ("densities 0.1x, adapt", off_params(0.1, True), cases),
                              ("densities 10x", off_params(10.0), cases),
                              ("densities 10x, adapt", off_params(10.0, True), cases),
                              ("defaults, adapt", off_params(1.0, True), cases),
                              ("camera 20 ms late", off_params(1.0), delayed),
                              ("camera 20 ms late, t_d estimated",
                               off_params(1.0, estimate_time_offset=True), delayed),
                              ("defaults, t_d estimated",
                               off_params(1.0, estimate_time_offset=True), cases)):
        rows.append((label, profile_table("realistic", runs, workers, params, cs)[1]))
    lines = [f"Realistic profile, {runs} seeded runs of {DURATION_S:g} s per case; pose NEES (6 "
             "dof) mean over the run from 1 s after the first output, target [3, 12]; RMSE "
             "ratio to the well-tuned case, target <= 1.5.\n",
             "| setting | case | pos RMSE mean [mm] | ratio | pose NEES | verdict |",
             "|---|---|---:|---:|---:|---|"]
    for label, summaries in rows:
        for s, ref in zip(summaries, tuned):
            r = s.mean("ekf_pos") / ref.mean("ekf_pos")
            nees = s.mean("ekf_pose_nees")
            ok = 3.0 <= nees <= 12.0 and r <= 1.5
            lines.append(f"| {label} | {s.case.trajectory} {s.case.map_name} "
                         f"| {1e3 * s.mean('ekf_pos'):.2f} | {r:.2f} | {nees:.2f} "
                         f"| {'met' if ok else 'MISSED'} |")
    return "\n".join(lines)


def main(runs: int = RUNS) -> str:
    workers = max(1, min(2, os.cpu_count() or 1))
    real, real_s = profile_table("realistic", runs, workers)
    ideal, ideal_s = profile_table("ideal", runs, workers)
    matched, matched_s = profile_table("ideal", runs, workers, matched_params())
    return ("### Realistic profile, default parameters\n\n" + real + "\n\nAgainst issue 11's "
            "targets (RMSE: the mean over runs):\n\n" + verdicts(real_s)
            + "\n\n### Ideal profile, the same default parameters\n\n" + ideal
            + "\n\n### Ideal profile, the filter told the simulator's noise (the old defaults' "
              "IMU densities and bias priors, an exact map)\n\n" + matched
            + "\n\nThe defaults chosen for real platforms against that, side by side (same "
              "seeds, same data):\n\n" + ratios(ideal_s, matched_s))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=RUNS)
    ap.add_argument("--robustness", action="store_true",
                    help="issue 12's table: densities 0.1x / 10x, adaptation, 20 ms late camera")
    ap.add_argument("--noise-factor", type=float, default=None,
                    help="one realistic table with the four IMU noise densities times this")
    ap.add_argument("--camera-delay", type=float, default=0.0,
                    help="the camera's stamps late by this [s] (with --noise-factor or alone)")
    ap.add_argument("--adapt", action="store_true", help="adapt.process_noise: true")
    ap.add_argument("--estimate-time-offset", action="store_true",
                    help="camera.estimate_time_offset: true")
    ap.add_argument("--cases", default=None, help="e.g. figure8:dense,hover:sparse (default: all)")
    ap.add_argument("--settle", type=float, default=SETTLE_S,
                    help="score from this long after the EKF's first output [s] (one table: "
                         "e.g. 10 for issue 12's 'the accuracy then', t_d estimated in 10 s)")
    ap.add_argument("--map-error", type=float, default=None, metavar="SIGMA",
                    help="the realistic profile's map error per axis [m] instead of its 0.002 "
                         "(0: an exact map; the filter's map.position_sigma stays the default)")
    ap.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="an estimator parameter over the table's own (YAML value), repeatable; "
                         "alone it gives the realistic table with the defaults and these")
    a = ap.parse_args()
    bad = [x for x in a.param if ":=" not in x]
    if bad:
        ap.error(f"-p takes NAME:=VALUE, got {bad}")
    extra = {k: yaml.safe_load(v) for k, v in (x.split(":=", 1) for x in a.param)}
    if extra and (a.map_error is not None or a.robustness):
        ap.error("-p applies to the realistic table alone (with or without --noise-factor, "
                 "--camera-delay, --adapt, --estimate-time-offset), not to --map-error or "
                 "--robustness")
    n_workers = max(1, min(2, os.cpu_count() or 1))
    chosen = parse_cases(a.cases) if a.cases else CASES
    if a.map_error is not None:
        import multiprocessing

        from fiducial_ins_ros.sim import profiles

        profiles.PROFILES["realistic"] = dataclasses.replace(profiles.REALISTIC,
                                                             map_error_sigma=a.map_error)
        # forked workers see the replaced profile; spawned ones would not: then one process
        forked = multiprocessing.get_start_method() == "fork"
        print(profile_table("realistic", a.runs, n_workers if forked else 1, off_params(1.0),
                            chosen, a.settle)[0])
    elif a.robustness:
        print(robustness(a.runs, chosen, n_workers))
    elif a.noise_factor is not None or a.camera_delay or a.adapt or a.estimate_time_offset \
            or extra:
        chosen = [StudyCase(c.trajectory, c.camera_rate, c.map_name, a.camera_delay)
                  for c in chosen]
        print(profile_table("realistic", a.runs, n_workers,
                            {**off_params(a.noise_factor or 1.0, a.adapt, a.estimate_time_offset),
                             **extra}, chosen, a.settle)[0])
    elif a.settle != SETTLE_S:
        print(profile_table("realistic", a.runs, n_workers, off_params(1.0), chosen, a.settle)[0])
    else:
        print(main(a.runs))
