"""Bad input and faults at the pipeline level (issue 6, "It keeps working"): what the node and
``fiducial_ins run`` share, so a behaviour shown here is the node's too (the DDS side is in
test/ros/test_faults_dds.py). Numbers refer to the cases of the README's "When things go wrong".
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from fiducial_ins_ros.cli import main as cli_main
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.rotations import euler_to_D, euler_to_quat_xyzw
from fiducial_ins_ros.errors import InputRejected
from fiducial_ins_ros.io.bag import BagReader
from fiducial_ins_ros.offline import load_params_file
from fiducial_ins_ros.pipeline import (ERROR, OK, WARN, Pipeline, PipelineConfig,
                                       package_config_file, pipeline_from_params)
from fiducial_ins_ros.ros import conversions as cv
from fiducial_ins_ros.ros import feed
from fiducial_ins_ros.sim.render import FloorRenderer, true_corners_px
from fiducial_ins_ros.sim.scenario import ScenarioConfig, simulate
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.detector import Detections
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig

G = 9.80665
DOWN = np.diag([1.0, -1.0, -1.0])          # camera looking straight down, image x along G x


def given_pose_pipeline(alpha=(0.0, 0.0, 0.0), r=(0.0, 0.0, 1.5), **kw) -> Pipeline:
    q = tuple(float(v) for v in euler_to_quat_xyzw(np.asarray(alpha, float)))
    return Pipeline(PipelineConfig(given_pose=(tuple(r), q), **kw), MarkerMap.grid())


def at_rest(t: float, alpha=(0.0, 0.0, 0.0), cfg: EstimatorConfig | None = None) -> ImuSample:
    """An IMU reading at rest at attitude alpha (specific force -g_G in B, in the IMU frame)."""
    cfg = cfg or EstimatorConfig.default()
    f_B = euler_to_D(np.asarray(alpha, float)) @ np.array([0.0, 0.0, G])
    return ImuSample(t, cfg.D_BI.T @ f_B, np.zeros(3))


# ---- 1, 2: IMU values and stamps ----------------------------------------------------------------
@pytest.mark.parametrize("accel, gyro, reason", [
    ([np.nan, 0.0, G], [0.0, 0.0, 0.0], "imu_non_finite"),
    ([0.0, 0.0, G], [0.0, -np.inf, 0.0], "imu_non_finite"),
    ([0.0, 0.0, 50.1 * G], [0.0, 0.0, 0.0], "imu_accel_out_of_range"),
    ([0.0, 0.0, G], [20.3, 0.0, 28.6], "imu_gyro_out_of_range"),      # |w| = 35.07 rad/s
])
def test_bad_imu_values_are_rejected_counted_and_leave_the_state(accel, gyro, reason):
    pipe = given_pose_pipeline()
    for k in range(5):
        assert pipe.add_imu(at_rest(0.005 * k)) is not None
    before = pipe.fusion.estimate()
    assert pipe.add_imu(ImuSample(0.025, np.array(accel), np.array(gyro))) is None
    after = pipe.fusion.estimate()
    assert after.t == before.t
    np.testing.assert_array_equal(after.x, before.x)
    np.testing.assert_array_equal(after.P, before.P)
    _, _, values = pipe.status()
    assert values[f"filter.{reason}"] == 1 and pipe.rejection_counts()[f"filter.{reason}"] == 1
    out = pipe.add_imu(at_rest(0.025))            # the same stamp, good values: used
    assert out is not None and np.all(np.isfinite(out.x))


def test_imu_stamps_duplicate_out_of_order_and_gaps_have_defined_behaviour():
    pipe = given_pose_pipeline()
    for k in range(11):
        pipe.add_imu(at_rest(0.005 * k))
    assert pipe.add_imu(at_rest(0.05)) is None                 # duplicate: dropped
    assert pipe.add_imu(at_rest(0.04)) is None                 # 10 ms back: dropped
    out = pipe.add_imu(at_rest(0.55))                          # 0.5 s gap: bridged in steps
    assert out is not None and np.all(np.isfinite(out.x)) and out.stamp_ns == pipe.time.ns(0.55)
    _, _, v = pipe.status()
    assert (v["filter.imu_duplicate_stamp"], v["filter.imu_out_of_order"], v["filter.imu_gap"]) \
        == (1, 1, 1)
    assert v.get("filter.resets", 0) == 0 and pipe.fusion.initialized
    # longer than time.max_imu_gap (1 s): reset, with the reason as an event, then (given pose)
    # started again from that pose
    pipe.new_events()
    assert pipe.add_imu(at_rest(2.0)) is not None
    ev = pipe.new_events()
    assert [e.kind for e in ev] == ["reset", "set_pose"] and "no IMU data for 1.450 s" in ev[0].message


def test_time_jump_back_resets_and_says_so():
    pipe = given_pose_pipeline()
    for k in range(400):
        pipe.add_imu(at_rest(5.0 + 0.005 * k))
    pipe.new_events()
    pipe.add_imu(at_rest(1.0))                                 # the bag restarted
    ev = pipe.new_events()
    assert [e.kind for e in ev] == ["reset", "set_pose"] and "time jumped back by 5.995 s" in ev[0].message
    assert pipe.status()[2]["filter.resets"] == 1
    out = pipe.add_imu(at_rest(1.005))                         # running again from the given pose
    assert out is not None and out.stamp_ns == pipe.time.ns(1.005)


# ---- 4, 5: images and camera_info ---------------------------------------------------------------
@pytest.fixture(scope="module")
def floor_image():
    cam = CameraModel.from_fov()
    img = FloorRenderer(MarkerMap.grid(), cam, seed=3).render(DOWN, np.array([0.1, 0.2, 1.5]))
    return cam, img


def test_bad_images_are_rejected_with_the_reason_and_counted_in_the_diagnostics(floor_image):
    cam, img = floor_image
    pipe = Pipeline(EstimatorConfig.default(), MarkerMap.grid(), camera=cam)
    wrong = cv.mono_to_image(img, 1_000, "cam")
    wrong.encoding = "yuv422"
    zero = cv.mono_to_image(img, 2_000, "cam")
    zero.width = zero.height = zero.step = 0
    zero.data = b""
    cut = cv.mono_to_compressed(img, 3_000, "cam", "png")
    cut.data = bytes(cut.data)[: len(cut.data) // 2]
    empty = cv.mono_to_compressed(img, 4_000, "cam", "png")
    empty.data = b""
    assert feed.image_mono(pipe, wrong, False) is None
    assert feed.image_mono(pipe, zero, False) is None
    assert feed.image_mono(pipe, cut, True) is None
    assert feed.image_mono(pipe, empty, True) is None
    small = cv.mono_to_image(img[:240, :320], 5_000, "cam")
    t, mono, camera = feed.image_mono(pipe, small, False)
    with pytest.raises(InputRejected, match="image_size_mismatch: image is 320x240, camera_info "
                                            "says 640x480"):
        pipe.measure(t, mono, camera)
    _, _, v = pipe.status()
    assert (v["image_bad_encoding"], v["image_zero_size"], v["image_undecodable"],
            v["image_size_mismatch"], v["images_received"]) == (1, 2, 1, 1, 5)
    assert set(pipe.rejection_counts()) >= {"image_bad_encoding", "image_zero_size",
                                            "image_undecodable", "image_size_mismatch"}
    # a good image after them is used
    t, mono, camera = feed.image_mono(pipe, cv.mono_to_image(img, 6_000, "cam"), False)
    frame, report = pipe.measure(t, mono, camera)
    assert len(frame.observations) >= 4 and report.error == ""


def test_images_before_camera_info_are_counted_and_the_file_is_used_when_given(floor_image):
    cam, img = floor_image
    pipe = pipeline_from_params(load_params_file(None))          # no camera_info_file
    pipe.add_imu(at_rest(0.0))
    got = feed.image_mono(pipe, cv.mono_to_image(img, 1_000, "cam"), False)
    assert got[2] is None
    with pytest.raises(InputRejected, match="image_no_camera_info"):
        pipe.measure(*got)
    assert pipe.counters["image_no_camera_info"] == 1
    assert pipe.status()[1] == "waiting for /camera/camera_info"
    values = dict(load_params_file(None), camera_info_file=str(package_config_file("camera_info.yaml")))
    with_file = pipeline_from_params(values)
    assert with_file.camera is not None
    frame, _ = with_file.measure(*feed.image_mono(with_file, cv.mono_to_image(img, 1, "c"), False))
    assert len(frame.observations) >= 4


def test_a_changed_camera_info_rebuilds_the_measurer_and_a_bad_one_is_rejected(floor_image):
    cam, img = floor_image
    pipe = Pipeline(EstimatorConfig.default(), MarkerMap.grid())
    assert feed.camera_info(pipe, cv.camera_model_to_info(cam, 0, "cam")) is True
    assert feed.camera_info(pipe, cv.camera_model_to_info(cam, 1, "cam")) is False   # same: kept
    f1, _ = pipe.measure(0.0, img)
    narrow = CameraModel.from_fov(640, 480, 80.0)               # fx 381 -> 381 * tan45/tan40
    assert feed.camera_info(pipe, cv.camera_model_to_info(narrow, 2, "cam")) is True
    f2, _ = pipe.measure(0.1, img)
    z1 = {o.marker_id: o.r_C_iC[2] for o in f1.observations}
    z2 = {o.marker_id: o.r_C_iC[2] for o in f2.observations}
    common = sorted(set(z1) & set(z2))
    assert len(common) >= 4
    ratio = np.array([z2[i] / z1[i] for i in common])
    np.testing.assert_allclose(ratio, narrow.fx / cam.fx, rtol=0.01)   # the new model is used
    assert pipe.counters["camera_info_set"] == 1 and pipe.counters["camera_info_changes"] == 1
    half = cv.camera_model_to_info(CameraModel.from_fov(320, 240, 90.0), 3, "cam")
    assert feed.camera_info(pipe, half) is True
    with pytest.raises(InputRejected, match="image_size_mismatch"):
        pipe.measure(0.2, img)
    bad = cv.camera_model_to_info(cam, 4, "cam")
    bad.k = [0.0] * 9
    assert feed.camera_info(pipe, bad) is None
    assert pipe.counters["camera_info_uncalibrated"] == 1 and pipe.camera.width == 320


# ---- 6: markers the vision rejects, in the diagnostics --------------------------------------------
def test_unmapped_duplicate_and_out_of_range_markers_are_counted_in_the_diagnostics():
    mm = MarkerMap.grid(5, 5, 0.5, 0.2)
    cam = CameraModel.from_fov()
    pipe = Pipeline(EstimatorConfig.default(), mm, camera=cam)
    m = MarkerMeasurer(mm, cam, MeasurementConfig(max_range_m=2.0))

    def det(z, ids):
        ids = np.asarray(ids)
        _, uv, _ = true_corners_px(mm, cam, DOWN, np.array([0.0, 0.0, z]), ids=ids)
        return Detections(ids, uv, np.ones(len(ids), bool), unmapped_ids=(999, 1234))

    for t, d in ((0.0, det(1.5, [12, 12, 13])), (0.1, det(2.5, [12]))):
        frame, report = m.measure(t, d)
        pipe.add_frame(frame, report)
    _, _, v = pipe.status()
    assert (v["markers_rejected.unmapped"], v["markers_rejected.duplicate"],
            v["markers_rejected.too_far"]) == (4, 2, 1)
    assert v["markers_measured"] == 1 and v["markers_seen"] == 8


# ---- 7: a map entry wrong by 0.5 m, on rendered images ------------------------------------------
@pytest.fixture(scope="module")
def rendered_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "sim.mcap"
    assert cli_main(["simulate", "--duration", "3.0", "--out", str(out), "--quiet"]) == 0
    with BagReader(out) as r:
        msgs = [(m.topic, m.decode()) for m in r.messages()]
    return out, msgs


def feed_messages(pipe: Pipeline, msgs) -> dict[int, np.ndarray]:
    """The bag's messages through the pipeline as the node feeds them; position by stamp."""
    est = {}
    for topic, msg in msgs:
        if topic == "/imu/data":
            out = pipe.add_imu(feed.imu_sample(pipe, msg))
            if out is not None:
                est[out.stamp_ns] = out.x[0:3].copy()
        elif topic == "/camera/camera_info":
            feed.camera_info(pipe, msg)
        elif topic == "/camera/image_raw":
            got = feed.image_mono(pipe, msg, False)
            frame, report = pipe.measure(*got)
            pipe.add_frame(frame, report)
    return est


def test_rendered_map_entry_wrong_by_half_a_metre_is_gated_every_time(rendered_bag, tmp_path):
    _, msgs = rendered_bag
    truth = {cv.stamp_to_ns(m.header.stamp): np.array([m.pose.pose.position.x,
                                                       m.pose.pose.position.y,
                                                       m.pose.pose.position.z])
             for t, m in msgs if t == "/ground_truth/odom"}
    nominal = feed_messages(pipeline_from_params(load_params_file(None)), msgs)
    # the marker seen most often
    probe = pipeline_from_params(load_params_file(None))
    seen: dict[int, int] = {}
    probe.fusion.on_frame_update = lambda fu: [seen.__setitem__(r.marker_id, seen.get(r.marker_id, 0) + 1)
                                               for r in fu.results]
    feed_messages(probe, msgs)
    bad = max(seen, key=seen.get)
    data = yaml.safe_load(package_config_file("markers.yaml").read_text())
    data["markers"][bad]["position"][0] += 0.5
    map_file = tmp_path / "map.yaml"
    map_file.write_text(yaml.safe_dump(data))
    pipe = pipeline_from_params(dict(load_params_file(None), marker_map=str(map_file)))
    verdicts = []

    def log(fu):
        pipe._record_update(fu)
        verdicts.extend(r.accepted for r in fu.results if r.marker_id == bad)
    pipe.fusion.on_frame_update = log
    est = feed_messages(pipe, msgs)
    assert len(verdicts) >= seen[bad] - 3 and not any(verdicts)     # gated every time
    assert pipe.status()[2]["markers_rejected.marker_gated"] >= len(verdicts)
    common = sorted(set(est) & set(nominal) & set(truth))
    assert len(common) > 0.9 * len(nominal)

    def rmse(e):
        d = np.array([e[k] - truth[k] for k in common])
        return float(np.sqrt((d ** 2).sum(1).mean()))
    assert rmse(est) < 2.0 * rmse(nominal) + 1e-3, (rmse(est), rmse(nominal))


# ---- 8: markers lost for 5 s: the diagnostics follow the policy --------------------------------
def test_five_seconds_without_markers_warn_then_error_then_ok_and_reconverged():
    """The filter-level side (3 sigma, covariance growth) is test/sim/test_faults.py; here the
    pipeline's diagnostics: OK, WARN after diagnostics.warn_after, ERROR after error_after,
    OK again at the first frame back, and the error back to its level within 1 s."""
    run = simulate(ScenarioConfig(trajectory="figure8", duration=14.0, seed=2,
                                  camera_outages=((6.0, 11.0),)))
    pipe = Pipeline(PipelineConfig(warn_after_s=0.5, error_after_s=2.0), MarkerMap.grid())
    rows = []                       # t, level, time_since_marker_update, |error|, sigma_max
    k = -1
    for item in run.events():
        if isinstance(item, MarkerFrame):
            pipe.add_frame(item)
            continue
        k += 1
        out = pipe.add_imu(item)
        if out is None or k % 5:
            continue
        level, message, v = pipe.status()
        err = out.x[0:3] - run.true_state(k)[0:3]
        sig = np.sqrt(np.diag(out.P)[0:3])
        rows.append((item.t, level, v["time_since_marker_update"], np.linalg.norm(err),
                     np.all(np.abs(err) <= 3 * sig), sig.max(), message))
    t = np.array([r[0] for r in rows])
    level = np.array([r[1] for r in rows])
    tsm = np.array([r[2] for r in rows])
    err = np.array([r[3] for r in rows])
    in3 = np.array([r[4] for r in rows])
    sig = np.array([r[5] for r in rows])
    expect = np.where(tsm > 2.0, ERROR, np.where(tsm > 0.5, WARN, OK))
    np.testing.assert_array_equal(level, expect)                 # the policy, at every check
    out = (t > 6.0) & (t < 11.0)
    first_warn = t[out & (level == WARN)].min()
    first_error = t[out & (level == ERROR)].min()
    last = max(f.t for f in run.frames if f.t < 6.0 and f.observations)   # last frame before
    assert 0.5 < first_warn - last <= 0.53 and 2.0 < first_error - last <= 2.03
    assert np.all(level[(t > 8.1) & (t < 11.0)] == ERROR)
    assert any("no marker update for" in r[6] for r in rows if r[1] == ERROR)
    assert np.all(level[(t > 11.05) & (t < 14.0)] == OK)        # back at the first frames
    assert np.mean(in3[out]) >= 0.95 and sig[out].max() > 10 * sig[(t > 3) & (t < 6)].max()
    steady = np.sqrt(np.mean(err[(t > 3.0) & (t < 6.0)] ** 2))
    assert np.sqrt(np.mean(err[t >= 12.0] ** 2)) < 3 * steady + 1e-3


# ---- 9: the Euler singularity -------------------------------------------------------------------
def test_near_the_euler_singularity_no_nan_is_published_and_the_diagnostics_warn():
    cfg = EstimatorConfig.default()
    alpha = np.array([0.0, math.radians(89.7), 0.3])
    r_B = np.array([0.0, 0.0, 1.5])
    pipe = given_pose_pipeline(alpha, r_B)
    x_true = np.zeros(15)
    x_true[0:3], x_true[6:9] = r_B, alpha
    D_BG = euler_to_D(alpha)
    axis_G = D_BG.T @ cfg.D_CB.T @ np.array([0.0, 0.0, 1.0])     # optical axis in G
    side = np.cross(axis_G, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis_G)
    centre = r_B + 2.0 * axis_G                                 # a wall 2 m ahead of the camera
    r_G = np.array([centre + a * side + b * up for a, b in ((-0.6, -0.4), (0.6, -0.4), (0.0, 0.5),
                                                             (0.5, 0.4))])
    rng = np.random.default_rng(5)
    R = np.eye(3) * 0.002 ** 2
    outs = []
    for k in range(400):                                        # 2 s at 200 Hz, frames at 20 Hz
        t = 0.005 * k
        out = pipe.add_imu(at_rest(t, alpha, cfg))
        assert out is not None
        outs.append(out)
        if k % 10 == 5:
            y = h_markers(x_true, r_G, cfg.D_CB, cfg.r_B_CB)
            pipe.add_frame(MarkerFrame(t, tuple(MarkerObservation(i, y[i] + rng.normal(0, 0.002, 3),
                                                                   R, r_G[i]) for i in range(4))))
    for out in outs:
        assert np.all(np.isfinite(out.x)) and np.all(np.isfinite(out.P))
        assert feed.odometry_values(pipe, out) is not None                    # publishable
    level, message, v = pipe.status()
    assert level == WARN and "Euler singularity" in message and "89." in message
    assert v["filter.near_euler_singularity"] > 100 and v["markers_accepted"] > 50
    assert np.linalg.norm(outs[-1].x[0:3] - r_B) < 0.01
    np.testing.assert_allclose(euler_to_D(outs[-1].x[6:9]), D_BG, atol=5e-3)


# ---- 10: a damaged bag for fiducial_ins run -------------------------------------------------------
def test_run_over_a_bag_with_a_zeroed_chunk_stops_clearly_with_a_valid_output(rendered_bag,
                                                                              tmp_path, capsys):
    """(A cut-off bag: test_pipeline.py::test_truncated_input_gives_a_clear_error_and_a_valid_output.)"""
    bag, _ = rendered_bag
    data = bytearray(bag.read_bytes())
    n = len(data)
    data[n // 2: n // 2 + n // 8] = bytes(n // 8)
    bad = tmp_path / "zeroed.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    code = cli_main(["run", str(bad), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and "is damaged" in err and "Traceback" not in err
    with BagReader(out) as r:
        assert not r.truncated
        n_odom = sum(1 for m in r.messages(["/fiducial_ins/odom"]))
    assert 0 < n_odom < 601
