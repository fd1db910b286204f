"""The filter's Python cost per applied marker frame and per IMU sample, this tree against
another checkout of the package, side by side (issues 13 and 15).

Run: ``.venv/bin/python bench/bench_frame_cost.py OTHER_TREE [--repeats 3]``, e.g. with
``git worktree add /tmp/base 263a2f2`` as OTHER_TREE. Both trees run the same inputs in
alternating subprocesses (the machine is shared and noisy: the ratios of one run are what to
compare):

* realistic: the 30 s figure-eight, dense map, realistic profile, process-noise adaptation on
  (the issue's profile), simulated once by this tree and fed to each tree's
  ``sim.scenario.run_filter``; timed per applied frame: ``fusion.marker_update`` (corners) plus
  ``FaultPolicy.after_update`` (adaptation, recovery monitor), ``with_map_uncertainty``, the
  whole ``_apply_frame`` with its roll back and replay, and ``FilterHistory.step`` per sample;
* pinned: test/core/test_pinned_run.py's 20 s run (7 markers per image, each two IMU samples
  late), timed per ``add_markers``.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, pickle, sys, time
import numpy as np
from fiducial_ins_ros.core import fusion, policy
from fiducial_ins_ros.sim.scenario import run_filter
T = {k: [] for k in ("map", "upd", "after", "apply", "imu")}
def timed(fn, key):
    def w(*a, **k):
        t0 = time.perf_counter(); out = fn(*a, **k); T[key].append(time.perf_counter() - t0)
        return out
    return w
fusion.with_map_uncertainty = timed(fusion.with_map_uncertainty, "map")
fusion.marker_update = timed(fusion.marker_update, "upd")
policy.FaultPolicy.after_update = timed(policy.FaultPolicy.after_update, "after")
fusion.FusionEstimator._apply_frame = timed(fusion.FusionEstimator._apply_frame, "apply")
run = pickle.load(open(sys.argv[1], "rb"))
est = fusion.FusionEstimator(run.estimator)
est.history.step = timed(est.history.step, "imu")
run_filter(run, est)
med = {k: float(np.median(v) * 1e6) for k, v in T.items()}
med["frame"] = float(np.median(np.add(T["upd"], T["after"])) * 1e6)
sys.path.insert(0, sys.argv[2])
from test_pinned_run import run as pinned
pinned(1.0)
times = []
pinned(20.0, times)
med["pinned"] = float(np.median(times) * 1e6)
print(json.dumps(med))
"""

ROWS = [("frame", "applied frame, realistic run: corners update + policy"),
        ("map", "with_map_uncertainty, per frame"),
        ("apply", "_apply_frame incl. roll back and replay"),
        ("imu", "FilterHistory.step, per IMU sample"),
        ("pinned", "add_markers, pinned run, 7 markers, 2 samples late")]


def _realistic_run(path: Path) -> None:
    from fiducial_ins_ros.eval.study import StudyCase
    from fiducial_ins_ros.sim.scenario import simulate

    case = StudyCase("figure8", 30.0, "dense").scenario(0, 30.0, "realistic",
                                                         {"adapt.process_noise": True})
    with open(path, "wb") as f:
        pickle.dump(simulate(case), f)


def _measure(tree: Path, run_file: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", CHILD, str(run_file), str(HERE / "test" / "core")],
                         cwd=tree, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("other", type=Path, help="another checkout of the package (the 'before')")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    sys.path.insert(0, str(HERE))
    with tempfile.TemporaryDirectory() as tmp:
        run_file = Path(tmp) / "run.pkl"
        _realistic_run(run_file)
        got: dict[str, list[dict]] = {"other": [], "this": []}
        for _ in range(a.repeats):                  # alternating, so that load hits both alike
            got["other"].append(_measure(a.other.resolve(), run_file))
            got["this"].append(_measure(HERE, run_file))
    out = [f"| median [us] | {a.other} | this tree | ratio |", "|---|---:|---:|---:|"]
    for key, name in ROWS:
        before = float(np.median([g[key] for g in got["other"]]))
        after = float(np.median([g[key] for g in got["this"]]))
        out.append(f"| {name} | {before:.0f} | {after:.0f} | {before / after:.2f}x |")
    out.append(f"\nMedian over {a.repeats} alternating runs of each tree's per-call medians.")
    return "\n".join(out)


if __name__ == "__main__":
    print(main())
