"""The estimator node over DDS at 1 kHz IMU + 30 Hz 640x480 images, and ``fiducial_ins run`` speed.

DDS part: a publisher process (this file with ``--publish``) sends a simulated figure8 stream,
IMU at 1 kHz and rendered mono8 images with camera_info at 30 Hz, stamped with the wall clock
(CLOCK_REALTIME) as a driver would, from two DDS participants (an IMU driver and a camera
driver; see :func:`publish` for why that matters). estimator_node runs in its own process (executor as given).
This process subscribes /fiducial_ins/odom and /diagnostics and measures:

* IMU messages dropped: IMU stamps sent after the estimator's first odometry that never came
  back as an odometry stamp (target 0);
* latency IMU stamp -> odometry publish, p50 / p99 (targets < 1 ms / < 5 ms), as the node
  measures it over every sample (its /diagnostics ``stamp_to_publish_ms.run_*``: a histogram
  since start; both clocks are this machine's CLOCK_REALTIME); and, as an upper bound,
  IMU stamp -> odometry received here, in another process (two DDS hops plus this process'
  scheduling); the node's split of the first (transport, wake-up, callback) is reported too;
* where a tail sits in time: the node's p99 over its first 10 s (start-up) and after (steady
  state), and its p99 and maximum per one-second window (``stamp_to_publish_ms.window_*``, one
  window per /diagnostics message), in each of ``--repeats`` (3) DDS runs;
* CPU share of the estimator process and of its detection worker process over the window
  (/proc/PID/stat), in % of one core;
* the cost of applying images at their own stamp: roll-back + IMU replay, from its diagnostics,
  and its share of one core (30 images a second).

This process receives odometry in a thread of its own that waits on that subscription alone and
stamps each message as it is taken (as the estimator's IMU thread does), so that its own executor
adds nothing to the measured latency.

Offline part: ``fiducial_ins run`` over the default simulated bag (``fiducial_ins simulate``:
figure8, 60 s, 200 Hz IMU, 30 Hz rendered 640x480 images), as a multiple of real time (target
>= 40x, issue 13; 20x before it): three fresh ``fiducial_ins run`` commands, as a user types
them (the speed the command prints, timed from the call of run_bag, so the detection workers'
start and the filter's construction are in it; and the whole command's wall time, interpreter
start and imports included); then one run in this process for the CPU seconds of the main process (bag read and
decode, filter, odometry, bag write) and of the detection workers per second of bag.

DDS stays on localhost with a domain id of its own (ROS_DOMAIN_ID from the caller, else drawn).
"""
from __future__ import annotations

import argparse
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

IMU_RATE = 1000.0
CAM_RATE = 30.0
FIGURE8_PERIOD_S = 16.0


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


# ---- the publisher process ------------------------------------------------------------------------
def publish(duration: float, stamps_file: str) -> None:
    """Publish IMU (1 kHz) + images (30 Hz) stamped with the wall clock; write the IMU stamps."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, Imu

    from fiducial_ins_ros.core.config import EstimatorConfig
    from fiducial_ins_ros.core.rotations import euler_to_D
    from fiducial_ins_ros.pipeline import package_config_file
    from fiducial_ins_ros.ros import conversions as cv
    from fiducial_ins_ros.sim.imu import simulate_imu
    from fiducial_ins_ros.sim.render import FloorRenderer, camera_pose_from_body
    from fiducial_ins_ros.sim.trajectory import make_trajectory
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.markers import MarkerMap

    est = EstimatorConfig.default()
    traj = make_trajectory("figure8")
    imu = simulate_imu(traj, duration, IMU_RATE, seed=3, D_BI=est.D_BI)
    cam = CameraModel.from_fov()
    renderer = FloorRenderer(MarkerMap.load(package_config_file("markers.yaml")), cam, seed=5)
    t_cam = 0.25e-3 + np.arange(int(duration * CAM_RATE)) / CAM_RATE
    images = []
    # the figure8 repeats every 16 s (480 frames): longer runs (the soak) reuse those images
    for k, tr in enumerate(traj.sample_many(t_cam[:int(FIGURE8_PERIOD_S * CAM_RATE)])):
        D_CG, r = camera_pose_from_body(euler_to_D(tr.alpha), tr.r_G, est.D_CB, est.r_B_CB)
        images.append(renderer.render(D_CG, r, frame=k))
    # Two DDS participants, as an IMU driver and a camera driver would be: Fast DDS gives each
    # participant one shared-memory segment (512 KB by default) for everything it sends, and a
    # 307 KB image still held by a slow reader leaves too little room for the IMU samples sent
    # meanwhile, which are then lost before they leave the publisher (bursts of ~20 in a
    # 10-minute soak with one participant; none with an 8 MB segment or with two participants).
    rclpy.init()
    cam_ctx = rclpy.Context()
    rclpy.init(context=cam_ctx)
    node = rclpy.create_node("bench_imu_driver")
    cam_node = rclpy.create_node("bench_camera_driver", context=cam_ctx)
    q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    p_imu = node.create_publisher(Imu, "/imu/data", q)
    p_img = cam_node.create_publisher(Image, "/camera/image_raw", QoSProfile(depth=5))
    p_info = cam_node.create_publisher(CameraInfo, "/camera/camera_info", QoSProfile(depth=5))
    t_end = time.monotonic() + 30
    while (p_imu.get_subscription_count() == 0 or p_img.get_subscription_count() == 0) \
            and time.monotonic() < t_end:
        time.sleep(0.05)
    time.sleep(1.0)
    sent = []
    t0_wall_ns = time.time_ns()
    t0 = time.monotonic()
    j = 0
    for k in range(len(imu)):
        t = float(imu.t[k])
        while j < len(t_cam) and t_cam[j] <= t:
            due = t0 + t_cam[j]
            while time.monotonic() < due:
                time.sleep(max(0.0, min(due - time.monotonic(), 5e-4)))
            ns = time.time_ns()
            p_info.publish(cv.camera_model_to_info(cam, ns, "camera_optical"))
            p_img.publish(cv.mono_to_image(images[j % len(images)], ns, "camera_optical"))
            j += 1
        due = t0 + t
        while time.monotonic() < due:
            time.sleep(max(0.0, min(due - time.monotonic(), 5e-4)))
        ns = time.time_ns()
        p_imu.publish(cv.sample_to_imu(imu.accel[k], imu.gyro[k], ns, "imu_link"))
        sent.append(ns)
    Path(stamps_file).write_text("\n".join(map(str, sent)))
    _ = t0_wall_ns
    time.sleep(0.5)
    node.destroy_node()
    cam_node.destroy_node()
    rclpy.try_shutdown()
    rclpy.try_shutdown(context=cam_ctx)


# ---- measurement ---------------------------------------------------------------------------------
def _cpu_seconds(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _cpu_tree(pid: int) -> dict[int, float]:
    """CPU seconds of ``pid`` and of each of its children (the detection worker)."""
    out = {}
    for p in [pid, *_children(pid)]:
        try:
            out[p] = _cpu_seconds(p)
        except OSError:
            pass
    return out


def _odom_reader(node, got: list, stop: threading.Event) -> threading.Thread:
    """Take /fiducial_ins/odom in a thread waiting on it alone; (stamp, receipt time) each."""
    from nav_msgs.msg import Odometry
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.type_support import check_is_valid_msg_type

    check_is_valid_msg_type(Odometry)
    q = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    with node.handle:
        h = _rclpy.Subscription(node.handle, Odometry, "/fiducial_ins/odom", q.get_c_qos_profile())

    def loop() -> None:
        ws = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)
        while not stop.is_set():
            ws.clear_entities()
            ws.add_subscription(h)
            ws.wait(50_000_000)
            while True:
                r = h.take_message(Odometry, False)
                if r is None:
                    break
                now = time.time_ns()
                st = r[0].header.stamp
                got.append((st.sec * 1_000_000_000 + st.nanosec, now))
        h.destroy_when_not_in_use()

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return th


def bench_dds(duration: float = 15.0, executor: str = "single", monitor=None,
              raw: dict | None = None, node_params: tuple[str, ...] = ()) -> dict[str, float]:
    """The DDS run (module docstring). ``monitor(pid)`` is called about once a second while the
    stream runs (the soak samples the estimator's memory); ``raw`` receives the IMU stamps sent
    (``sent``, ns) and the odometry received (``odom``: stamp ns -> receive wall time ns)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    domain = int(os.environ.get("ROS_DOMAIN_ID") or random.randrange(10, 90))
    env = _env(domain)
    os.environ.update({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain)})
    tmp = Path(tempfile.mkdtemp(prefix="bench_node_"))
    rclpy.init()
    node = rclpy.create_node("bench_listener")
    got: list[tuple[int, int]] = []
    diag: list = []
    stop = threading.Event()
    reader = _odom_reader(node, got, stop)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.append(m.status[0]), 10)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.05) for _ in iter(stop.is_set, True)],
                          daemon=True)
    th.start()
    est = subprocess.Popen([sys.executable, "-m", "fiducial_ins_ros.ros.estimator_node", "--ros-args",
                            "-p", f"executor:={executor}", "-p", "diagnostics.period:=1.0",
                            *[a for p in node_params for a in ("-p", p)]],
                           env=env, stdout=open(tmp / "est.log", "wb"), stderr=subprocess.STDOUT)
    try:
        t_end = time.monotonic() + 30
        while node.count_publishers("/fiducial_ins/odom") == 0 and time.monotonic() < t_end:
            time.sleep(0.1)
        stamps_file = tmp / "sent.txt"
        pub = subprocess.Popen([sys.executable, __file__, "--publish", str(duration), str(stamps_file)],
                               env=env, stdout=open(tmp / "pub.log", "wb"), stderr=subprocess.STDOUT)
        # CPU over the steady part of the stream: from the first odometry to the end
        while not got and pub.poll() is None:
            time.sleep(0.01)
        cpu0, w0 = _cpu_tree(est.pid), time.monotonic()
        t_end = time.monotonic() + duration + 120
        while pub.poll() is None and time.monotonic() < t_end:
            if monitor is not None:
                monitor(est.pid)
            time.sleep(1.0)
        cpu1, w1 = _cpu_tree(est.pid), time.monotonic()
        time.sleep(1.5)
    finally:
        est.send_signal(2)
        try:
            est.wait(10)
        except subprocess.TimeoutExpired:
            est.kill()
        stop.set()
        th.join(2)
        reader.join(2)
        node.destroy_node()
        rclpy.try_shutdown()
    sent = np.array([int(x) for x in stamps_file.read_text().split()]) if stamps_file.exists() \
        else np.zeros(0, int)
    odom = dict(got)
    if raw is not None:
        raw.update(sent=sent, odom=odom,
                   diag=[{kv.key: kv.value for kv in st.values} for st in diag])
    if not odom:
        raise RuntimeError(f"no odometry received; see {tmp}/est.log")
    first = min(odom)
    expected = sent[sent >= first]
    dropped = int(sum(1 for s in expected if s not in odom))
    lat = np.array([(odom[s] - s) * 1e-6 for s in expected if s in odom])
    d = {kv.key: kv.value for kv in diag[-1].values} if diag else {}
    f = lambda k: float(d.get(k, "nan"))  # noqa: E731
    timeline = latency_windows(diag)
    span = max(w1 - w0, 1e-9)
    node_cpu = 100.0 * (cpu1.get(est.pid, 0.0) - cpu0.get(est.pid, 0.0)) / span
    worker_cpu = 100.0 * sum(c - cpu0.get(p, 0.0) for p, c in cpu1.items() if p != est.pid) / span
    return {"imu_sent": float(len(expected)), "dropped": float(dropped),
            "lat_p50_ms": float(np.percentile(lat, 50)), "lat_p99_ms": float(np.percentile(lat, 99)),
            "lat_max_ms": float(lat.max()),
            "cb_p50_us": f("imu_callback_us.p50"), "cb_p99_us": f("imu_callback_us.p99"),
            "pub_p50_ms": f("stamp_to_publish_ms.run_p50"), "pub_p99_ms": f("stamp_to_publish_ms.run_p99"),
            "pub_count": f("stamp_to_publish_ms.run_count"),
            "startup_p99_ms": f("stamp_to_publish_ms.startup_p99"),
            "steady_p99_ms": f("stamp_to_publish_ms.steady_p99"),
            "steady_count": f("stamp_to_publish_ms.steady_count"),
            "windows": float(len(timeline)),
            "worst_window_p99_ms": max((w[1] for w in timeline), default=math.nan),
            "worst_window_at_s": max(timeline, key=lambda w: w[1])[0] if timeline else math.nan,
            "worst_window_max_ms": max((w[2] for w in timeline), default=math.nan),
            "windows_p99_over_2ms": float(sum(w[1] > 2.0 for w in timeline)),
            "windows_over_2ms_at_s": " ".join(f"{w[0]:.0f}" for w in timeline if w[1] > 2.0)[:80],
            "transport_p99_ms": f("imu_transport_ms.p99"), "wakeup_p99_ms": f("imu_wakeup_ms.p99"),
            "lost_before_take": f("imu_lost_before_take") if "imu_lost_before_take" in d else 0.0,
            "cpu_pct": node_cpu, "worker_cpu_pct": worker_cpu,
            "image_dropped_busy": f("image_dropped_busy") if "image_dropped_busy" in d else 0.0,
            "detector_restarts": f("detector_worker_restarts") if "detector_worker_restarts" in d
            else 0.0,
            "rollback_mean_ms": f("rollback_ms.mean"), "rollback_p99_ms": f("rollback_ms.p99"),
            "update_mean_ms": f("update_ms.mean"), "frames_rolled_back": f("frames_rolled_back"),
            "images_processed": f("images_processed"),
            "node_imu_received": f("imu_received"), "node_states_out": f("states_out"),
            "all_sent": float(len(sent)), "odom_received": float(len(odom)),
            "detect_mean_ms": f("detect_ms.mean"), "replayed": f("replayed_imu_steps")}


def latency_windows(statuses) -> list[tuple[float, float, float]]:
    """``(end [s since the node's first odometry], p99, max [ms])`` of each about-one-second
    window the node's /diagnostics closed (``stamp_to_publish_ms.window_*``), in order."""
    out = []
    for st in statuses:
        d = {kv.key: kv.value for kv in st.values}
        if "stamp_to_publish_ms.window_p99" in d:
            out.append((float(d["stamp_to_publish_ms.window_end_s"]),
                        float(d["stamp_to_publish_ms.window_p99"]),
                        float(d["stamp_to_publish_ms.window_max"])))
    return out


def bench_run(duration: float = 60.0, commands: int = 3) -> dict[str, float]:
    """``fiducial_ins run`` over the default bag (``fiducial_ins simulate``: figure8, 60 s):
    ``commands`` times as a user runs it (a fresh ``fiducial_ins run`` process each: the speed
    it prints, timed from the call of run_bag, and the whole command's wall time, interpreter
    start and imports included; medians), then once in this process for the CPU split between
    the main process and the detection workers."""
    import re
    import resource
    import statistics

    from fiducial_ins_ros.cli import main as cli

    tmp = Path(tempfile.mkdtemp(prefix="bench_run_"))
    try:
        bag, out = tmp / "sim.mcap", tmp / "out.mcap"
        cli(["simulate", "--duration", str(duration), "--out", str(bag), "--quiet"])
        # the bag was just written: let the kernel write it out first, or the first command
        # shares the machine with the write-back of 568 MB (it measured 18x where the others
        # gave 22-24x)
        os.sync()
        printed, whole = [], []
        for _ in range(commands):
            out.unlink(missing_ok=True)
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-m", "fiducial_ins_ros.cli", "run", str(bag),
                                  "--out", str(out), "--quiet"], capture_output=True, text=True,
                                 check=True)
            whole.append(time.perf_counter() - t0)
            m = re.search(r"in ([0-9.]+) s \(([0-9.]+)x real time\)", res.stdout + res.stderr)
            if m is None:
                raise RuntimeError("fiducial_ins run printed no speed: "
                                   f"{res.stdout!r} {res.stderr!r}")
            printed.append(float(m.group(2)))
        from fiducial_ins_ros.offline import run_bag

        out.unlink(missing_ok=True)
        c0 = resource.getrusage(resource.RUSAGE_SELF)
        k0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        s = run_bag(bag, out, progress=False)
        c1 = resource.getrusage(resource.RUSAGE_SELF)
        k1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        main_cpu = c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime
        worker_cpu = k1.ru_utime + k1.ru_stime - k0.ru_utime - k0.ru_stime
        whole_s = statistics.median(whole)
        return {"duration_s": s.bag_duration_s, "commands": float(commands),
                "speed": statistics.median(printed), "speed_min": min(printed),
                "speed_max": max(printed), "whole_s": whole_s,
                "whole_speed": s.bag_duration_s / whole_s,
                "inproc_speed": s.speed, "inproc_wall_s": s.wall_s,
                "bag_mb": bag.stat().st_size / 1e6, "images": float(s.images),
                "main_cpu_per_s": main_cpu / s.bag_duration_s,
                "worker_cpu_per_s": worker_cpu / s.bag_duration_s,
                "worker_ms_per_image": 1e3 * worker_cpu / max(s.images, 1)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)     # 0.6 GB of bags


def main(duration: float = 15.0, run_duration: float = 60.0, executor: str = "single",
         repeats: int = 3, node_params: tuple[str, ...] = (), offline: bool = True) -> str:
    runs = [bench_dds(duration, executor, node_params=node_params) for _ in range(repeats)]
    r = runs[-1]
    o = bench_run(run_duration) if offline else None
    each = lambda fmt, key: " / ".join(fmt.format(x[key]) for x in runs)  # noqa: E731
    rows = [
        "| measure | value | target |", "| --- | --- | --- |",
        f"| estimator_node parameters given | {', '.join(node_params) or 'none (defaults)'} | |",
        f"| {repeats} DDS runs of {duration:.0f} s each: IMU messages dropped | {each('{:.0f}', 'dropped')} | 0 each |",
        f"| in-node latency IMU stamp -> odometry publish, p99 over the whole run (start-up included), each run | {each('{:.2f}', 'pub_p99_ms')} ms | < 5 ms each |",
        f"| the same in the first 10 s after the first odometry (start-up), each run | {each('{:.2f}', 'startup_p99_ms')} ms | |",
        f"| the same after it (steady state), each run | {each('{:.2f}', 'steady_p99_ms')} ms | < 2 ms each |",
        "| worst one-second window p99 (at s after the first odometry) / its max, each run | " + " / ".join(f"{x['worst_window_p99_ms']:.2f} ({x['worst_window_at_s']:.0f} s), max {x['worst_window_max_ms']:.1f}" for x in runs) + " ms | |",
        f"| one-second windows with p99 > 2 ms (of about {r['windows']:.0f}), each run; when (last run, s) | {each('{:.0f}', 'windows_p99_over_2ms')}; {r['windows_over_2ms_at_s'] or '-'} | |",
        "| **the last run in detail** | | |",
        f"| IMU messages dropped (of {r['imu_sent']:.0f} at 1 kHz) | {r['dropped']:.0f} | 0 |",
        f"| latency IMU stamp -> odometry publish (in the node, all {r['pub_count']:.0f} samples), p50 | {r['pub_p50_ms']:.2f} ms | < 1 ms |",
        f"| latency IMU stamp -> odometry publish (in the node), p99 | {r['pub_p99_ms']:.2f} ms | < 5 ms |",
        f"| latency IMU stamp -> odometry received by a subscriber in another process, p50 / p99 / max | {r['lat_p50_ms']:.2f} / {r['lat_p99_ms']:.2f} / {r['lat_max_ms']:.1f} ms | |",
        f"| of which publisher -> node transport / IMU thread wake-up / node callback, p99 (last 5000) | {r['transport_p99_ms']:.2f} / {r['wakeup_p99_ms']:.2f} ms / {r['cb_p99_us']:.0f} us | |",
        f"| node IMU callback (receive -> publish) p50 | {r['cb_p50_us']:.0f} us | |",
        f"| IMU messages lost before the node took them (gaps in publication sequence numbers, node's count) | {r['lost_before_take']:.0f} | 0 |",
        f"| estimator CPU: node process + detection worker (one core = 100 %) | {r['cpu_pct']:.0f} % + {r['worker_cpu_pct']:.0f} % | |",
        f"| images processed / dropped (detector busy) | {r['images_processed']:.0f} / {r['image_dropped_busy']:.0f} | |",
        f"| detection + measurement per image, mean | {r['detect_mean_ms']:.1f} ms | |",
        f"| image applied at its stamp: roll-back + replay, mean / p99 | {r['rollback_mean_ms']:.2f} / {r['rollback_p99_ms']:.2f} ms | |",
        f"| roll-back + replay CPU share (30 images/s x mean) | {3.0 * r['rollback_mean_ms']:.1f} % | |",
        f"| detection worker restarts | {r['detector_restarts']:.0f} | 0 |",
        f"| image applied without roll-back, mean | {r['update_mean_ms']:.2f} ms | |",
        f"| frames rolled back / IMU steps replayed | {r['frames_rolled_back']:.0f} / {r['replayed']:.0f} | |",
    ]
    if o is not None:
        rows += [
            f"| `fiducial_ins run` over {o['duration_s']:.0f} s (200 Hz IMU, 30 Hz 640x480, {o['bag_mb']:.0f} MB): the speed it prints, median of {o['commands']:.0f} fresh commands (min / max) | {o['speed']:.1f}x real time ({o['speed_min']:.1f} / {o['speed_max']:.1f}) | >= 40x |",
            f"| the same commands' whole wall time, Python start and imports included, median | {o['whole_s']:.2f} s ({o['whole_speed']:.1f}x) | |",
            f"| one more run inside this benchmark's process (imports done), for the CPU split below | {o['inproc_speed']:.1f}x ({o['inproc_wall_s']:.2f} s) | |",
            f"| run: CPU per second of bag, main process (read, decode, filter, write) | {1e3 * o['main_cpu_per_s']:.0f} ms | |",
            f"| run: CPU per second of bag, detection workers ({o['worker_ms_per_image']:.1f} ms per image) | {1e3 * o['worker_cpu_per_s']:.0f} ms | |",
            f"| run: bound on {os.cpu_count()} cores from that CPU alone | {os.cpu_count() / (o['main_cpu_per_s'] + o['worker_cpu_per_s']):.1f}x | |",
        ]
    return "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--publish", nargs=2, metavar=("DURATION", "STAMPS_FILE"))
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--executor", default="single")
    ap.add_argument("--repeats", type=int, default=3, help="DDS runs (default 3)")
    ap.add_argument("-p", dest="node_params", action="append", default=[], metavar="NAME:=VALUE",
                    help="an estimator_node parameter for the DDS runs (repeatable)")
    ap.add_argument("--no-run", action="store_true", help="the DDS runs only, no fiducial_ins run")
    a = ap.parse_args()
    if a.publish:
        publish(float(a.publish[0]), a.publish[1])
    else:
        print(main(a.duration, executor=a.executor, repeats=a.repeats,
                   node_params=tuple(a.node_params), offline=not a.no_run))
