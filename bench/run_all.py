"""``make bench``: run every benchmark, print its tables and write them to BENCHMARKS.md.

Each benchmark module in this folder has ``main() -> str`` returning markdown. Timings are
medians from one run on a shared machine: compare ratios measured side by side, not absolute
numbers across runs. ``--only core,vision`` runs a subset.
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

BENCHES = [
    ("core", "bench_core", "Filter core"),
    ("vision", "bench_vision", "Vision: detection and measurement"),
    ("node", "bench_node", "ROS node over DDS and offline run"),
    ("eval", "bench_eval", "Evaluation: Monte-Carlo study and baselines"),
    ("profiles", "bench_profiles", "Sensor profiles: realistic and ideal, default parameters"),
    ("soak", "bench_soak", "Soak: 10 minutes over DDS"),
    ("tune", "bench_tune", "Tuning on a bag: `fiducial_ins tune`"),
]


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    libs = []
    for name in ("numpy", "scipy", "opencv-python-headless", "ros-jazzy-rclpy", "rosbags", "mcap",
                 "filterpy", "pupil-apriltags", "evo"):
        try:
            libs.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return (f"- Date: {dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}\n"
            f"- Machine: {cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}\n"
            f"- Python {platform.python_version()}; {', '.join(libs)}\n")


def run_isolated(module: str) -> tuple[str, bool]:
    """``module.main()`` in a fresh interpreter: one benchmark's heap, threads and GC pauses must
    not leak into the next one's timings (the DDS benchmarks' listener runs in that process)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "table.md"
        code = (f"import sys; sys.path[:0] = [{str(HERE)!r}, {str(ROOT)!r}]; "
                f"import {module}; open({str(out)!r}, 'w').write({module}.main())")
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT)
        if r.returncode == 0 and out.exists():
            return out.read_text(), True
        # one broken benchmark must not hide the others' tables
        return f"**failed** (exit status {r.returncode}; its output is above in the log)", False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", help="comma-separated subset of: " + ", ".join(k for k, _, _ in BENCHES))
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    sections = ["# Benchmarks\n", "Written by `make bench` (`bench/run_all.py`); every table below "
                "comes from one run of it.\n", machine()]
    failed = 0
    for key, module, title in BENCHES:
        if only and key not in only:
            continue
        if not (HERE / f"{module}.py").exists():
            continue
        print(f"== {title} ({module}) ...", flush=True)
        t0 = time.perf_counter()
        text, ok = run_isolated(module)
        failed += not ok
        took = time.perf_counter() - t0
        section = f"## {title}\n\n{text}\n\n_({module}: {took:.0f} s)_\n"
        print(section, flush=True)
        sections.append(section)
    Path(args.out).write_text("\n".join(sections))
    print(f"wrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
