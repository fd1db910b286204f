"""End to end over DDS: sim_node and estimator_node in their own processes, on localhost, each
test in a domain of its own; a probe node in this process listens.

1. synthetic sim at real-time rate -> odometry at the IMU rate, converged to the ground
   truth, diagnostics OK (with the keys `fiducial_ins run` records); the IMU bias estimate on
   /fiducial_ins/imu_bias after each applied marker frame; the ~/reset service; the sim
   restarted under the running estimator (time jumps back: the estimator resets, says so, and
   continues).
2. replay of a recorded bag -> the published odometry equals ``fiducial_ins run`` on that bag.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from fiducial_ins_ros.cli import main as cli_main
from fiducial_ins_ros.offline import run_bag
from fiducial_ins_ros.ros.conversions import odometry_to_record
from ros_test_helpers import (start_node, stop_node, values_of, wait_for_log,
                              wait_until_estimator_idle)

pytestmark = pytest.mark.timeout(420)

# The assertions count messages and compare them with what the nodes say they handled; none
# depends on how fast the machine is (a busy machine makes the nodes late, not wrong): every
# wait has a generous deadline and returns as soon as its condition holds.
N_IMU = 1001                      # 5 s at 200 Hz, both ends included

# the first odometry of a run (the start, after the reset, after the sim restarted) comes at
# most this much sim time after the run's first IMU sample: at rate 1 and 30 Hz images, a few
# images dropped while the detection worker is busy on a loaded machine (0.15 s was exceeded
# by CI once), not the 4 s a start that needed several frames would take
INIT_WITHIN_NS = 1_000_000_000

EST = "fiducial_ins_ros.ros.estimator_node"
SIM = "fiducial_ins_ros.ros.sim_node"


def _assert_covers(stamps: np.ndarray, first_ns: int, last_ns: int, diag: dict) -> None:
    """Odometry ``stamps`` (in order) start at most INIT_WITHIN_NS after the run's first IMU
    stamp, never pause longer than that, and reach its last one (less what DDS lost)."""
    lost = int(diag.get("imu_lost_before_take", 0))
    assert np.all(np.diff(stamps) > 0)
    assert stamps[0] - first_ns <= INIT_WITHIN_NS, (stamps[0] - first_ns) / 1e9
    assert np.diff(stamps).max() <= INIT_WITHIN_NS, np.diff(stamps).max() / 1e9
    assert stamps[-1] >= last_ns - 5_000_000 * lost, ((last_ns - stamps[-1]) / 1e9, lost)


def _start_estimator(tmp_path, domain_id, diagnostics_period: float):
    """estimator_node on sim time; returns (process, log) once it waits for data."""
    est_log = tmp_path / "est.log"
    est = start_node(EST, ["-p", "use_sim_time:=true", "-p",
                           f"diagnostics.period:={diagnostics_period}"], domain_id, est_log)
    wait_for_log(est_log, "waiting for data")
    return est, est_log


def _listen_to_biases(probe) -> tuple[list, threading.Lock]:
    """The probe also records /fiducial_ins/imu_bias (sensor_msgs/Imu)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    biases: list = []
    lock = threading.Lock()

    def on_bias(msg) -> None:
        with lock:
            biases.append(msg)

    probe.node.create_subscription(Imu, "/fiducial_ins/imu_bias", on_bias,
                                   QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    return biases, lock


def _check_biases(got: list, imu_stamps: set, n_images: int) -> None:
    """One bias message per applied marker frame (at most one per image; a frame applied by
    the IMU thread is published with the next result), stamped with an IMU stamp (not always
    one with odometry: the estimate of a frame applied just before the reset is published, its
    odometry not), in base_link, with positive definite covariances, near the sim's small gyro
    biases."""
    assert n_images * 0.3 <= len(got) <= n_images, (len(got), n_images)
    stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in got]
    assert np.all(np.diff(stamps) >= 0)        # two frames may be applied at one IMU stamp
    assert set(stamps) <= imu_stamps            # the estimate's stamp: an IMU stamp
    for m in got:
        assert m.header.frame_id == "base_link" and m.orientation_covariance[0] == -1.0
        for cov in (m.linear_acceleration_covariance, m.angular_velocity_covariance):
            C = np.reshape(cov, (3, 3))
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    g = got[-1].angular_velocity
    assert max(abs(g.x), abs(g.y), abs(g.z)) < 0.05          # the sim's gyro biases are small


def test_synthetic_rate_convergence_diagnostics_reset_and_sim_restart(tmp_path, domain_id, probe,
                                                                      recorded):
    biases, bias_lock = _listen_to_biases(probe)
    est, est_log = _start_estimator(tmp_path, domain_id, 0.5)
    try:
        probe.wait_for_publisher("/fiducial_ins/odom")
        probe.wait_for_publisher("/fiducial_ins/imu_bias")
        sim_args = ["-p", "duration:=5.0", "-p", "rate:=1.0", "-p", "wait_for_subscribers:=1",
                    "-p", "start_delay:=0.5"]
        sim = start_node(SIM, sim_args, domain_id, tmp_path / "sim1.log")
        wait_for_log(est_log, "initialized:")
        # 0.5 s of sim time tracking, then reset (at rate 1, 4 s of sim are left to re-initialise
        # however late a busy machine makes this)
        probe.wait_for(lambda: len(probe.odom) >= 100, 60.0, "0.5 s of odometry")
        reply = probe.call_reset()
        assert reply.success and "reset" in reply.message
        assert sim.wait(120) == 0, (tmp_path / "sim1.log").read_text()[-2000:]
        probe.wait_for(lambda: len(probe.truth) == N_IMU and probe.clock >= N_IMU, 60.0,
                       "every ground-truth and /clock message")
        v = wait_until_estimator_idle(probe)
        with probe.lock:
            odom1, truth1 = list(probe.odom), list(probe.truth)
        with bias_lock:
            biases1 = list(biases)
        _check_biases(biases1, {r.stamp_ns for r in truth1}, 5 * 30 + 1)
        # odometry at the IMU rate: one per IMU sample the estimator took once initialised,
        # from the first image it detected a marker in (at the start, and after the reset) to
        # the sim's last sample. How late that image comes depends on the machine (a busy
        # worker drops images), hence the generous INIT_WITHIN_NS for the gaps
        stamps = np.array([r.stamp_ns for r in odom1])
        n_imu = int(v["imu_received"])
        assert int(v["states_out"]) == len(odom1), (len(odom1), v)
        _assert_covers(stamps, truth1[0].stamp_ns, truth1[-1].stamp_ns, v)
        assert len(odom1) >= n_imu - 2 * INIT_WITHIN_NS // 5_000_000, (len(odom1), n_imu)
        assert n_imu + int(v.get("imu_lost_before_take", 0)) >= N_IMU - 5, v   # nothing vanished
        assert np.median(np.diff(stamps)) == 5_000_000
        truth_by_stamp = {r.stamp_ns: r for r in truth1}
        assert set(stamps) <= set(truth_by_stamp)
        last = [r for r in odom1 if r.stamp_ns >= stamps[-1] - 1_000_000_000]
        err = np.array([r.r_G - truth_by_stamp[r.stamp_ns].r_G for r in last])
        assert np.sqrt((err ** 2).sum(1).mean()) < 0.05, err[-5:]
        with probe.lock:
            diag = list(probe.diag)
        assert diag, "no /diagnostics"
        ok = [d for d in diag if d.level == b"\x00"]
        assert ok and ok[-1].message == "tracking"
        v = values_of(diag[-1])
        assert int(v["filter.resets"]) >= 1 and int(v["markers_accepted"]) > 100
        rates = [float(values_of(d).get("rate.imu_received_hz", 0.0)) for d in diag]
        assert max(rates) > 0.0                  # the rate keys are there (values: CPU-bound)
        _same_diagnostics_keys_as_the_run(diag, recorded[3])
        text = est_log.read_text()
        assert "reset by the ~/reset service" in text and text.count("initialized:") >= 2
        # the sim restarted: its stamps start again from the beginning (a jump back of 5 s)
        n1, n_imu1 = len(odom1), n_imu
        sim2 = start_node(SIM, sim_args, domain_id, tmp_path / "sim2.log")
        assert sim2.wait(120) == 0
        wait_for_log(est_log, "time jumped back")
        probe.wait_for(lambda: len(probe.truth) == 2 * N_IMU, 60.0, "the second run's truth")
        v = wait_until_estimator_idle(probe)
        with probe.lock:
            odom2 = probe.odom[n1:]
        n_imu2 = int(v["imu_received"]) - n_imu1
        stamps2 = np.array([r.stamp_ns for r in odom2])
        # the restarted sim repeats the first run's stamps exactly (hence truth_by_stamp below)
        _assert_covers(stamps2, truth1[0].stamp_ns, truth1[-1].stamp_ns, v)
        assert len(odom2) >= n_imu2 - INIT_WITHIN_NS // 5_000_000, (len(odom2), n_imu2)
        assert n_imu2 >= N_IMU - 5 - int(v.get("imu_lost_before_take", 0)), (len(odom2), n_imu2)
        late = [r for r in odom2 if r.stamp_ns >= odom2[-1].stamp_ns - 1_000_000_000]
        err = np.array([r.r_G - truth_by_stamp[r.stamp_ns].r_G for r in late])
        assert np.sqrt((err ** 2).sum(1).mean()) < 0.05
        assert est.poll() is None, "the estimator died"
    finally:
        code = stop_node(est)
    assert code == 0, est_log.read_text()[-3000:]


def _same_diagnostics_keys_as_the_run(node_diag: list, run_out) -> None:
    """What `fiducial_ins run` records as /diagnostics (``run_out``: its output bag of a
    simulated bag) has the node's keys (the node has more: its latencies, queues and worker)."""
    from rosbags.typesys import Stores, get_typestore

    from fiducial_ins_ros.io.bag import BagReader

    store = get_typestore(Stores.ROS2_JAZZY)
    with BagReader(run_out) as r:
        last = [store.deserialize_cdr(m.data, m.msgtype) for m in r.messages(["/diagnostics"])][-1]
    node_keys = set().union(*(values_of(d) for d in node_diag))
    run_keys = set(values_of(last.status[0]))
    # a count by reason appears once its event happened: whether the node, under load, gated a
    # marker (it may drop other images than the run) is not the point here
    by_reason = ("filter.", "markers_rejected.")
    assert {k for k in run_keys - node_keys if not k.startswith(by_reason)} == set()
    assert {"level", "markers_accepted", "rate.imu_received_hz", "last_nis"} <= run_keys


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    bag = d / "rec.mcap"
    assert cli_main(["simulate", "--duration", "3.0", "--out", str(bag), "--quiet"]) == 0
    out = d / "run.mcap"
    recs = []
    s = run_bag(bag, out, progress=False, on_output=lambda m: recs.append(odometry_to_record(m)))
    assert s.error == "" and s.odom == len(recs) > 500
    assert s.tracking["tracked"] > 0.5 * s.images, s.tracking     # the default tracks
    return bag, recs, s.tracking, out


def _replay_equals(tmp_path, domain_id, probe, bag, offline, extra: list[str]) -> dict:
    """The bag replayed over DDS into an estimator started with ``extra`` parameters (in the
    reproducible mode) publishes exactly the ``offline`` run's odometry. Returns the node's
    last /diagnostics values."""
    est_log = tmp_path / "est.log"
    # a queue that never drops an image for a newer one: on a loaded machine the worker can
    # fall two images behind, and a dropped image (or, with tracking, the keyframe schedule
    # shifted by it) makes the node differ from the run for reasons of timing, not of code
    # and an IMU sample may wait up to 30 s for the images before it, with room for 20 s of IMU
    # in the subscription queue meanwhile: on a loaded machine (a fresh clone's suite, numba
    # compiling beside it) 1 s and the default 200 messages (2 s at this rate) lost 43 IMU
    # messages while the IMU thread waited (it no longer waits for detection, session 9, but a
    # busy thread can still fall behind), and a CI run's replay stalled for 5 s (7 samples went
    # without their image: the node releases them at once when the player is gone, so the wait
    # costs nothing at the end of the bag); and the odometry with them
    # and the held samples go out together: a reliable publisher's history of 100 lost states
    # to a probe behind by more (a fresh clone's suite under load timed out waiting for them)
    # and the images' subscription as deep (sensor-data QoS keeps 5: a fresh clone's suite
    # differed from the run at state 13 with nothing counted, likely an image overwritten
    # there; such losses are now counted, image_lost_before_take)
    # and the images' subscription deeper than sensor-data QoS's 5 (a fresh clone's suite
    # differed from the run from state 13 on with nothing counted: most likely an image
    # overwritten there; such losses are counted now, image_lost_before_take)
    est = start_node(EST, ["-p", "use_sim_time:=true", "-p", "image.max_wait_for_detection:=30.0",
                           "-p", "image.queue_size:=100", "-p", "imu_queue_depth:=2000",
                           "-p", "odom_queue_depth:=20000", "-p", "image_queue_depth:=200",
                           *extra],
                     domain_id, est_log)
    try:
        wait_for_log(est_log, "waiting for data")
        probe.wait_for_publisher("/fiducial_ins/odom")
        sim = start_node(SIM, ["-p", "mode:=replay", "-p", f"bag:={bag}", "-p", "rate:=0.5",
                               "-p", "wait_for_subscribers:=1", "-p", "start_delay:=0.5"],
                         domain_id, tmp_path / "sim.log")
        assert sim.wait(180) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        # the IMU lag of the reproducible mode is flushed once the player is gone: wait for it
        # (without that release the bag's last samples go after their 30 s, counted below)
        probe.wait_for(lambda: len(probe.odom) >= len(offline), 60.0,
                       f"the replay's odometry ({len(offline)} states in the run)",
                       lambda: f"{len(probe.odom)} received; node log: "
                               f"{est_log.read_text()[-1500:]}")
        diag = wait_until_estimator_idle(probe)
    finally:
        code = stop_node(est)
    assert code == 0, est_log.read_text()[-3000:]
    with probe.lock:
        live = list(probe.odom)
    assert probe.clock > 500                    # /clock from the bag's log times
    by_stamp = {r.stamp_ns: r for r in live}
    assert len(by_stamp) == len(live) == len(offline), (len(live), len(offline),
                                                         live[0].stamp_ns, offline[0].stamp_ns)
    diffs = [np.max(np.abs(by_stamp[r.stamp_ns].as_vector() - r.as_vector())) for r in offline]
    # what the node counted that the run cannot have: images dropped or applied late
    odd = {k: v for k, v in diag.items() if ("dropped" in k or "timeout" in k or "lost" in k
                                             or k.startswith("detection.")
                                             or k == "replayed_imu_steps") and v not in ("0",)}
    first = next((k for k, d in enumerate(diffs) if d > 1e-9), None)
    assert max(diffs) <= 1e-9, (f"{sum(d > 1e-9 for d in diffs)} of {len(diffs)} states "
                                f"differ, the first at {first}; node: {odd}")
    # the bag's last samples went when the player left, not after the 30 s wait (a timeout)
    assert "imu_wait_for_image_timeout" not in odd, odd
    assert int(diag["imu_released_at_stream_end"]) >= 1, diag
    assert "the IMU and image publishers are gone" in est_log.read_text()
    return diag


def test_replay_of_a_bag_equals_the_offline_run(tmp_path, domain_id, probe, recorded):
    """With the defaults, vision.tracking on: the node builds each frame's prior from the
    results before it, as the run does (vision/tracking.py), so the two agree to the bit."""
    bag, offline, tracking, _ = recorded
    diag = _replay_equals(tmp_path, domain_id, probe, bag, offline, [])
    # the node's /diagnostics count the images as the run does
    assert {m: int(diag[f"detection.{m}_images"]) for m in tracking} == tracking


def test_replay_without_tracking_equals_the_offline_run_without_tracking(tmp_path, domain_id,
                                                                         probe, recorded):
    """Every image detected over the whole frame (vision.tracking false): equal as well."""
    from fiducial_ins_ros.offline import load_params_file

    bag, _, _, _ = recorded
    params = load_params_file(None)
    params["vision.tracking"] = False
    recs = []
    s = run_bag(bag, tmp_path / "run.mcap", params, progress=False,
                on_output=lambda m: recs.append(odometry_to_record(m)))
    assert s.error == "" and s.tracking == {}
    diag = _replay_equals(tmp_path, domain_id, probe, bag, recs, ["-p", "vision.tracking:=false"])
    assert not any(k.startswith("detection.") for k in diag)


def test_replay_of_a_damaged_bag_stops_with_a_clear_error(tmp_path, domain_id, recorded):
    bag, _, _, _ = recorded
    cut = tmp_path / "cut.mcap"
    data = bag.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    log = tmp_path / "sim.log"
    sim = start_node(SIM, ["-p", "mode:=replay", "-p", f"bag:={cut}", "-p", "rate:=20.0",
                           "-p", "start_delay:=0.0"], domain_id, log)
    assert sim.wait(60) == 1
    text = log.read_text()
    assert "truncated or damaged" in text and "Traceback" not in text


def test_camera_outage_over_dds_warns_then_errors_then_recovers(tmp_path, domain_id, probe):
    """Issue 6 case 8 at the node: the sim node publishes no images for 3 s of sim time; the
    estimator keeps publishing odometry at the IMU rate, its /diagnostics go WARN then ERROR,
    and OK again with the estimate back on the truth once images return. At real-time rate: at
    twice it, on a machine whose other core compiled numba for a minute, the node fell so far
    behind that no image after the outage was applied before the run ended (CI)."""
    est, est_log = _start_estimator(tmp_path, domain_id, 0.1)
    try:
        probe.wait_for_publisher("/fiducial_ins/odom")
        # 3 s: WARN after 0.5 s without a marker update, ERROR after 2 s (the defaults)
        sim = start_node(SIM, ["-p", "duration:=7.0", "-p", "rate:=1.0",
                               "-p", "wait_for_subscribers:=1", "-p", "start_delay:=0.5",
                               "-p", "camera_outage_start:=2.0", "-p", "camera_outage_duration:=3.0"],
                         domain_id, tmp_path / "sim.log")
        assert sim.wait(180) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        probe.wait_for(lambda: len(probe.truth) == 1401, 60.0, "every ground-truth message")
        v = wait_until_estimator_idle(probe)
        with probe.lock:
            odom, truth, diag = list(probe.odom), list(probe.truth), list(probe.diag)
        t0 = truth[0].stamp_ns
        t_of = lambda r: (r.stamp_ns - t0) * 1e-9  # noqa: E731
        # odometry never stopped: every IMU sample the estimator took during the outage has
        # its odometry (the samples lost before it took them, if any, are counted)
        during = [r for r in odom if 2.2 <= t_of(r) <= 4.9]
        lost = int(v.get("imu_lost_before_take", 0))
        assert len(during) >= 2.7 * 200 - lost, (len(during), lost)
        assert len(odom) == int(v["states_out"])
        levels = [(d.level, d.message) for d in diag]
        ok = [i for i, (lv, _) in enumerate(levels) if lv == b"\x00"]
        warn = [i for i, (lv, m) in enumerate(levels) if lv == b"\x01" and "no marker update" in m]
        err = [i for i, (lv, m) in enumerate(levels) if lv == b"\x02" and "no marker update" in m]
        # tracking, then WARN, then ERROR during the outage, then OK again after it
        said = {k: x for k, x in v.items() if k.startswith(("rejected", "markers_rejected",
                                                              "image_", "filter."))}
        assert ok and warn and err and ok[0] < warn[0] < err[0] < ok[-1], (levels[-5:], said)
        assert levels[-1][0] == b"\x00", (levels[-3:], said)
        # one second after the images return (5 s) the estimate is back on the truth
        by_stamp = {r.stamp_ns: r for r in truth}
        late = [r for r in odom if 6.0 <= t_of(r) <= 7.0]
        e = np.array([r.r_G - by_stamp[r.stamp_ns].r_G for r in late])
        assert np.sqrt((e ** 2).sum(1).mean()) < 0.01, e[-3:]
    finally:
        code = stop_node(est)
    assert code == 0, est_log.read_text()[-3000:]
