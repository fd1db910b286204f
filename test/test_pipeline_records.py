"""What `fiducial_ins run` records besides the odometry, a user's own topic names, the outputs
checked before any work, and malformed messages counted instead of ending the run.

One 3 s rendered-image bag from the simulator, written once per module, run once (``ran``).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from fiducial_ins_ros.cli import main as cli_main
from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.errors import BagError, ConfigError
from fiducial_ins_ros.io.bag import BagReader, BagWriter
from fiducial_ins_ros.io.cdr import FRAME_UPDATE_FIELDS
from fiducial_ins_ros.offline import RUN_OUTPUT_TOPICS, load_params_file, parse_remaps, run_bag

DURATION = 3.0
STORE = get_typestore(Stores.ROS2_JAZZY)


def _by_topic(path) -> dict[str, list]:
    """topic -> [(log time [ns], message decoded with rosbags)] of a bag."""
    out: dict[str, list] = {}
    with BagReader(path) as r:
        for m in r.messages():
            out.setdefault(m.topic, []).append((m.log_time_ns,
                                                STORE.deserialize_cdr(m.data, m.msgtype)))
    return out


def _copy(src, dst, rename: dict[str, str] | None = None, damage=None) -> None:
    """Copy a bag's messages as bytes, topics renamed; ``damage(topic, k, data)`` may return
    other bytes for the k-th message of a topic."""
    rename = rename or {}
    counts: dict[str, int] = {}
    with BagReader(src) as r, BagWriter(dst) as w:
        for m in r.messages():
            k = counts.get(m.topic, 0)
            counts[m.topic] = k + 1
            data = damage(m.topic, k, m.data) if damage is not None else m.data
            w.write_raw(rename.get(m.topic, m.topic), m.msgtype, data, m.log_time_ns)


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "sim.mcap"
    assert cli_main(["simulate", "--duration", str(DURATION), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def ran(sim_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out.mcap"
    s = run_bag(sim_bag, out, progress=False)
    assert s.error == ""
    return s, out, _by_topic(out)


def test_run_records_diagnostics_biases_and_per_image_updates(ran):
    s, out, msgs = ran
    with BagReader(out) as r:
        topics = r.topics()
    assert {t: topics[t] for t in RUN_OUTPUT_TOPICS} == RUN_OUTPUT_TOPICS
    # /diagnostics: once per second of bag time, plus the state at the end
    diag = msgs["/diagnostics"]
    assert len(diag) == s.diagnostics and int(DURATION) + 1 <= len(diag) <= int(DURATION) + 2
    assert np.all(np.diff([t for t, _ in diag[:-1]]) >= 1_000_000_000)
    last = {kv.key: kv.value for kv in diag[-1][1].status[0].values}
    assert diag[-1][1].status[0].name == "fiducial_ins: estimator"
    assert last["level"] == "OK" and int(last["markers_accepted"]) == s.markers_accepted
    rates = [float({kv.key: kv.value for kv in m.status[0].values}["rate.imu_received_hz"])
             for _, m in diag[1:-1]]
    assert rates and all(abs(r - 200.0) < 10.0 for r in rates)     # per second of bag time
    assert int(last["states_out"]) == s.odom
    # per-image update results: one per applied image, columns as documented
    fu = msgs["/fiducial_ins/frame_updates"]
    assert len(fu) == s.frame_updates > 0.9 * s.images
    assert fu[0][1].layout.dim[0].label == ",".join(FRAME_UPDATE_FIELDS)
    a = np.array([m.data for _, m in fu])
    col = {name: a[:, k] for k, name in enumerate(FRAME_UPDATE_FIELDS)}
    stamps = (col["stamp_sec"] * 1e9 + col["stamp_nanosec"]).astype(np.int64)
    assert np.array_equal(stamps, [t for t, _ in fu])       # log time = the image's stamp
    assert col["accepted"].sum() == s.markers_accepted     # the start-up fix is no update
    assert col["gated"].sum() == s.rejections.get("markers_rejected.marker_gated", 0)
    # the defaults' measurement: every rendered marker carries its corners (8 dof) or not (3)
    dof = 8 if EstimatorConfig.default().update_measurement == "corners" else 3
    assert np.array_equal(col["nis_dof"], dof * col["accepted"])
    assert np.all(col["accepted"] + col["gated"] <= col["markers"])
    ok = col["accepted"] > 0
    assert np.all(col["nis_accepted"][ok] > 0) and np.all(col["nis_max"][ok] > 0)
    # mean NIS per dof below 1 on this ideal bag: the defaults are for real IMUs (20x the
    # simulated datasheet noise), so the prediction is cautious; never overconfident
    assert 0.05 < col["nis_accepted"][ok].sum() / col["nis_dof"][ok].sum() < 3.0
    # the bias estimates: after each applied image, as sensor_msgs/Imu
    bias = msgs["/fiducial_ins/imu_bias"]
    assert len(bias) == s.bias_messages == s.frame_updates
    odom_stamps = {t for t, _ in msgs["/fiducial_ins/odom"]}
    for t, m in bias:
        assert m.header.frame_id == "base_link" and m.orientation_covariance[0] == -1.0
        assert t == m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
        for cov in (m.linear_acceleration_covariance, m.angular_velocity_covariance):
            C = np.reshape(cov, (3, 3))
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert {t for t, _ in bias} <= odom_stamps | {t for t, _ in fu} | {
        t + 2_500_000 for t, _ in fu}          # the estimate's stamp: an IMU stamp
    # the sim's true biases, copied from the input, in the same layout: the gyro bias estimate
    # converges to them (after the first second)
    truth = msgs["/ground_truth/imu_bias"]
    t_truth = np.array([t for t, _ in truth])
    assert len(truth) == len(range(0, s.imu, 10))
    late = [(t, m) for t, m in bias if t >= bias[0][0] + 1_000_000_000]
    assert len(late) > 30
    for t, m in late:
        tm = truth[int(np.argmin(np.abs(t_truth - t)))][1]      # within 25 ms
        assert np.all(np.asarray(tm.angular_velocity_covariance) == 0)
        e = np.array([m.angular_velocity.x - tm.angular_velocity.x,
                      m.angular_velocity.y - tm.angular_velocity.y,
                      m.angular_velocity.z - tm.angular_velocity.z])
        sig = np.sqrt(np.diagonal(np.reshape(m.angular_velocity_covariance, (3, 3))))
        assert np.all(np.abs(e) < 4 * sig), (e, sig)


def test_run_summary_says_what_happened(ran, sim_bag, tmp_path, capsys):
    s, _, msgs = ran
    text = s.text()
    assert f"{s.markers_accepted} accepted" in text and "rejected by reason:" in text
    assert "resets 0" in text and "recoveries" in text
    first_odom = msgs["/fiducial_ins/odom"][0][0]
    assert s.first_odom_ns == first_odom
    assert s.first_marker_image_ns is not None and s.first_marker_image_ns < first_odom
    assert f"first odometry {first_odom * 1e-9:.3f} s" in text
    assert cli_main(["run", str(sim_bag), "--out", str(tmp_path / "o.mcap"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "markers:" in out and "start: first image with a mapped marker" in out


def test_outputs_are_checked_before_any_work(sim_bag, tmp_path, monkeypatch, capsys):
    import fiducial_ins_ros.offline as offline

    def no_work(*a, **k):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(offline, "DetectorProcess", no_work)
    monkeypatch.setattr(offline, "pipeline_from_params", no_work)
    with pytest.raises(BagError, match="output folder .* does not exist"):
        run_bag(sim_bag, tmp_path / "no" / "o.mcap", progress=False)
    exists = tmp_path / "exists.mcap"
    exists.write_bytes(b"x")
    with pytest.raises(BagError, match="exists already.*--force"):
        run_bag(sim_bag, exists, progress=False)
    with pytest.raises(BagError, match="is the input"):
        run_bag(sim_bag, sim_bag, progress=False, force=True)
    not_a_bag = tmp_path / "folder"
    not_a_bag.mkdir()
    with pytest.raises(BagError, match="not a bag"):
        run_bag(sim_bag, not_a_bag, progress=False, force=True)
    assert not_a_bag.is_dir()
    # on the command line: one line, and no progress bar ran to 100 %
    assert cli_main(["run", str(sim_bag), "--out", str(tmp_path / "no" / "o.mcap")]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "100.0%" not in err and err.count("\n") == 1
    monkeypatch.undo()
    assert run_bag(sim_bag, exists, progress=False, force=True).error == ""   # replaced
    with BagReader(exists) as r:
        assert "/fiducial_ins/odom" in r.topics()


def test_a_users_topic_names_are_remapped(ran, sim_bag, tmp_path, capsys):
    s, _, msgs = ran
    names = {"/imu/data": "/mavros/imu/data", "/camera/image_raw": "/camera/color/image_raw",
             "/camera/camera_info": "/camera/color/camera_info",
             "/ground_truth/odom": "/mocap/odom"}
    own = tmp_path / "own.mcap"
    _copy(sim_bag, own, names)
    with pytest.raises(BagError, match="no /imu/data topic.*-r /imu/data:=TOPIC"):
        run_bag(own, tmp_path / "x.mcap", progress=False)
    out = tmp_path / "out.mcap"
    args = ["run", str(own), "--out", str(out), "--quiet"]
    for a, b in names.items():
        args += ["-r", f"{a}:={b}"]
    assert cli_main(args) == 0
    got = _by_topic(out)
    assert [t for t, _ in got["/fiducial_ins/odom"]] == [t for t, _ in msgs["/fiducial_ins/odom"]]
    assert len(got["/mocap/odom"]) == s.truth           # the truth under its own name
    a = np.array([m.pose.pose.position.x for _, m in got["/fiducial_ins/odom"]])
    b = np.array([m.pose.pose.position.x for _, m in msgs["/fiducial_ins/odom"]])
    assert np.array_equal(a, b)


def test_remapping_spelling_and_unknown_topics_are_clear_errors(sim_bag, tmp_path, capsys):
    assert parse_remaps(["/imu/data:=/a", " /camera/camera_info := /b "]) == {
        "/imu/data": "/a", "/camera/camera_info": "/b"}
    for bad in ("/imu/data=/a", ":=/a", "/imu/data:=", "/odom:=/a"):
        with pytest.raises(ConfigError):
            parse_remaps([bad])
    assert cli_main(["run", str(sim_bag), "--out", str(tmp_path / "o.mcap"), "-r",
                     "/imu:=/x"]) == 1
    assert "not a topic run reads" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="same topic"):
        run_bag(sim_bag, tmp_path / "o.mcap", progress=False,
                remap={"/imu/data": "/x", "/camera/camera_info": "/x"})


def test_malformed_messages_are_counted_and_the_run_goes_on(ran, sim_bag, tmp_path):
    """IMU records cut short, images cut right after their encoding string (the CDR decoder's
    old IndexError), a camera_info of garbage: each counted by reason, the rest runs."""
    import struct

    s0, _, _ = ran

    def damage(topic, k, data):
        if topic == "/imu/data" and k % 100 == 50:
            return data[:30]
        if topic == "/camera/image_raw" and k in (40, 60):
            n = struct.unpack_from("<I", data, 4 + 8)[0]        # header frame_id length
            o = 4 + ((12 + n + 3) & ~3) + 8                     # height, width
            (m,) = struct.unpack_from("<I", data, o)
            return data[:o + 4 + m]
        if topic == "/camera/camera_info" and k == 70:
            return data[:12] + b"\xff" * 40
        return data

    bad = tmp_path / "bad.mcap"
    _copy(sim_bag, bad, damage=damage)
    s = run_bag(bad, tmp_path / "out.mcap", progress=False)
    assert s.error == ""
    n_imu_bad = len(range(50, s.imu, 100))
    assert s.rejections["imu_malformed"] == n_imu_bad
    assert s.rejections["image_malformed"] == 2 and s.rejected_images == 2
    assert s.rejections["camera_info_malformed"] == 1
    assert s.odom >= s0.odom - n_imu_bad - 5
    assert "imu_malformed" in s.text()
    diag = _by_topic(tmp_path / "out.mcap")["/diagnostics"][-1][1].status[0]
    values = {kv.key: kv.value for kv in diag.values}
    assert values["imu_malformed"] == str(n_imu_bad) and values["image_malformed"] == "2"


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@functools.lru_cache(maxsize=1)
def _pipe():
    from fiducial_ins_ros.pipeline import pipeline_from_params

    return pipeline_from_params(load_params_file(None))


@settings(max_examples=200, deadline=None)
@given(st.booleans(), st.data())
def test_any_damage_to_an_imu_or_image_record_is_counted_or_decoded(is_imu, data):
    """What run does with each IMU and raw image record: a sample, or None with the reason
    counted; no other outcome (the fallback deserialiser included)."""
    import struct as _struct

    from rclpy.serialization import serialize_message

    from fiducial_ins_ros.io.bag import BagMessage
    from fiducial_ins_ros.offline import _raw_or_decoded
    from fiducial_ins_ros.ros import conversions as cv
    from fiducial_ins_ros.ros import feed

    pipe = _pipe()
    before = sum(n for k, n in pipe.counters.items() if k not in ("images_received",
                                                                   "imu_received"))
    if is_imu:
        raw = serialize_message(cv.sample_to_imu([0.0, 0.1, 9.8], [0.0, 0.0, 0.1], 7, "imu"))
        m_type, convert = "sensor_msgs/msg/Imu", feed.imu_sample
    else:
        raw = serialize_message(cv.mono_to_image(np.zeros((6, 5), np.uint8), 7, "cam"))
        m_type, convert = "sensor_msgs/msg/Image", lambda p, d: feed.image_mono(p, d, False)
    b = bytearray(raw[:data.draw(st.integers(0, len(raw)), label="cut")])
    for pos, bit in data.draw(st.lists(st.tuples(st.integers(0, 999), st.integers(0, 7)),
                                       max_size=4), label="flips"):
        if b:
            b[pos % len(b)] ^= 1 << bit
    if len(b) >= 8 and data.draw(st.booleans(), label="length"):
        at = data.draw(st.integers(0, len(b) - 4), label="at")
        b[at:at + 4] = _struct.pack("<I", data.draw(st.integers(0, 2 ** 32 - 1), label="n"))
    got = _raw_or_decoded(convert, pipe, BagMessage("/t", m_type, 0, bytes(b)), "x_malformed")
    rejected = sum(n for k, n in pipe.counters.items()
                   if k not in ("images_received", "imu_received")) - before
    assert (got is None) == (rejected == 1)


def test_the_estimated_time_offset_is_reported(sim_bag, tmp_path):
    """camera.estimate_time_offset: the run summary and the last /diagnostics carry t_d's
    estimate and sigma (this bag's camera is on time: t_d stays within its prior)."""
    params = {**load_params_file(None), "camera.estimate_time_offset": True}
    s = run_bag(sim_bag, tmp_path / "out.mcap", params=params, progress=False)
    assert s.error == "" and s.time_offset is not None
    mean, sigma = s.time_offset
    assert abs(mean) < 0.02 and 0.0 < sigma < 0.02               # prior: 0 +- 20 ms
    assert f"camera time offset estimated: {1e3 * mean:.2f} ms" in s.text()
    diag = _by_topic(tmp_path / "out.mcap")["/diagnostics"][-1][1].status[0]
    values = {kv.key: kv.value for kv in diag.values}
    assert float(values["time_offset_ms"]) == pytest.approx(1e3 * mean, abs=0.5)
    assert float(values["time_offset_sigma_ms"]) == pytest.approx(1e3 * sigma, abs=0.5)
    assert run_bag(sim_bag, tmp_path / "off.mcap", progress=False).time_offset is None
