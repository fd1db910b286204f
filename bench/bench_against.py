"""This tree side by side with an earlier commit: the filter's steps and ``fiducial_ins run``.

Issue 15's speed criterion ("bench_core predict and update and ``fiducial_ins run`` within 10 %
of before, measured side by side in one run with the old commit") as a script, so that any later
change can be held against any commit the same way::

    .venv/bin/python bench/bench_against.py 1056e5e            # a worktree of it in /tmp
    .venv/bin/python bench/bench_against.py 1056e5e --bag b60.mcap --rounds 3

It checks the commit out as a detached git worktree (kept for the next call), then alternates
the two trees, the old one first, in fresh processes of this venv's Python with ``PYTHONPATH``
set to each tree:

- **core steps**: each tree's own ``bench/bench_core.py`` helpers (``_started``, ``_frame``,
  ``_median_us``): 5000 predicts and 2500 measurement-(7) updates of 1, 4 and 16 markers from a
  converged prior, ``update.measurement: position`` where the tree has that parameter (the
  commit before issue 12 part 3 knows only (7)). Each tree's fastest of ``--rounds`` processes
  is compared (a step of a few microseconds is moved by the machine, not by the code, in all but
  the fastest run); the medians are printed too.
- **``fiducial_ins run``** on one bag (``--bag``, else a 60 s default bag made by this tree's
  ``fiducial_ins simulate`` in the cache folder): the real-time factor the command prints, one
  untimed run per tree first (numba's caches warm), then ``--rounds`` alternating runs; medians
  compared. Both trees run at their defaults and, where they have it, with
  ``update.measurement: position`` as well (the same measurement on both sides; a tree
  without the parameter measures (7) anyway).

Prints a markdown table with the ratios (this tree / old; under 1 is faster for the steps,
over 1 is faster for the run's real-time factor). Nothing here is asserted: the figures go to
BENCHMARKS.md by hand, with the date and the machine's load.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(tempfile.gettempdir()) / "fiducial_ins_bench_against"

# run inside each tree: its own bench_core helpers, timings as one JSON line
CORE_SNIPPET = r"""
import json, sys, dataclasses
import numpy as np
sys.path.insert(0, "bench")
import bench_core as b
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.measurements import ImuSample
cfg = EstimatorConfig.default()
if hasattr(cfg, "update_measurement"):
    cfg = dataclasses.replace(cfg, update_measurement="position")
ekf = b._started(cfg, converged=True)
out = {}
n = 5000
samples = [ImuSample(ekf.t + 0.005 * (k + 1), np.array([0.1, -0.2, 9.81]), np.zeros(3))
           for k in range(n)]
out["predict"] = b._median_us(lambda i: ekf.predict(samples[i]), n)
for q in (1, 4, 16):
    rng = np.random.default_rng(q)
    frames = [b._frame(ekf, q, rng) for _ in range(200)]
    x, P = ekf.x.copy(), ekf.P.copy()
    def reset():
        ekf.x[:] = x
        ekf.P[:] = P
    out[f"update{q}"] = b._median_us(lambda i: ekf.update(frames[i % 200]), 2500, setup=reset)
print(json.dumps(out))
"""

STEPS = (("predict", "predict, one IMU sample"), ("update1", "update (7), 1 marker"),
         ("update4", "update (7), 4 markers"), ("update16", "update (7), 16 markers"))


def _env(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID", "77"))
    env.pop("NUMBA_DISABLE_JIT", None)
    return env


def _worktree(rev: str) -> Path:
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", rev + "^{commit}"],
                         check=True, capture_output=True, text=True).stdout.strip()
    path = CACHE / sha[:12]
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        # a worktree whose folder a /tmp clean-up removed is still registered: forget it first
        subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], check=True,
                       capture_output=True)
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha],
                       check=True, capture_output=True)
    return path


def _core(tree: Path) -> dict:
    r = subprocess.run([sys.executable, "-c", CORE_SNIPPET], cwd=tree, env=_env(tree),
                       capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def _has_param(tree: Path, name: str) -> bool:
    return name in (tree / "fiducial_ins_ros" / "core" / "config.py").read_text()


def _run(tree: Path, bag: Path, params: Path | None) -> float:
    out = CACHE / f"out_{os.getpid()}.mcap"
    cmd = [sys.executable, "-m", "fiducial_ins_ros.cli", "run", str(bag), "--out", str(out),
           "--force", "--quiet"]
    if params is not None:
        cmd += ["--params", str(params)]
    r = subprocess.run(cmd, cwd=tree, env=_env(tree), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{tree}: fiducial_ins run failed:\n{r.stderr[-2000:]}")
    m = re.findall(r"([0-9.]+)x real time", r.stdout + r.stderr)
    if not m:
        raise RuntimeError(f"{tree}: no real-time factor in the output:\n{r.stdout[-2000:]}")
    return float(m[-1])


def _default_bag() -> Path:
    bag = CACHE / "default_60s.mcap"
    if not bag.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "fiducial_ins_ros.cli", "simulate", "--out",
                        str(bag)], cwd=ROOT, env=_env(ROOT), check=True, capture_output=True)
    return bag


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="the commit to compare with (a worktree of it is made)")
    ap.add_argument("--bag", type=Path, help="bag for fiducial_ins run (default: a 60 s one)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-run", action="store_true", help="core steps only")
    a = ap.parse_args(argv)
    old = _worktree(a.rev)
    trees = {"old": old, "new": ROOT}

    core = {k: [] for k in trees}
    for _ in range(max(a.rounds, 1) * 2):
        for k, tree in trees.items():
            core[k].append(_core(tree))
    print(f"## This tree side by side with {a.rev} (bench/bench_against.py)\n")
    print(f"Load average at the end: {os.getloadavg()[0]:.2f}.\n")
    print(f"| step | {a.rev} [us] | this tree [us] | ratio | medians of {len(core['old'])} "
          "processes |")
    print("|---|---:|---:|---:|---|")
    for key, label in STEPS:
        o = min(r[key] for r in core["old"])
        n = min(r[key] for r in core["new"])
        mo = statistics.median(r[key] for r in core["old"])
        mn = statistics.median(r[key] for r in core["new"])
        print(f"| {label} | {o:.2f} | {n:.2f} | {n / o:.2f} | {mo:.2f} / {mn:.2f} |")
    if a.no_run:
        return 0

    bag = a.bag or _default_bag()
    variants = [("old", old, None, f"{a.rev}, its defaults"),
                ("new", ROOT, None, "this tree, its defaults")]
    if _has_param(ROOT, "update.measurement"):     # the same work on both sides: (7)
        pos = CACHE / "position.yaml"
        pos.write_text("fiducial_ins:\n  ros__parameters:\n    update:\n      measurement: position\n")
        if _has_param(old, "update.measurement"):
            variants.append(("old", old, pos, f"{a.rev}, `update.measurement: position`"))
        variants.append(("new", ROOT, pos, "this tree, `update.measurement: position`"))
    for _, tree, params, _ in variants:     # untimed: caches warm
        _run(tree, bag, params)
    speeds = {label: [] for *_, label in variants}
    for _ in range(a.rounds):
        for _, tree, params, label in variants:
            speeds[label].append(_run(tree, bag, params))
    print(f"\n`fiducial_ins run {bag.name}`, {a.rounds} alternating fresh commands each:\n")
    print("| variant | runs | median | ratio |")
    print("|---|---|---:|---:|")
    base = statistics.median(speeds[variants[0][3]])
    for *_, label in variants:
        med = statistics.median(speeds[label])
        runs = " / ".join(f"{s:.1f}x" for s in speeds[label])
        print(f"| {label} | {runs} | {med:.1f}x | {med / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
