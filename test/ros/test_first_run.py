"""Issue 14, a clean first run: with numba's cache empty (a fresh clone), the demo's path
(estimator_node on sim time; sim_node started once the odometry publisher is seen, waiting for its
subscribers) gives odometry for >= 99 % of the IMU samples, with no gap.

The estimator warms up (compiles) before it subscribes to the sensors, and sim_node's
``wait_for_subscribers`` waits for that, however long the compilation takes on a busy machine.
Start-up itself needs two images with markers (about 15 IMU samples at 200 Hz, more when a busy
machine drops images), so the share is counted from the first odometry on.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from ros_test_helpers import node_env, start_node, stop_node

pytestmark = pytest.mark.timeout(400)

EST = "fiducial_ins_ros.ros.estimator_node"
SIM = "fiducial_ins_ros.ros.sim_node"


def test_first_run_with_an_empty_numba_cache_publishes_99_percent(tmp_path, domain_id, probe,
                                                                  monkeypatch):
    cache = tmp_path / "numba_cache"
    cache.mkdir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))      # node_env() passes it on
    assert node_env(domain_id)["NUMBA_CACHE_DIR"] == str(cache)
    est_log = tmp_path / "est.log"
    est = start_node(EST, ["-p", "use_sim_time:=true"], domain_id, est_log)
    try:
        probe.wait_for_publisher("/fiducial_ins/odom", timeout=60.0)
        duration = 4.0
        sim = start_node(SIM, ["-p", f"duration:={duration}", "-p", "wait_for_subscribers:=1"],
                         domain_id, tmp_path / "sim.log")
        assert sim.wait(300) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        probe.wait_for(lambda: len(probe.truth) == int(duration * 200) + 1, 10.0, "all truth")
    finally:
        code = stop_node(est)
    text = est_log.read_text()
    assert code == 0, text[-3000:]
    # the cache really was empty: this run compiled, and the node said ready only after that
    assert any(f.suffix == ".nbc" for f in cache.rglob("*")), "nothing was compiled"
    assert text.index("warmed up in") < text.index("ready; waiting for data")
    # and its detection worker had started (imports done) before it subscribed to images
    assert text.index("detection worker process") < text.index("ready; waiting for data")
    assert re.search(r"detection worker process \d+ ready in", text), text[-2000:]
    with probe.lock:
        odom, truth = list(probe.odom), list(probe.truth)
    assert len(truth) == int(duration * 200) + 1
    t_imu = np.array([r.stamp_ns for r in truth])
    t_odom = np.array([r.stamp_ns for r in odom])
    # the first odometry comes with the second image with markers (0.04 s in; later when a
    # busy machine drops images, 0.7 s seen with both cores taken); compiling at the first image
    # instead delayed it by several seconds and then stalled the IMU thread (a reset)
    assert t_odom[0] - t_imu[0] <= 2_000_000_000, (t_odom[0] - t_imu[0]) * 1e-9
    trackable = int(np.sum(t_imu >= t_odom[0]))
    assert len(odom) >= 0.99 * trackable, (len(odom), trackable)
    assert np.max(np.diff(t_odom)) <= 20_000_000, "a gap in the odometry"
    assert "estimator reset" not in text, text[-2000:]
    print(f"first run: {len(odom)} odometry messages for {len(truth)} IMU samples "
          f"({trackable} from the first fix); {re.search(r'warmed up in [0-9.]+ s', text)[0]}")
