"""The direct CDR codecs against rclpy's (de)serialisation, field for field.

Byte equality is not the test: rclpy (Fast CDR) leaves its alignment padding uninitialised, so
the encoders' bytes are checked by deserialising them with rclpy (and rosbags, the third-party
reader), and the decoders are fed rclpy's bytes.
"""
from __future__ import annotations

import struct

import numpy as np
import pytest
from nav_msgs.msg import Odometry, Path
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image, Imu

from fiducial_ins_ros.core.rotations import euler_to_quat_xyzw
from fiducial_ins_ros.core.state import N_STATE
from fiducial_ins_ros.io.cdr import CdrError, OdometryEncoder, PathEncoder, decode_image, decode_imu
from fiducial_ins_ros.ros import conversions as cv


def _state(rng):
    x = rng.normal(size=N_STATE)
    A = rng.normal(size=(N_STATE, N_STATE)) * 1e-2
    return x, A @ A.T + 1e-6 * np.eye(N_STATE)


@pytest.mark.parametrize("frames", [("map", "base_link"), ("world", "b"), ("odom_frame_x", "")])
def test_odometry_encoder_reads_back_in_rclpy_and_rosbags(frames):
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(1)
    enc = OdometryEncoder(*frames)
    store = get_typestore(Stores.ROS2_JAZZY)
    for k in range(5):
        x, P = _state(rng)
        v = cv.odometry_values(x, P, rng.normal(size=3), 1e-6)
        stamp = 1_700_000_000_123_456_789 + k * 1_000_000
        data = enc.encode(stamp, v)
        ref = cv.values_to_odometry(stamp, v, *frames)
        assert len(data) == len(serialize_message(ref))
        back = deserialize_message(data, Odometry)
        assert (back.header.frame_id, back.child_frame_id) == frames
        assert cv.stamp_to_ns(back.header.stamp) == stamp
        np.testing.assert_array_equal(cv.odometry_to_record(back).as_vector(),
                                      cv.odometry_to_record(ref).as_vector())
        rb = store.deserialize_cdr(data, "nav_msgs/msg/Odometry")
        np.testing.assert_array_equal(rb.pose.covariance, v[7:43])
        np.testing.assert_array_equal(rb.twist.covariance, v[49:85])


def test_odometry_values_match_the_message_builder_and_the_jacobian():
    rng = np.random.default_rng(2)
    x, P = _state(rng)
    x[7] = 0.4                                   # away from the Euler singularity
    v = cv.odometry_values(x, P, [0.1, 0.2, 0.3], 1e-6)
    np.testing.assert_array_equal(v[0:3], x[0:3])
    np.testing.assert_allclose(v[3:7], euler_to_quat_xyzw(x[6:9]), atol=1e-15)
    J = cv.attitude_rotvec_jacobian(x[6:9])
    np.testing.assert_allclose(v[7:43].reshape(6, 6)[3:, 3:], J @ P[6:9, 6:9] @ J.T, rtol=1e-12,
                               atol=1e-18)
    assert cv.odometry_values(x, None, [0, 0, 0])[7:43].tolist() == [0.0] * 36


def test_path_encoder_reads_back():
    rng = np.random.default_rng(3)
    for frame in ("map", "ab", "a_longer_frame"):
        enc = PathEncoder(frame)
        for n in (0, 1, 2, 7):
            stamps = 1_000_000_000 * np.arange(n) + 123
            poses = rng.normal(size=(n, 7))
            back = deserialize_message(enc.encode(5_000_000_017, stamps, poses), Path)
            assert back.header.frame_id == frame and cv.stamp_to_ns(back.header.stamp) == 5_000_000_017
            assert len(back.poses) == n
            for k, ps in enumerate(back.poses):
                assert ps.header.frame_id == frame and cv.stamp_to_ns(ps.header.stamp) == stamps[k]
                p, o = ps.pose.position, ps.pose.orientation
                assert [p.x, p.y, p.z, o.x, o.y, o.z, o.w] == poses[k].tolist()


def test_decode_imu_and_image_from_rclpy_bytes():
    for frame in ("imu", "imu_link", "x"):
        msg = cv.sample_to_imu([0.1, -0.2, 9.8], [0.01, 0.02, -0.03], 1_700_000_001_000_000_007, frame)
        stamp, acc, gyr = decode_imu(serialize_message(msg))
        assert stamp == 1_700_000_001_000_000_007
        assert acc == (0.1, -0.2, 9.8) and gyr == (0.01, 0.02, -0.03)
    img = np.arange(12 * 10, dtype=np.uint8).reshape(12, 10)
    for frame in ("cam", "camera_optical", "c0"):
        m = cv.mono_to_image(img, 77, frame)
        f = decode_image(serialize_message(m))
        assert (f.stamp_ns, f.height, f.width, f.encoding, f.step) == (77, 12, 10, "mono8", 10)
        np.testing.assert_array_equal(f.data.reshape(12, 10), img)
    bgr = Image(height=2, width=3, encoding="bgr8", step=9, data=bytes(range(18)))
    f = decode_image(serialize_message(bgr))
    assert (f.encoding, f.step, f.data.tolist()) == ("bgr8", 9, list(range(18)))


def test_decoders_reject_truncated_and_foreign_bytes():
    imu = serialize_message(Imu())
    for cut in (0, 3, 10, 20, len(imu) - 1):
        with pytest.raises(CdrError):
            decode_imu(imu[:cut])
    with pytest.raises(CdrError, match="little-endian"):
        decode_imu(b"\x00\x00\x00\x00" + imu[4:])           # big-endian encapsulation
    img = serialize_message(cv.mono_to_image(np.zeros((4, 4), np.uint8), 1, "cam"))
    for cut in (5, 30, len(img) - 1):
        with pytest.raises(CdrError):
            decode_image(img[:cut])


def test_without_stamp_compares_messages_apart_from_their_stamp():
    from fiducial_ins_ros.io.cdr import without_stamp

    head, rest = b"\x00\x01\x00\x00", b"\x04\x00\x00\x00cam\x00" + bytes(range(40))
    a = head + struct.pack("<iI", 1, 2) + rest
    b = head + struct.pack("<iI", 1_700_000_000, 999) + rest
    c = head + struct.pack("<iI", 1, 2) + rest[:-1] + b"\xff"
    assert a != b and without_stamp(a) == without_stamp(b) != without_stamp(c)


# ---- the bias and per-image records ----------------------------------------------------------
def test_imu_bias_encoder_reads_back_in_rclpy_and_rosbags():
    from rosbags.typesys import Stores, get_typestore

    from fiducial_ins_ros.core.state import BIAS_ACC, BIAS_GYR
    from fiducial_ins_ros.io.cdr import ImuBiasEncoder

    store = get_typestore(Stores.ROS2_JAZZY)
    rng = np.random.default_rng(4)
    for frame in ("base_link", "b", "body_frame_x"):
        enc = ImuBiasEncoder(frame)
        x, P = _state(rng)
        v = cv.imu_bias_values(x, P)
        data = enc.encode(1_700_000_000_000_000_123, v)
        for back in (deserialize_message(data, Imu),
                     store.deserialize_cdr(data, "sensor_msgs/msg/Imu")):
            assert back.header.frame_id == frame
            assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_700_000_000, 123)
            w, a = back.angular_velocity, back.linear_acceleration
            assert [w.x, w.y, w.z] == x[BIAS_GYR].tolist()
            assert [a.x, a.y, a.z] == x[BIAS_ACC].tolist()
            np.testing.assert_array_equal(np.reshape(back.angular_velocity_covariance, (3, 3)),
                                          P[BIAS_GYR, BIAS_GYR])
            np.testing.assert_array_equal(np.reshape(back.linear_acceleration_covariance, (3, 3)),
                                          P[BIAS_ACC, BIAS_ACC])
            assert back.orientation_covariance[0] == -1.0 and back.orientation.w == 1.0
    x[10] = np.nan
    assert cv.imu_bias_values(x, P) is None


def test_frame_update_encoder_reads_back_with_its_labelled_layout():
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Float64MultiArray

    from fiducial_ins_ros.io.cdr import FRAME_UPDATE_FIELDS, FrameUpdateEncoder

    enc = FrameUpdateEncoder()
    values = np.array([1_700_000_000, 999_999_999, 9, 7, 2, 18.5, 21, np.nan])
    data = enc.encode(values)
    store = get_typestore(Stores.ROS2_JAZZY)
    for back in (deserialize_message(data, Float64MultiArray),
                 store.deserialize_cdr(data, "std_msgs/msg/Float64MultiArray")):
        assert back.layout.dim[0].label.split(",") == list(FRAME_UPDATE_FIELDS)
        assert back.layout.dim[0].size == len(FRAME_UPDATE_FIELDS) == len(back.data)
        np.testing.assert_array_equal(np.asarray(back.data), values)


# ---- decoders that cannot be crashed ---------------------------------------------------------
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def _valid_records() -> list[bytes]:
    img = cv.mono_to_image(np.arange(6 * 5, dtype=np.uint8).reshape(6, 5), 123, "camera_optical")
    return [serialize_message(img), serialize_message(cv.sample_to_imu([0.1, 0.2, 9.8],
                                                                       [0.0, 0.1, 0.2], 5, "imu")),
            serialize_message(Image(height=2, width=3, encoding="bgr8", step=9,
                                    data=bytes(range(18))))]


def _decode_all(data: bytes) -> None:
    """Every decoder on ``data``: a result or a CdrError, nothing else."""
    from fiducial_ins_ros.io.cdr import without_stamp

    without_stamp(data)
    for decode in (decode_imu, decode_image):
        try:
            decode(data)
        except CdrError:
            pass


def test_an_image_cut_right_after_its_encoding_is_a_cdr_error():
    """The bug found by fuzzing: an IndexError where the is_bigendian byte should be."""
    data = _valid_records()[0]
    n = struct.unpack_from("<I", data, 4 + 8 + 4 + 16 + 8)[0]      # after frame, height, width
    cut = 4 + 8 + 4 + 16 + 8 + 4 + n
    with pytest.raises(CdrError, match="after its encoding"):
        decode_image(data[:cut])


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2), st.data())
def test_decoders_raise_only_cdr_error_on_truncations(which, data):
    raw = _valid_records()[which]
    _decode_all(raw[:data.draw(st.integers(0, len(raw)))])


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)),
                                   min_size=1, max_size=8))
def test_decoders_raise_only_cdr_error_on_bit_flips(which, flips):
    raw = bytearray(_valid_records()[which])
    for pos, bit in flips:
        raw[pos % len(raw)] ^= 1 << bit
    _decode_all(bytes(raw))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2), st.integers(0, 80), st.integers(0, 2 ** 32 - 1), st.binary(max_size=64))
def test_decoders_raise_only_cdr_error_on_random_lengths_and_bytes(which, at, length, tail):
    """Any uint32 written over any aligned field (string and sequence lengths among them), and
    random bytes after a valid header."""
    raw = bytearray(_valid_records()[which])
    pos = 4 + (4 * at) % (len(raw) - 8)
    raw[pos:pos + 4] = struct.pack("<I", length)
    _decode_all(bytes(raw))
    _decode_all(b"\x00\x01\x00\x00" + tail)
