"""Bad input over DDS (issue 6, cases 1, 3, 4, 5 at the node): a probe in this process publishes
IMU samples and images straight at estimator_node; what the node rejects is counted in
/diagnostics and logged, and nothing non-finite is published. (The sim restarted under the
estimator, case 12, and a damaged bag for replay, case 10, are in test_end_to_end.py.)"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from fiducial_ins_ros.ros import conversions as cv
from fiducial_ins_ros.vision.camera import CameraModel
from ros_test_helpers import start_node, stop_node, values_of, wait_for_log

pytestmark = pytest.mark.timeout(120)

EST = "fiducial_ins_ros.ros.estimator_node"
G = 9.80665


def test_bad_imu_and_images_are_counted_in_diagnostics_logged_and_never_published(
        tmp_path, domain_id, probe):
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image, Imu

    log = tmp_path / "est.log"
    est = start_node(EST, ["-p", "init.use_given_pose:=true", "-p", "init.position:=[0.0, 0.0, 1.5]",
                           "-p", "diagnostics.period:=0.2",
                           # room for every sample sent: none overwritten while the node is slow
                           "-p", "imu_queue_depth:=1000"], domain_id, log)
    node = probe.node
    p_imu = node.create_publisher(Imu, "/imu/data", QoSProfile(depth=1000,
                                                               reliability=ReliabilityPolicy.RELIABLE))
    p_img = node.create_publisher(Image, "/camera/image_raw", qos_profile_sensor_data)
    p_info = node.create_publisher(CameraInfo, "/camera/camera_info", qos_profile_sensor_data)
    try:
        wait_for_log(log, "waiting for data")
        t_end = time.monotonic() + 60
        while min(p.get_subscription_count() for p in (p_imu, p_img, p_info)) == 0:
            assert time.monotonic() < t_end, "estimator did not subscribe"
            time.sleep(0.05)
        probe.wait_for_publisher("/fiducial_ins/odom")
        img = np.zeros((480, 640), np.uint8)
        t0 = 100_000_000_000

        def imu(ns, a=(0.0, 0.0, G), w=(0.0, 0.0, 0.0)):
            p_imu.publish(cv.sample_to_imu(a, w, ns, "imu_link"))
            time.sleep(0.002)

        def diag_count(key: str, n: int) -> None:
            probe.wait_for(lambda: probe.diag and int(values_of(probe.diag[-1]).get(key, 0)) >= n,
                           60.0, f"{key} >= {n} in /diagnostics")

        good = 0
        for k in range(2):                                   # 5: before any camera_info
            p_img.publish(cv.mono_to_image(img, t0 + k * 33_000_000, "cam"))
            time.sleep(0.05)
        for k in range(50):
            imu(t0 + k * 5_000_000)
            good += 1
        last = t0 + 49 * 5_000_000
        imu(last + 5_000_000, a=(math.nan, 0.0, G))          # 1: NaN, Inf, > 50 g, > 35 rad/s
        imu(last + 5_000_000, w=(0.0, math.inf, 0.0))
        imu(last + 5_000_000, a=(0.0, 0.0, 51 * G))
        imu(last + 5_000_000, w=(0.0, 36.0, 0.0))
        imu(last)                                            # 2: duplicate, out of order
        imu(last - 20_000_000)
        for k in range(50, 100):
            imu(t0 + k * 5_000_000)
            good += 1
        # the order matters (images before and after camera_info): wait for the node to have
        # handled each step rather than for a time
        diag_count("image_no_camera_info", 2)
        p_info.publish(cv.camera_model_to_info(CameraModel.from_fov(), t0, "cam"))
        diag_count("camera_info_set", 1)
        wrong = cv.mono_to_image(img, t0 + 100_000_000, "cam")     # 4: encoding, size, zero
        wrong.encoding = "yuv422"
        zero = cv.mono_to_image(img, t0 + 133_000_000, "cam")
        zero.width = zero.height = zero.step = 0
        zero.data = b""
        for m in (wrong, cv.mono_to_image(img[:240, :320], t0 + 166_000_000, "cam"), zero):
            p_img.publish(m)
            time.sleep(0.05)
        for k in range(20):                                  # 3: the stream restarts 5 s back
            imu(t0 - 5_000_000_000 + k * 5_000_000)
            good += 1
        wait_for_log(log, "time jumped back by 5.495 s")
        want = {"filter.imu_non_finite": 2, "filter.imu_accel_out_of_range": 1,
                "filter.imu_gyro_out_of_range": 1, "filter.imu_duplicate_stamp": 1,
                "filter.imu_out_of_order": 1, "filter.resets": 1, "image_no_camera_info": 2,
                "image_bad_encoding": 1, "image_size_mismatch": 1, "image_zero_size": 1}
        t_end = time.monotonic() + 60
        while True:
            with probe.lock:
                v = values_of(probe.diag[-1]) if probe.diag else {}
            got = {k: int(v.get(k, 0)) for k in want}
            if got == want or time.monotonic() > t_end:
                break
            time.sleep(0.2)
        assert got == want
        assert est.poll() is None, "the estimator died"
        probe.wait_for(lambda: len(probe.odom) >= good, 30.0, "an odometry for every good sample")
        with probe.lock:
            odom, diag = list(probe.odom), list(probe.diag)
    finally:
        code = stop_node(est)
    assert code == 0, log.read_text()[-3000:]
    assert len(odom) == good                                 # one per good sample, none for bad
    for r in odom:
        assert np.all(np.isfinite(r.as_vector()))
    assert diag[-1].level == b"\x02" and diag[-1].message == \
        "no marker update yet (started from the given pose)"
    text = log.read_text()
    assert "rejected since the last report:" in text and "filter.imu_non_finite" in text
    assert "image_size_mismatch" in text and "Traceback" not in text
