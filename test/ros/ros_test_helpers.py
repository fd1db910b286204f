"""Helpers for tests that start nodes: a domain id of its own per test, localhost discovery, and
an in-process probe node that records what the nodes publish.

Ids come from a per-session random base plus a counter, within 10..89 (above ~101 Fast DDS ports
reach the ephemeral range), and within a share of that range per pytest-xdist worker. Subprocess environments are set explicitly, never inherited by chance.
"""
from __future__ import annotations

import itertools
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_BASE = random.Random(os.getpid() ^ int.from_bytes(os.urandom(4), "little")).randrange(80)
_COUNTER = itertools.count()


def worker_domain_range() -> range:
    """The domain ids this test process may use: all of 10..89, or under pytest-xdist (``make
    test`` runs two workers) a share of them of its own, so that two workers never meet."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if not worker.startswith("gw") or n <= 1:
        return range(10, 90)
    span = 80 // n
    k = int(worker[2:]) % n
    return range(10 + k * span, 10 + (k + 1) * span)


def next_domain_id() -> int:
    ids = worker_domain_range()
    return ids[(_BASE + next(_COUNTER) * 7) % len(ids)]


def node_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def start_node(module: str, args: list[str], domain: int, log: Path) -> subprocess.Popen:
    """``python -m module --ros-args ...`` in its own process group, output to ``log``."""
    f = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args", *args], env=node_env(domain),
                            stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(p: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT, then SIGKILL after ``timeout``; returns the exit status."""
    import signal

    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(5)
    return p.returncode


class Probe:
    """An in-process node recording odometry, ground truth, diagnostics and /clock."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("probe", context=self.ctx)
        self.odom: list = []
        self.truth: list = []
        self.diag: list = []
        self.clock = 0
        self.lock = threading.Lock()
        q = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Odometry, "/fiducial_ins/odom", self._on(self.odom), q)
        self.node.create_subscription(Odometry, "/ground_truth/odom", self._on(self.truth), q)
        self.node.create_subscription(DiagnosticArray, "/diagnostics",
                                      lambda m: self.diag.append(m.status[0]), q)
        # deep reliable queues: a probe that falls behind on a busy machine still gets every
        # message (sim_node publishes /clock with a deep queue too)
        self.node.create_subscription(Clock, "/clock", self._on_clock, q)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on(self, store: list):
        from fiducial_ins_ros.ros.conversions import odometry_to_record

        def cb(msg) -> None:
            rec = odometry_to_record(msg)
            with self.lock:
                store.append(rec)
        return cb

    def _on_clock(self, msg) -> None:
        with self.lock:
            self.clock += 1

    def _spin(self) -> None:
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def call_reset(self, timeout: float = 10.0) -> object:
        from std_srvs.srv import Trigger

        cli = self.node.create_client(Trigger, "/fiducial_ins/reset")
        assert cli.wait_for_service(timeout_sec=timeout), "~/reset not available"
        fut = cli.call_async(Trigger.Request())
        t_end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < t_end:
            time.sleep(0.05)
        assert fut.done(), "~/reset did not answer"
        return fut.result()

    def wait_for_publisher(self, topic: str, timeout: float = 120.0) -> None:
        """Until the graph shows a publisher of ``topic``, plus a second for the other side of
        the discovery (the publisher matching this subscriber)."""
        t_end = time.monotonic() + timeout
        while self.node.count_publishers(topic) == 0:
            assert time.monotonic() < t_end, f"no publisher of {topic} after {timeout} s"
            time.sleep(0.1)
        time.sleep(1.0)

    def wait_for(self, condition, timeout: float, what: str = "", detail=None) -> None:
        """Until ``condition()`` (called with :attr:`lock` held) is true; AssertionError after
        ``timeout`` s, with ``detail()`` (what was reached instead) when given. For counts that
        arrive late on a busy machine: wait, do not sleep."""
        t_end = time.monotonic() + timeout
        while True:
            with self.lock:
                if condition():
                    return
            if time.monotonic() > t_end:
                with self.lock:
                    extra = f"; {detail()}" if detail is not None else ""
                raise AssertionError(f"not reached after {timeout} s: {what or condition}{extra}")
            time.sleep(0.05)

    def close(self) -> None:
        import rclpy

        self._stop = True
        self.thread.join(2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def wait_for_log(path: Path, text: str, timeout: float = 120.0) -> None:
    """Until ``text`` is in the log file (a generous deadline: a node starting on a busy machine,
    imports and warm-up included, takes several times what it takes on a quiet one)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError(f"'{text}' not in {path.name} after {timeout} s:\n" + path.read_text()[-3000:])


def values_of(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def wait_until_estimator_idle(probe: Probe, timeout: float = 60.0) -> dict[str, str]:
    """Until the estimator has processed everything sent to it and the probe has every odometry
    message it published: a /diagnostics period with no IMU received, whose ``states_out`` is
    the number of odometry messages the probe holds. Returns those diagnostics values."""
    out: dict[str, str] = {}

    def idle() -> bool:
        if not probe.diag:
            return False
        v = values_of(probe.diag[-1])
        out.clear()
        out.update(v)
        return "rate.imu_received_hz" in v and float(v["rate.imu_received_hz"]) == 0.0 and \
            int(v.get("states_out", -1)) == len(probe.odom)
    probe.wait_for(idle, timeout, "the estimator idle with every odometry message received")
    return dict(out)
