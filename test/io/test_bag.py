"""rosbag2 mcap writing and reading: round trips, third-party readers, damage handling."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.errors import BagError
from fiducial_ins_ros.io.bag import BagReader, BagWriter, msgtype_of
from fiducial_ins_ros.ros import conversions as cv

N_IMU = 600


def _write(path, distro="jazzy") -> None:
    with BagWriter(path, distro=distro) as w:
        for k in range(N_IMU):
            ns = 1_000_000_000 + k * 5_000_000
            w.write("/imu/data", cv.sample_to_imu([0.0, 0.1 * k, 9.8], [0.0, 0.0, 0.001 * k], ns,
                                                  "imu"), ns)
            if k % 10 == 0:
                w.write("/camera/image_raw", cv.mono_to_image(np.full((480, 640), k % 256, np.uint8),
                                                              ns, "cam"), ns)


@pytest.fixture(scope="module")
def bag_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("bag") / "b.mcap"
    _write(p)
    return p


def test_msgtype_of():
    from sensor_msgs.msg import Imu

    assert msgtype_of(Imu()) == "sensor_msgs/msg/Imu" and msgtype_of(Imu) == "sensor_msgs/msg/Imu"


def test_round_trip_single_file(bag_file):
    assert bag_file.is_file() and not any(p.name.startswith(".bag-") for p in bag_file.parent.iterdir())
    with BagReader(bag_file) as r:
        assert r.topics() == {"/imu/data": "sensor_msgs/msg/Imu",
                              "/camera/image_raw": "sensor_msgs/msg/Image"}
        msgs = list(r.messages(["/imu/data"]))
    assert len(msgs) == N_IMU
    last = msgs[-1].decode()
    assert last.linear_acceleration.y == pytest.approx(0.1 * (N_IMU - 1))
    assert msgs[-1].log_time_ns == cv.stamp_to_ns(last.header.stamp)
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times)


def test_rosbags_reader_opens_it(bag_file):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag_file) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        img = next(ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in r.messages()
                   if c.topic == "/camera/image_raw")
    assert counts == {"/imu/data": N_IMU, "/camera/image_raw": N_IMU // 10}
    assert (img.width, img.height, img.encoding) == (640, 480, "mono8")


def test_mcap_ros2_reader_opens_it(bag_file):
    from mcap_ros2.reader import read_ros2_messages

    imu = [m for m in read_ros2_messages(str(bag_file), topics=["/imu/data"])]
    assert len(imu) == N_IMU
    assert imu[3].ros_msg.angular_velocity.z == pytest.approx(0.003)
    assert imu[3].schema.name == "sensor_msgs/msg/Imu"


def test_directory_bag_and_humble(tmp_path):
    d = tmp_path / "bagdir"
    _write(d, distro="humble")
    assert (d / "metadata.yaml").exists()
    assert "version: 8" in (d / "metadata.yaml").read_text()
    with BagReader(d) as r:
        assert sum(1 for _ in r.messages()) == N_IMU + N_IMU // 10


def test_output_exists_is_an_error(bag_file):
    with pytest.raises(BagError, match="exists already"):
        BagWriter(bag_file)


def test_truncated_bag_yields_what_is_there_then_a_clear_error(bag_file, tmp_path):
    data = bag_file.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = BagReader(cut)
    assert r.truncated
    got = []
    with pytest.raises(BagError, match="truncated or damaged after") as e:
        for m in r.messages():
            got.append(m)
    assert 0 < len(got) < N_IMU + N_IMU // 10
    assert "Traceback" not in str(e.value)
    assert got[-1].decode() is not None        # every yielded message is whole


def test_garbage_and_missing_files(tmp_path):
    g = tmp_path / "g.mcap"
    g.write_bytes(b"not a bag at all" * 4)
    with pytest.raises(BagError, match="cannot open bag"):
        BagReader(g)
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "none.mcap")


def test_writer_closed_on_error_leaves_a_valid_bag(tmp_path):
    p = tmp_path / "partial.mcap"
    with pytest.raises(RuntimeError):
        with BagWriter(p) as w:
            for k in range(50):
                w.write("/imu/data", cv.sample_to_imu([0, 0, 9.8], [0, 0, 0], k * 1000, "imu"), k * 1000)
            raise RuntimeError("input failed half-way")
    with BagReader(p) as r:
        assert not r.truncated and sum(1 for _ in r.messages()) == 50


def test_damaged_chunk_in_an_indexed_bag_is_an_error_after_the_readable_messages(bag_file, tmp_path):
    """A bag whose summary is intact but one chunk is zeroed: the reader would skip the chunk
    silently; the count against the index turns it into a BagError."""
    data = bytearray(bag_file.read_bytes())
    n = len(data)
    data[n // 3: n // 3 + n // 10] = bytes(n // 10)
    bad = tmp_path / "zeroed.mcap"
    bad.write_bytes(bytes(data))
    r = BagReader(bad)
    assert not r.truncated                       # the summary still opens
    got = []
    with pytest.raises(BagError, match="is damaged: its index lists 660 messages") as e:
        for m in r.messages():
            got.append(m)
    assert 0 < len(got) < N_IMU + N_IMU // 10 and f"only {len(got)} could be read" in str(e.value)
    r.close()


# ---- the memory-mapped reader of indexed, uncompressed mcap files ------------------------------
def _rosbags_messages(path, topics=None) -> list[tuple]:
    """What rosbags' own reader gives: the reference for BagReader's fast path."""
    from rosbags.rosbag2 import Reader

    with Reader(path) as r:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        return [(c.topic, c.msgtype, int(t), bytes(d)) for c, t, d in r.messages(connections=conns)]


def _ours(path, topics=None) -> tuple[list[tuple], bool]:
    with BagReader(path) as r:
        fast = r._fast is not None
        return [(m.topic, m.msgtype, m.log_time_ns, m.data) for m in r.messages(topics)], fast


def test_fast_reader_gives_what_rosbags_gives(bag_file):
    for topics in (None, ["/camera/image_raw"], ["/imu/data"]):
        got, fast = _ours(bag_file, topics)
        assert fast and got == _rosbags_messages(bag_file, topics)
        assert all(type(m[3]) is bytes for m in got)


def test_fast_reader_views_are_the_same_bytes_and_outlive_close(bag_file):
    """messages(views=True): memoryviews of the mapped file, equal to the copies; the reader
    closes with views still held (the map then goes with the last of them)."""
    with BagReader(bag_file) as r:
        copies = [(m.topic, m.log_time_ns, m.data) for m in r.messages()]
        views = [(m.topic, m.log_time_ns, m.data) for m in r.messages(views=True)]
        decoded = next(m for m in r.messages(["/imu/data"], views=True)).decode()
    assert all(type(v[2]) is memoryview and v[2].readonly for v in views)
    assert [(t, ns, bytes(d)) for t, ns, d in views] == copies
    assert decoded.linear_acceleration.z == 9.8
    assert bytes(views[-1][2]) == copies[-1][2]          # still readable after close


def test_fast_reader_orders_out_of_order_messages_and_overlapping_chunks_as_rosbags(tmp_path):
    """Stamps written out of order: within chunks (sorted by time, ties in file order) and
    across chunks whose time ranges overlap (merged by time)."""
    p = tmp_path / "ooo.mcap"
    rng = np.random.default_rng(3)
    stamps = 1_000_000_000 + rng.permutation(120) * 10_000_000
    stamps[10:14] = stamps[9]                           # ties
    with BagWriter(p) as w:
        for k, ns in enumerate(stamps.tolist()):
            w.write("/imu/data", cv.sample_to_imu([0.0, 0.0, 9.8], [0.0, 0.0, 0.001 * k], ns,
                                                  "imu"), ns)
            if k % 3 == 0:                              # 307 kB: a chunk every few images
                w.write("/camera/image_raw", cv.mono_to_image(
                    np.full((480, 640), k % 256, np.uint8), ns, "cam"), ns)
    got, fast = _ours(p)
    ref = _rosbags_messages(p)
    assert fast and len(got) == 160
    assert [m[2] for m in got] == sorted(m[2] for m in got)
    assert got == ref


def _plain_mcap(path, compression) -> None:
    """A ROS 2 mcap written by the mcap library (chunk CRCs on), not by rosbags."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    schema_text = ("builtin_interfaces/Time stamp\nstring frame_id\n" + "=" * 80 + "\n"
                   "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
    with path.open("wb") as f:
        w = Writer(f, compression=getattr(CompressionType, compression))
        schema = w.register_msgdef("std_msgs/msg/Header", schema_text)
        for k in range(200):
            w.write_message("/h", schema,
                            {"stamp": {"sec": 1, "nanosec": k}, "frame_id": "x" * 500},
                            log_time=1_000_000_000 + k * 1000, publish_time=0)
        w.finish()


def test_fast_reader_checks_chunk_crcs_and_leaves_compressed_chunks_to_rosbags(tmp_path):
    plain, packed = tmp_path / "plain.mcap", tmp_path / "zstd.mcap"
    _plain_mcap(plain, "NONE")
    _plain_mcap(packed, "ZSTD")
    got, fast = _ours(plain)
    assert fast and len(got) == 200 and got == _rosbags_messages(plain)
    got_z, fast_z = _ours(packed)
    assert not fast_z and [m[:3] for m in got_z] == [m[:3] for m in got]
    data = bytearray(plain.read_bytes())
    i = data.index(b"x" * 500)                          # inside a message of the first chunk
    data[i + 10] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with BagReader(bad) as r:
        assert r._fast is not None
        with pytest.raises(BagError, match="fails its checksum"):
            list(r.messages())


# ---- record parsing that cannot be crashed -----------------------------------------------------
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    """A 30-message bag (IMU and tiny images): (its bytes, the same with every chunk CRC
    zeroed, so that damage inside a chunk reaches the record parser instead of the checksum)."""
    from mcap.reader import make_reader

    p = tmp_path_factory.mktemp("fuzz") / "small.mcap"
    with BagWriter(p) as w:
        for k in range(30):
            ns = 1_000_000_000 + k * 5_000_000
            w.write("/imu/data", cv.sample_to_imu([0.0, 0.1, 9.8], [0.0, 0.0, 0.01], ns, "imu"), ns)
            if k % 10 == 0:
                w.write("/camera/image_raw", cv.mono_to_image(np.zeros((4, 6), np.uint8), ns,
                                                              "cam"), ns)
    data = p.read_bytes()
    no_crc = bytearray(data)
    with p.open("rb") as f:
        for c in make_reader(f).get_summary().chunk_indexes:
            at = c.chunk_start_offset + 9 + 24               # opcode, length, 3 x u64: the CRC
            no_crc[at:at + 4] = bytes(4)
    return data, bytes(no_crc)


def _read_all(path) -> int:
    """Open, list the topics, read every message: BagError is the only error allowed out."""
    n = 0
    try:
        with BagReader(path) as r:
            r.topics()
            for _ in r.messages():
                n += 1
    except BagError:
        pass
    return n


_FUZZ = settings(max_examples=150, deadline=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture])


@_FUZZ
@given(st.booleans(), st.data())
def test_bag_reader_raises_only_bag_error_on_truncations(small_bag, tmp_path, no_crc, data):
    raw = small_bag[no_crc]
    p = tmp_path / "t.mcap"
    p.write_bytes(raw[:data.draw(st.integers(0, len(raw)))])
    _read_all(p)


@_FUZZ
@given(st.booleans(), st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 7)),
                               min_size=1, max_size=6))
def test_bag_reader_raises_only_bag_error_on_bit_flips(small_bag, tmp_path, no_crc, flips):
    raw = bytearray(small_bag[no_crc])
    for pos, bit in flips:
        raw[pos % len(raw)] ^= 1 << bit
    p = tmp_path / "f.mcap"
    p.write_bytes(bytes(raw))
    _read_all(p)


@_FUZZ
@given(st.booleans(), st.integers(0, 10 ** 6), st.sampled_from([4, 8]),
       st.integers(0, 2 ** 64 - 1))
def test_bag_reader_raises_only_bag_error_on_random_lengths(small_bag, tmp_path, no_crc, at,
                                                             width, value):
    """Any 4- or 8-byte little-endian number (record, string, chunk lengths among them)
    written anywhere."""
    raw = bytearray(small_bag[no_crc])
    pos = at % (len(raw) - width)
    raw[pos:pos + width] = (value % 2 ** (8 * width)).to_bytes(width, "little")
    p = tmp_path / "l.mcap"
    p.write_bytes(bytes(raw))
    _read_all(p)


def test_fast_message_writes_give_the_bytes_rosbags_writes(tmp_path):
    """BagWriter appends each message itself (io.bag._McapAppend) where rosbags would: the file
    is the same, byte for byte, as rosbags' own Writer.write gives, across chunk boundaries (the
    images fill a 1 MiB chunk every few messages), out-of-order stamps and two topics."""
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(3)
    msgs = []                   # serialised once: rclpy leaves CDR padding bytes uninitialised
    for k in range(400):
        ns = 1_000_000_000 + k * 5_000_000 - (3_000_000 if k % 7 == 3 else 0)
        msgs.append(("/imu/data", "sensor_msgs/msg/Imu", serialize_message(
            cv.sample_to_imu([0.0, 0.1 * k, 9.8], [0.0, 0.0, 0.0], ns, "imu")), ns))
        if k % 5 == 0:
            img = rng.integers(0, 255, (120, 640), np.uint8)
            msgs.append(("/camera/image_raw", "sensor_msgs/msg/Image",
                         memoryview(serialize_message(cv.mono_to_image(img, ns, "cam"))), ns))

    def write(path, fast):
        path.parent.mkdir()                 # one file name: the metadata holds it
        with BagWriter(path) as w:
            assert w._append is not None
            if not fast:
                w._append = None
            for m in msgs:
                w.write_raw(*m)
        return path.read_bytes()

    fast = write(tmp_path / "fast" / "b.mcap", True)
    slow = write(tmp_path / "slow" / "b.mcap", False)
    assert len(fast) > 3 << 20 and fast == slow
    with BagReader(tmp_path / "fast" / "b.mcap") as r:
        assert sum(1 for _ in r.messages()) == 480
