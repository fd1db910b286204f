"""Evaluation benchmark: the Monte-Carlo study (EKF vs tag-only, IMU-only and the RTS smoother)
and the evaluation chain on a rendered-image bag.

Run: ``make bench`` (all benchmarks) or ``.venv/bin/python bench/bench_eval.py``. The study uses
a modest N so that it finishes in a few minutes; ``fiducial_ins study --runs 20`` reproduces it
with more runs (same seeds first, so the first five of those are these).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.eval.report import evaluate_bag, metrics_table  # noqa: E402
from fiducial_ins_ros.eval.study import baselines_table, run_study, study_table  # noqa: E402

RUNS = 5
DURATION_S = 30.0
SETTLE_S = 1.0


def study_section() -> str:
    workers = max(1, min(2, os.cpu_count() or 1))
    summaries, wall = run_study(runs=RUNS, duration=DURATION_S, settle_s=SETTLE_S, workers=workers)
    note = (f"{RUNS} seeded runs of {DURATION_S:g} s per case (seeds 0..{RUNS - 1}), signal-level "
            f"markers, mean ± standard deviation over runs, errors scored after {SETTLE_S:g} s for "
            f"every estimator; {wall:.0f} s on {workers} processes. Reproduce with more runs: "
            f"`fiducial_ins study --runs 20` (add `--workers 2`).\n\n"
            "EKF and RTS smoother: at every IMU sample (200 Hz). Tag-only (per-frame marker pose, "
            "no IMU: what apriltag_ros plus a pose solver gives): **at the camera rate only**, "
            "on the frames with >= 3 non-collinear markers (the 'frames solved' column); on the "
            "sparse map it mostly has no answer at all. IMU-only: dead reckoning from the true "
            "initial state. The EKF starts from x0 ~ N(x_true, P0) with its configured P0.\n\n")
    return (note + study_table(summaries)
            + "\n\nPosition-RMSE ratios per run, mean ± standard deviation (target EKF / tag-only "
              "<= 0.5; EKF / smoother >= 1 is the price of being causal):\n\n"
            + baselines_table(summaries))


def chain_section() -> str:
    """`fiducial_ins simulate` (rendered images) -> `run` -> `eval`, 10 s figure-eight."""
    from fiducial_ins_ros.cli import main as cli

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        sim, out = str(Path(d) / "sim.mcap"), str(Path(d) / "out.mcap")
        if cli(["simulate", "--duration", "10", "--out", sim, "--quiet"]) != 0 or \
                cli(["run", sim, "--out", out, "--quiet"]) != 0:
            return "simulate/run failed: see the log above"
        took = time.perf_counter() - t0
        ev = evaluate_bag(out)
    return (f"`fiducial_ins simulate --duration 10` (rendered images, figure-eight, 30 Hz camera) "
            f"-> `fiducial_ins run` -> `fiducial_ins eval` ({took:.0f} s for simulate + run):\n\n"
            + metrics_table(ev))


def main() -> str:
    return ("### Monte-Carlo study and baselines\n\n" + study_section()
            + "\n\n### Full chain on rendered images (`fiducial_ins eval`)\n\n" + chain_section())


if __name__ == "__main__":
    print(main())
