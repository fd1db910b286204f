"""The estimator node publishes its IMU bias estimate (/fiducial_ins/imu_bias, sensor_msgs/Imu)
after each applied marker frame: sim_node and estimator_node over DDS, a probe listening. The
same run's /diagnostics keys are those `fiducial_ins run` records."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ros_test_helpers import start_node, stop_node, values_of, wait_for_log

pytestmark = pytest.mark.timeout(240)


def test_node_publishes_the_bias_estimate_after_each_applied_frame(tmp_path, domain_id, probe):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    biases: list = []
    lock = threading.Lock()

    def on_bias(msg) -> None:
        with lock:
            biases.append(msg)

    probe.node.create_subscription(Imu, "/fiducial_ins/imu_bias", on_bias,
                                   QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    est_log = tmp_path / "est.log"
    est = start_node("fiducial_ins_ros.ros.estimator_node", ["-p", "use_sim_time:=true"],
                     domain_id, est_log)
    try:
        wait_for_log(est_log, "waiting for data")
        probe.wait_for_publisher("/fiducial_ins/imu_bias")
        sim = start_node("fiducial_ins_ros.ros.sim_node",
                         ["-p", "duration:=3.0", "-p", "rate:=1.0", "-p",
                          "wait_for_subscribers:=1", "-p", "start_delay:=0.5"],
                         domain_id, tmp_path / "sim.log")
        assert sim.wait(60) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        t_end = time.monotonic() + 10.0         # the last frames' results, generously
        while time.monotonic() < t_end:
            with lock:
                n0 = len(biases)
            time.sleep(1.0)
            with lock:
                if len(biases) == n0 and n0 > 0:
                    break
    finally:
        code = stop_node(est)
    assert code == 0, est_log.read_text()[-3000:]
    with lock:
        got = list(biases)
    with probe.lock:
        odom_stamps = {r.stamp_ns for r in probe.odom}
    # 90 images in 3 s, the first starts the filter: one message per applied frame, at most
    # (a frame applied by the IMU thread is published with the next result)
    assert 40 <= len(got) <= 89, len(got)
    stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in got]
    assert np.all(np.diff(stamps) >= 0)        # two frames may be applied at one IMU stamp
    assert set(stamps) <= odom_stamps           # the estimate's stamp: an IMU stamp
    for m in got:
        assert m.header.frame_id == "base_link" and m.orientation_covariance[0] == -1.0
        for cov in (m.linear_acceleration_covariance, m.angular_velocity_covariance):
            C = np.reshape(cov, (3, 3))
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    g = got[-1].angular_velocity
    assert max(abs(g.x), abs(g.y), abs(g.z)) < 0.05          # the sim's gyro biases are small

    # what `fiducial_ins run` records as /diagnostics: the node's keys (the node has more: its
    # latencies, queues and worker), for the same 3 s of the simulator
    from rosbags.typesys import Stores, get_typestore

    from fiducial_ins_ros.cli import main as cli_main
    from fiducial_ins_ros.io.bag import BagReader
    from fiducial_ins_ros.offline import run_bag

    bag, out = tmp_path / "sim.mcap", tmp_path / "out.mcap"
    assert cli_main(["simulate", "--duration", "3.0", "--out", str(bag), "--quiet"]) == 0
    assert run_bag(bag, out, progress=False).error == ""
    store = get_typestore(Stores.ROS2_JAZZY)
    with BagReader(out) as r:
        last = [store.deserialize_cdr(m.data, m.msgtype) for m in r.messages(["/diagnostics"])][-1]
    with probe.lock:
        node_keys = set().union(*(values_of(d) for d in probe.diag))
    run_keys = set(values_of(last.status[0]))
    # a count by reason appears once its event happened: whether the node, under load, gated a
    # marker in its 3 s (it may drop other images than the run) is not the point here
    by_reason = ("filter.", "markers_rejected.")
    assert {k for k in run_keys - node_keys if not k.startswith(by_reason)} == set()
    assert {"level", "markers_accepted", "rate.imu_received_hz", "last_nis"} <= run_keys
