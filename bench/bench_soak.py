"""Soak: the estimator node over DDS for 10 minutes at 1 kHz IMU + 30 Hz 640x480 images.

The run is bench_node's DDS benchmark (same publisher process, estimator process and listener,
:func:`bench_node.bench_dds`), made long; the figure-eight repeats every 16 s, so the publisher
renders one period of images and cycles them. Reported (issue 6 targets):

* IMU messages dropped: stamps sent after the first odometry that never came back as odometry
  (target 0);
* resident memory (VmRSS) of the estimator process, sampled once a second: growth from the end
  of the first minute (or window, see below) to the end (target < 20 MB), and from the first
  odometry (includes warm-up: caches, deques filling);
* latency IMU stamp -> odometry publish, p99, as the node measures it per minute of its wall
  clock (its /diagnostics ``stamp_to_publish_ms.minute_*``): its second minute (the first holds
  its start-up) against its last complete one (target: unchanged); and, as an upper bound,
  IMU stamp -> odometry received here, p99 in the first and the last minute of the stream.

``--minutes`` gives shorter runs; the first/last windows are then min(1 min, a third of the run).
DDS stays on localhost with a domain id of its own (bench_node's environment).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_node  # noqa: E402


def rss_mb(pid: int) -> float:
    """VmRSS of process ``pid`` [MB], from /proc (nan when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def soak(minutes: float = 10.0) -> dict[str, float]:
    duration = minutes * 60.0
    rss: list[tuple[float, float]] = []             # (wall ns, MB)
    raw: dict = {}
    r = bench_node.bench_dds(duration, monitor=lambda pid: rss.append((time.time_ns(), rss_mb(pid))),
                             raw=raw)
    sent = np.asarray(raw["sent"], np.int64)
    odom: dict[int, int] = raw["odom"]
    first = min(odom)
    sent = sent[sent >= first]
    window_ns = int(min(60.0, duration / 3.0) * 1e9)
    lat = np.array([(odom[s] - s) * 1e-6 if s in odom else np.nan for s in sent])

    def p99(mask: np.ndarray) -> float:
        v = lat[mask & np.isfinite(lat)]
        return float(np.percentile(v, 99)) if v.size else float("nan")
    early = sent < sent[0] + window_ns
    late = sent >= sent[-1] - window_ns
    t = np.array([a for a, _ in rss], np.int64)
    mb = np.array([b for _, b in rss])
    ok = np.isfinite(mb) & (t >= first)
    t, mb = t[ok], mb[ok]
    after_window = mb[t >= first + window_ns]
    # the node's own IMU stamp -> publish p99 per minute since it started (its diagnostics)
    node_min: dict[int, tuple[float, float]] = {}
    for d in raw.get("diag", []):
        if "stamp_to_publish_ms.minute_index" in d:
            node_min[int(float(d["stamp_to_publish_ms.minute_index"]))] = (
                float(d["stamp_to_publish_ms.minute_p99"]), float(d["stamp_to_publish_ms.minute_p50"]))
    node_first = node_min.get(2, (float("nan"),) * 2)    # minute 1 holds the start-up
    node_last = node_min[max(node_min)] if node_min else (float("nan"),) * 2
    # where the drops happened, and when: per-minute p99 and drop counts over the whole run
    minute = (sent - sent[0]) // int(60e9)
    per_min = [(int(m), p99(minute == m), int(np.sum(~np.isfinite(lat[minute == m]))))
               for m in np.unique(minute)]
    lost = sent[~np.isfinite(lat)]
    gaps = np.diff(lost) if lost.size > 1 else np.zeros(0)
    bursts = 1 + int(np.sum(gaps > 5e6)) if lost.size else 0
    return {"minutes": minutes, "window_s": window_ns * 1e-9, "imu_sent": r["imu_sent"],
            "dropped": r["dropped"], "p99_first": p99(early), "p99_last": p99(late),
            "p50_first": float(np.nanpercentile(lat[early], 50)),
            "p50_last": float(np.nanpercentile(lat[late], 50)),
            "rss_start": float(mb[0]), "rss_end": float(mb[-1]), "rss_max": float(mb.max()),
            "rss_growth_steady": float(mb[-1] - after_window[0]) if after_window.size else float("nan"),
            "rss_growth_total": float(mb[-1] - mb[0]), "cpu_pct": r["cpu_pct"],
            "images_processed": r["images_processed"], "image_dropped_busy": r["image_dropped_busy"],
            # all IMU sent (from the start) minus what the node counted as received: lost on the
            # way in; the node's published states minus odometry received here: lost on the way out
            "lost_in": r["all_sent"] - r["node_imu_received"],
            "lost_out": r["node_states_out"] - r["odom_received"],
            "lost_before_take": r["lost_before_take"],
            "node_p99_run": r["pub_p99_ms"], "node_p50_run": r["pub_p50_ms"],
            "bursts": bursts, "per_minute": per_min,
            "node_minutes": node_min, "node_first": node_first, "node_last": node_last}


def table(s: dict[str, float]) -> str:
    w = f"{s['window_s']:.0f} s"
    rows = [
        f"Soak over DDS: {s['minutes']:g} min at 1 kHz IMU + 30 Hz 640x480 images "
        f"(first/last windows of {w}).", "",
        "| measure | value | target |", "| --- | --- | --- |",
        f"| IMU messages dropped (of {s['imu_sent']:.0f}) | {s['dropped']:.0f} | 0 |",
        f"| estimator resident memory growth after the first {w} | "
        f"{s['rss_growth_steady']:+.1f} MB | < 20 MB |",
        f"| ... from the first odometry (incl. warm-up): {s['rss_start']:.0f} -> {s['rss_end']:.0f} MB "
        f"(max {s['rss_max']:.0f}) | {s['rss_growth_total']:+.1f} MB | |",
        f"| latency IMU stamp -> odometry publish in the node, p99, minute 2 of the node "
        f"(minute 1 holds its start) | {s['node_first'][0]:.2f} ms | |",
        f"| ... p99, last complete minute ({max(s['node_minutes']) if s['node_minutes'] else 0}) | "
        f"{s['node_last'][0]:.2f} ms | unchanged |",
        f"| latency IMU stamp -> odometry received by a subscriber in another process, p99, "
        f"first {w} | {s['p99_first']:.2f} ms | |",
        f"| ... p99, last {w} | {s['p99_last']:.2f} ms | |",
        f"| latency p50, first / last {w} | {s['p50_first']:.2f} / {s['p50_last']:.2f} ms | |",
        f"| estimator CPU (one core = 100 %) | {s['cpu_pct']:.0f} % | |",
        f"| images processed / dropped (detector busy) | {s['images_processed']:.0f} / "
        f"{s['image_dropped_busy']:.0f} | |",
        f"| drops: publisher -> node (sent - node's imu_received) / node -> listener "
        f"(node's states_out - odometry received) | {s['lost_in']:.0f} / {s['lost_out']:.0f} | |",
        f"| ... of which the node saw as gaps in the publication sequence numbers | "
        f"{s['lost_before_take']:.0f} | |",
        f"| drops in bursts (runs of lost stamps closer than 5 ms) | {s['bursts']} | |",
        f"| IMU stamp -> odometry publish in the node over the whole run, p50 / p99 | "
        f"{s['node_p50_run']:.2f} / {s['node_p99_run']:.2f} ms | |",
        "", "| minute of the stream | latency p99, received by the subscriber [ms] | node's stamp -> "
        "publish p99 in its minute [ms] | dropped |", "| ---: | ---: | ---: | ---: |",
        *[f"| {m + 1} | {v:.2f} | {s['node_minutes'].get(m + 1, (float('nan'),))[0]:.2f} | {n} |"
          for m, v, n in s["per_minute"]],
    ]
    return "\n".join(rows)


def main(minutes: float = 10.0) -> str:
    return table(soak(minutes))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(main(a.minutes))
