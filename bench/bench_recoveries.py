#!/usr/bin/env python3
"""Which seeded runs of a case recover, when, and from how far off: the realistic profile, the
defaults, signal-level runs of :class:`~fiducial_ins_ros.eval.study.StudyCase` (as the study
and ``bench_profiles.py`` run them). Prints one line per recovery: seed, time after the start,
the position error just before it and 0.1 s after, and the recovery's reason.

    .venv/bin/python bench/bench_recoveries.py hover sparse --runs 50

Used in session 11 to find the sparse hover's recoveries at the start (BENCHMARKS.md "The corner
noise before it is measured")."""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.core.fusion import FusionEstimator  # noqa: E402
from fiducial_ins_ros.core.state import POS  # noqa: E402
from fiducial_ins_ros.eval.study import StudyCase  # noqa: E402
from fiducial_ins_ros.sim.scenario import run_filter, simulate  # noqa: E402


def recoveries(case: StudyCase, seed: int, duration: float) -> tuple[int, list[str]]:
    """Seed ``seed`` of ``case``: the recovery count and one line per recovery."""
    run = simulate(case.scenario(seed, duration, "realistic", None))
    est = FusionEstimator(run.estimator)
    rec = run_filter(run, est)
    t0 = float(run.imu.t[0])
    lines = []
    for e in est.events:
        if e.kind != "recovery":
            continue
        k = int(np.searchsorted(rec.t, e.t))
        before = np.linalg.norm(rec.error[max(k - 1, 0), POS])
        after = np.linalg.norm(rec.error[min(k + 20, len(rec.t) - 1), POS])
        lines.append(f"seed {seed}: t = {e.t - t0:.2f} s, {1e3 * before:.1f} mm off before, "
                     f"{1e3 * after:.1f} mm 0.1 s after: {e.message}")
    return int(est.all_counters().get("recoveries", 0)), lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trajectory", choices=("hover", "figure8", "aggressive"))
    ap.add_argument("map", choices=("dense", "sparse"))
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    case = StudyCase(a.trajectory, 30.0, a.map)
    total = 0
    with ProcessPoolExecutor(a.workers) as pool:
        for n, lines in pool.map(recoveries, [case] * a.runs, range(a.runs),
                                 [a.duration] * a.runs):
            total += n
            for line in lines:
                print(line, flush=True)
    print(f"{case.label}: {total} recoveries in {a.runs} runs")


if __name__ == "__main__":
    main()
