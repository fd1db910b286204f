"""``make demo`` / ``fiducial_ins demo``: sim_node and estimator_node as two processes over DDS on
localhost, then the accuracy against the ground truth, the rates, the markers used, and a PNG.

The demo process itself joins the same domain with a recorder node (odometry, ground truth,
diagnostics). DDS stays on this machine: discovery is limited to localhost here and in the two
children, and the domain id is the caller's ``ROS_DOMAIN_ID`` (the Makefile gives each run its
own) or one drawn in 10..89.
"""
from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .core.rotations import matrix_from_quat

__all__ = ["run_demo", "Recorder", "summarize"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(random.randrange(10, 90)))
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    return env


class Recorder:
    """An in-process node keeping /fiducial_ins/odom, /ground_truth/odom and /diagnostics."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from .ros.conversions import odometry_to_record

        self._rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("demo_recorder", context=self.ctx)
        self.est: list = []
        self.truth: list = []
        self.diag: list = []
        q = QoSProfile(depth=20000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Odometry, "/fiducial_ins/odom",
                                      lambda m: self.est.append(odometry_to_record(m)), q)
        self.node.create_subscription(Odometry, "/ground_truth/odom",
                                      lambda m: self.truth.append(odometry_to_record(m)), q)
        self.node.create_subscription(DiagnosticArray, "/diagnostics",
                                      lambda m: self.diag.append(m.status[0]), 10)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def wait_for_publisher(self, topic: str, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while self.node.count_publishers(topic) == 0:
            if time.monotonic() > t_end:
                return False
            time.sleep(0.1)
        time.sleep(1.0)
        return True

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


def _rotation_angle(q_a: np.ndarray, q_b: np.ndarray) -> float:
    R = matrix_from_quat(q_a).T @ matrix_from_quat(q_b)
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def summarize(est: list, truth: list) -> dict[str, Any]:
    """Position / attitude errors of the estimates at the ground-truth stamps."""
    by = {r.stamp_ns: r for r in truth}
    pairs = [(e, by[e.stamp_ns]) for e in est if e.stamp_ns in by]
    if not pairs:
        return {"n": 0}
    t = np.array([e.stamp_ns for e, _ in pairs]) * 1e-9
    err = np.array([e.r_G - g.r_G for e, g in pairs])
    sig = np.array([np.sqrt(np.clip(np.diag(e.pose_cov)[:3], 0, None)) for e, _ in pairs])
    ang = np.array([_rotation_angle(e.quat_xyzw, g.quat_xyzw) for e, g in pairs])
    return {"n": len(pairs), "t": t, "err": err, "sigma": sig, "att_err": ang,
            "est_xy": np.array([e.r_G[:2] for e, _ in pairs]),
            "truth_xy": np.array([g.r_G[:2] for g in truth]),
            "pos_rmse": float(np.sqrt((err ** 2).sum(1).mean())),
            "att_rmse_deg": float(np.degrees(np.sqrt((ang ** 2).mean()))),
            "within_3sigma": float(np.mean(np.abs(err) <= 3 * sig))}


def plot(s: dict[str, Any], png: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(13, 5.5))
    ax[0].plot(s["truth_xy"][:, 0], s["truth_xy"][:, 1], "k-", lw=2.5, alpha=0.4, label="ground truth")
    ax[0].plot(s["est_xy"][:, 0], s["est_xy"][:, 1], "C0-", lw=1.0, label="estimate")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x [m]")
    ax[0].set_ylabel("y [m]")
    ax[0].set_title("top view")
    ax[0].legend()
    t = s["t"] - s["t"][0]
    for k, name in enumerate("xyz"):
        ax[1].plot(t, 1000 * s["err"][:, k], f"C{k}-", lw=0.8, label=f"{name} error")
        ax[1].fill_between(t, -3000 * s["sigma"][:, k], 3000 * s["sigma"][:, k], color=f"C{k}",
                           alpha=0.12, label=f"{name} 3-sigma")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylabel("position error [mm]")
    ax[1].set_title(f"position RMSE {1000 * s['pos_rmse']:.1f} mm, attitude RMSE "
                    f"{s['att_rmse_deg']:.3f} deg")
    lim = 3000 * np.percentile(s["sigma"], 99)
    ax[1].set_ylim(-max(lim, 5.0), max(lim, 5.0))
    ax[1].legend(ncol=2, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def run_demo(scenario: str = "figure8", duration: float = 60.0, rate: float = 1.0,
             png: str = "demo.png", params: str | None = None) -> int:
    """Run the demo; prints a summary and returns the exit status."""
    env = _env()
    print(f"demo: {scenario}, {duration:.0f} s at {rate}x real time, DDS domain "
          f"{env['ROS_DOMAIN_ID']} on localhost", flush=True)
    logs = Path(png).resolve().parent
    est_args = [sys.executable, "-m", "fiducial_ins_ros.ros.estimator_node", "--ros-args",
                "-p", "use_sim_time:=true"]
    if params:
        est_args += ["--params-file", params]
    sim_args = [sys.executable, "-m", "fiducial_ins_ros.ros.sim_node", "--ros-args",
                "-p", f"scenario:={scenario}", "-p", f"duration:={duration}", "-p", f"rate:={rate}",
                "-p", "wait_for_subscribers:=1"]
    rec = Recorder()
    est_log = open(logs / "demo_estimator.log", "wb")
    sim_log = open(logs / "demo_sim.log", "wb")
    est = subprocess.Popen(est_args, env=env, stdout=est_log, stderr=subprocess.STDOUT)
    sim = None
    try:
        if not rec.wait_for_publisher("/fiducial_ins/odom"):
            print("demo: estimator_node did not come up; see demo_estimator.log", file=sys.stderr)
            return 1
        t0 = time.monotonic()
        sim = subprocess.Popen(sim_args, env=env, stdout=sim_log, stderr=subprocess.STDOUT)
        code = sim.wait(timeout=duration / rate + 120)
        time.sleep(1.5)           # the last odometry and one more /diagnostics
        wall = time.monotonic() - t0
        if code != 0:
            print(f"demo: sim_node exited with {code}; see demo_sim.log", file=sys.stderr)
            return 1
    finally:
        if sim is not None and sim.poll() is None:
            sim.terminate()
        import signal

        est.send_signal(signal.SIGINT)
        try:
            est.wait(10)
        except subprocess.TimeoutExpired:
            est.kill()
        rec.close()
    s = summarize(rec.est, rec.truth)
    if s["n"] == 0:
        print("demo: no odometry matched the ground truth; see demo_estimator.log", file=sys.stderr)
        return 1
    diag = {kv.key: kv.value for kv in rec.diag[-1].values} if rec.diag else {}
    n_truth = len(rec.truth)
    print(f"odometry: {len(rec.est)} messages for {n_truth} IMU samples "
          f"({len(rec.est) / max(duration, 1e-9):.1f} Hz of sim time; {wall:.1f} s wall incl. start-up "
          f"for {duration:.0f} s)")
    print(f"position RMSE {1000 * s['pos_rmse']:.1f} mm, attitude RMSE {s['att_rmse_deg']:.3f} deg, "
          f"{100 * s['within_3sigma']:.1f} % of axis errors within 3 sigma")
    keys = ("images_received", "images_processed", "image_dropped_busy", "markers_seen",
            "markers_measured", "markers_accepted", "filter.marker_gated", "frames_rolled_back",
            "rollback_ms.mean", "detect_ms.mean", "imu_callback_us.p50", "imu_callback_us.p99")
    print("estimator: " + ", ".join(f"{k} {diag[k]}" for k in keys if k in diag))
    if "images_processed" in diag and int(diag["images_processed"]):
        print(f"markers used per image: {int(diag['markers_accepted']) / int(diag['images_processed']):.1f}")
    plot(s, png, f"fiducial_ins demo: {scenario}, sim_node + estimator_node over DDS")
    print(f"wrote {png}")
    return 0
