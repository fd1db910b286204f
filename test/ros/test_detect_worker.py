"""Detection in a worker process (fiducial_ins_ros/detection_worker/) and how the estimator node
uses it: same results as in-process detection, no rclpy in the worker, a killed worker is seen,
restarted and counted, and the worker ends with the node (SIGTERM)."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.rotations import euler_to_D
from fiducial_ins_ros.detection_worker import DetectorProcess, WorkerDied
from fiducial_ins_ros.pipeline import package_config_file
from fiducial_ins_ros.sim.render import FloorRenderer, camera_pose_from_body
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig
from ros_test_helpers import start_node, stop_node

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def scene():
    est = EstimatorConfig.default()
    cam = CameraModel.from_fov()
    mm = MarkerMap.load(package_config_file("markers.yaml"))
    r = FloorRenderer(mm, cam, seed=5)
    images = []
    for k, (x, y, yaw) in enumerate([(0.0, 0.0, 0.0), (0.3, -0.2, 0.4), (-0.4, 0.5, -0.9)]):
        D_CG, r_G = camera_pose_from_body(euler_to_D([0.05, -0.03, yaw]), np.array([x, y, 1.6]),
                                          est.D_CB, est.r_B_CB)
        images.append(r.render(D_CG, r_G, frame=k))
    return mm, cam, images


def _wait_gone(pid: int, timeout: float = 5.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        st = Path(f"/proc/{pid}/stat")
        if st.exists() and st.read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return True                             # exited, not yet reaped by its parent
        time.sleep(0.05)
    return False


def test_worker_results_equal_in_process_detection_and_no_rclpy_there(scene):
    mm, cam, images = scene
    cfg = MeasurementConfig()
    ref = MarkerMeasurer(mm, cam, cfg)
    w = DetectorProcess(mm, cfg, slots=2)
    try:
        got = {}
        k = 0
        while len(got) < len(images):
            while k < len(images) and w.submit(k, 0.1 * k, images[k], cam):
                k += 1
            assert w.busy <= 2                       # never more than the slots
            res = w.recv()
            got[res[1]] = res
        for i, img in enumerate(images):
            kind, job, frame, report = got[i]
            f0, r0 = ref.process(0.1 * i, img)
            assert kind == "ok" and frame.t == pytest.approx(0.1 * i)
            assert len(frame.observations) == len(f0.observations) >= 3
            for a, b in zip(frame.observations, f0.observations):
                assert a.marker_id == b.marker_id
                assert np.array_equal(a.r_C_iC, b.r_C_iC) and np.array_equal(a.R_C, b.R_C)
            assert report.rejections == r0.rejections
        maps = Path(f"/proc/{w.pid}/maps").read_text()
        # nor numba (llvmlite's library): its import cost each worker 0.5 s of CPU at start
        assert "cv2" in maps and "rclpy" not in maps and "llvmlite" not in maps
    finally:
        pid = w.pid
        w.close()
    assert _wait_gone(pid)
    assert not Path("/dev/shm", w.shm.name.lstrip("/")).exists()


def test_a_tracked_job_in_the_worker_equals_tracking_in_process(scene):
    """The tracking prior travels with the job (the worker keeps nothing): a keyframe, then
    each image tracked from its own keyframe pose, the same numbers as in this process."""
    from dataclasses import replace

    from fiducial_ins_ros.vision.tracking import TrackingConfig, TrackPrior

    mm, cam, images = scene
    cfg = replace(MeasurementConfig(), tracking=TrackingConfig(enabled=True))
    ref = MarkerMeasurer(mm, cam, cfg)
    w = DetectorProcess(mm, cfg, slots=3)
    try:
        for k, img in enumerate(images):
            assert w.submit(k, 0.1 * k, img, cam, track=TrackPrior(()))
        keys = {}
        for _ in images:
            res = w.recv()
            keys[res[1]] = res[3].track
        assert all(t.mode == "keyframe" and t.pose is not None for t in keys.values())
        priors = [TrackPrior((keys[k].pose,), keys[k].unseen) for k in range(len(images))]
        for k, img in enumerate(images):
            assert w.submit(10 + k, 0.1 * k + 0.01, img, cam, send=False, track=priors[k])
        w.flush()                                   # one batch
        for _ in images:
            kind, job, frame, report = w.recv()
            f0, r0 = ref.process(0.1 * (job - 10) + 0.01, images[job - 10], priors[job - 10])
            assert kind == "ok" and report.track.mode == r0.track.mode == "tracked"
            assert [o.marker_id for o in frame.observations] == \
                [o.marker_id for o in f0.observations]
            assert all(np.array_equal(a.r_C_iC, b.r_C_iC)
                       for a, b in zip(frame.observations, f0.observations))
            assert np.array_equal(report.track.pose.t_C, r0.track.pose.t_C)
    finally:
        w.close()


def test_jobs_kept_for_a_batch_go_on_flush_and_come_back_together(scene):
    """``submit(send=False)`` keeps the jobs until ``flush``; the worker then measures them as
    one batch and answers in one message, which ``recv`` hands out one result at a time."""
    mm, cam, images = scene
    cfg = MeasurementConfig()
    ref = MarkerMeasurer(mm, cam, cfg)
    w = DetectorProcess(mm, cfg, slots=3)
    try:
        for k, img in enumerate(images):
            assert w.submit(k, 0.1 * k, img, cam, send=False)
        assert w.unsent == 3 and w.busy == 3 and not w.has_free_slot()
        assert not w.submit(9, 0.9, images[0], cam, send=False)     # no slot left
        assert not w.poll(0.5)                      # nothing was sent, so nothing comes
        w.flush()
        assert w.unsent == 0
        first = w.recv()
        assert w.has_result and w.poll(0.0)         # the batch's other answers are here
        got = [first, w.recv(), w.recv()]
        assert not w.has_result and w.busy == 0 and w.has_free_slot()
        assert sorted(r[1] for r in got) == [0, 1, 2]
        for kind, job, frame, report in got:
            f0, r0 = ref.process(0.1 * job, images[job])
            assert kind == "ok" and report.rejections == r0.rejections
            assert [o.marker_id for o in frame.observations] == \
                [o.marker_id for o in f0.observations]
            for a, b in zip(frame.observations, f0.observations):
                assert np.array_equal(a.r_C_iC, b.r_C_iC) and np.array_equal(a.R_C, b.R_C)
    finally:
        w.close()


def test_a_worker_can_run_at_a_lower_priority(scene):
    """``nice``: the offline run's workers yield the CPU to the process that feeds them."""
    mm, cam, images = scene
    w = DetectorProcess(mm, MeasurementConfig(), slots=1, nice=7)
    plain = DetectorProcess(mm, MeasurementConfig(), slots=1)
    try:
        for d in (w, plain):
            assert d.submit(0, 0.0, images[0], cam)
            assert d.recv()[0] == "ok"
        nice = [int(Path(f"/proc/{d.pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
                for d in (w, plain)]
        assert nice[0] == nice[1] + 7
    finally:
        w.close()
        plain.close()


def test_a_killed_worker_is_seen_and_restarted(scene):
    mm, cam, images = scene
    w = DetectorProcess(mm, MeasurementConfig(), slots=2)
    try:
        assert w.submit(7, 0.0, images[0], cam)
        os.kill(w.pid, signal.SIGKILL)
        with pytest.raises(WorkerDied):
            while True:                   # the result may have been sent before the kill
                w.recv()
        old = w.pid
        assert w.restart() in ([7], [])
        assert w.restarts == 1 and w.pid != old and w.alive()
        assert w.submit(8, 0.5, images[1], cam)
        kind, job, frame, _ = w.recv()
        assert (kind, job) == ("ok", 8) and len(frame.observations) >= 3
    finally:
        w.close()


def test_a_worker_says_ready_once_and_poll_passes_over_it(scene):
    """The node waits for ``ready`` before it subscribes; poll() must not report it as a result
    (the node's result thread would then block in recv with its lock held)."""
    mm, cam, images = scene
    w = DetectorProcess(mm, MeasurementConfig(), slots=2)
    try:
        assert not w.ready
        assert w.wait_ready(60.0) and w.ready
        assert not w.poll(0.2)                       # nothing else was sent
        assert w.submit(3, 0.0, images[0], cam)
        assert w.poll(60.0)
        kind, job, frame, _ = w.recv()
        assert (kind, job) == ("ok", 3) and len(frame.observations) >= 3
        # a restarted worker says ready again: poll reads it and still reports no result
        w.restart()
        assert not w.ready
        t_end = time.monotonic() + 60.0
        while not w.ready and time.monotonic() < t_end:
            assert not w.poll(0.2)
        assert w.ready
        # a job kept back for a batch while the ``ready`` of a new worker is waiting: poll(0)
        # reads the ready and says no result (the offline run recv'd here and hung for ever)
        w.restart()
        assert w.submit(5, 0.2, images[2], cam, send=False)
        assert w.conn.poll(60.0)                     # readable: the ready (the job is not sent)
        assert not w.poll(0.0) and w.ready
        w.flush()
        assert w.poll(60.0)
        kind, job, _, _ = w.recv()
        assert (kind, job) == ("ok", 5)
        # and recv() passes over a ``ready`` it meets first (the offline run reads this way)
        w.restart()
        assert w.submit(4, 0.5, images[1], cam)
        kind, job, frame, _ = w.recv()
        assert (kind, job) == ("ok", 4) and w.ready
    finally:
        w.close()


def test_node_restarts_a_dead_worker_and_counts_it(domain_id, scene):
    import rclpy
    from rclpy.parameter import Parameter

    from fiducial_ins_ros.ros import conversions as cv
    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    mm, cam, images = scene
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = EstimatorNode(context=ctx, parameter_overrides=[Parameter("publish_tf", value=False)])
    try:
        node._on_camera_info(cv.camera_model_to_info(cam, 100_000_000_000, "cam"))

        def feed(k: int) -> None:
            node._on_image(cv.mono_to_image(images[k % 3], 100_000_000_000 + k * 33_000_000,
                                            "cam"))

        def wait_for(cond, timeout: float = 60.0) -> None:
            t_end = time.monotonic() + timeout
            while not cond():
                assert time.monotonic() < t_end, dict(node.pipe.counters)
                time.sleep(0.02)

        feed(0)
        wait_for(lambda: node.pipe.counters["images_processed"] == 1)
        old = node._detector.pid
        os.kill(old, signal.SIGKILL)
        wait_for(lambda: node.pipe.counters["detector_worker_restarts"] == 1)
        # counted when the death is seen, restarted just after: wait for the new worker
        wait_for(lambda: node._detector.pid != old and node._detector.alive())
        for k in range(1, 4):
            feed(k)
            wait_for(lambda: node.pipe.counters["images_processed"] == k + 1)
        assert node.pipe.counters["markers_measured"] >= 4 * 3
    finally:
        pid = node._detector.pid
        node.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert _wait_gone(pid)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_the_worker_ends_with_the_node(tmp_path, domain_id, sig):
    log = tmp_path / "est.log"
    est = start_node("fiducial_ins_ros.ros.estimator_node", [], domain_id, log)
    try:
        t_end = time.monotonic() + 120
        while "waiting for data" not in (log.read_text() if log.exists() else ""):
            assert est.poll() is None and time.monotonic() < t_end, log.read_text()[-2000:]
            time.sleep(0.1)
        text = log.read_text()
        pid = int(text.split("detection worker process ")[1].split()[0])
        assert _wait_gone(pid, 0.2) is False                 # running
        est.send_signal(sig)
        assert est.wait(10) == 0, log.read_text()[-2000:]
    finally:
        stop_node(est)
    assert _wait_gone(pid)
    assert "Traceback" not in log.read_text()
