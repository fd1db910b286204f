"""The few messages on the hot paths, read and written as CDR bytes directly (no rclpy).

Building a Python message and letting rclpy convert it costs tens of microseconds for an
Odometry and milliseconds for a Path of a thousand poses, all of it holding the GIL, which the
IMU thread then waits for. These codecs do the same with ``struct`` and numpy views:

* :func:`decode_imu`: sensor_msgs/Imu bytes -> stamp, linear acceleration, angular velocity;
* :func:`decode_image`: sensor_msgs/Image bytes -> its fields, the pixels as a view (no copy);
* :class:`OdometryEncoder`: nav_msgs/Odometry bytes from 85 numbers (a fixed template per pair
  of frame ids, so one message costs a stamp and one array copy);
* :class:`PathEncoder`: nav_msgs/Path bytes from (n,) stamps and (n, 7) poses, vectorised;
* :class:`ImuBiasEncoder`: the IMU bias estimate as sensor_msgs/Imu bytes (24 numbers);
* :class:`FrameUpdateEncoder`: one image's update result as std_msgs/Float64MultiArray bytes
  (:data:`FRAME_UPDATE_FIELDS`).

Every decoder raises only :class:`CdrError` for bytes it cannot read, whatever the bytes
(test/io/test_cdr.py fuzzes them with truncations, bit flips and random lengths).

The format is what rmw_fastrtps and rosbag2's mcap storage carry (``serialize_message``): a
4-byte encapsulation header (``00 01 00 00``: plain CDR, little endian), then the fields in
declaration order, each aligned to its own size counted from the end of that header; a string
is a uint32 length including the terminating NUL, its bytes and the NUL; a sequence a uint32
count and its elements. test/io/test_cdr.py checks every codec byte for byte against rclpy's
serialisation. Other encapsulations (big endian) raise :class:`CdrError`: callers fall back to
the generic deserialiser.
"""
from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from ..errors import FiducialInsError

__all__ = ["CdrError", "ImageFields", "OdometryEncoder", "PathEncoder", "ImuBiasEncoder",
           "FrameUpdateEncoder", "decode_image", "decode_imu", "without_stamp", "ODOMETRY_VALUES",
           "IMU_BIAS_VALUES", "FRAME_UPDATE_FIELDS", "FRAME_UPDATE_LABEL"]

_HEADER_LE = b"\x00\x01\x00\x00"
_NS = 1_000_000_000
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_VEC3 = struct.Struct("<3d")

#: The 85 numbers of an Odometry in wire order: position (3), orientation xyzw (4), pose
#: covariance (36, row major), linear and angular body velocity (6), twist covariance (36).
ODOMETRY_VALUES = 85

#: The 24 numbers of a bias estimate as sensor_msgs/Imu, in wire order: angular_velocity = gyro
#: bias (3, body axes, rad/s), its covariance (9, row major), linear_acceleration = accelerometer
#: bias (3, body axes, m/s^2), its covariance (9).
IMU_BIAS_VALUES = 24

#: The columns of one /fiducial_ins/frame_updates message (std_msgs/Float64MultiArray, one per
#: applied image; ``layout.dim[0].label`` holds them comma-separated): the image stamp as
#: ``stamp_sec`` and ``stamp_nanosec`` (exact), the markers the update saw, those accepted, those
#: gated (NIS above the chi-square gate), the NIS summed over the accepted markers and its
#: degrees of freedom (3 per accepted marker), the largest NIS of any marker (NaN: none).
FRAME_UPDATE_FIELDS = ("stamp_sec", "stamp_nanosec", "markers", "accepted", "gated",
                       "nis_accepted", "nis_dof", "nis_max")
FRAME_UPDATE_LABEL = ",".join(FRAME_UPDATE_FIELDS)


class CdrError(FiducialInsError, ValueError):
    """Bytes that are not a little-endian CDR message of the expected type (truncated, ...)."""


def _align(offset: int, n: int) -> int:
    return (offset + n - 1) & -n


def _check_header(data: bytes | memoryview, minimum: int) -> None:
    if len(data) < minimum:
        raise CdrError(f"{len(data)} bytes: truncated")
    if bytes(data[0:4]) != _HEADER_LE:
        raise CdrError(f"encapsulation {bytes(data[0:4]).hex()} is not little-endian CDR")


def _skip_header(data: bytes | memoryview) -> tuple[int, int]:
    """(stamp [ns], payload offset after std_msgs/Header) of a message that starts with one."""
    _check_header(data, 16)
    sec, nsec = _STAMP.unpack_from(data, 4)
    (n,) = _U32.unpack_from(data, 12)                 # frame_id length incl. NUL
    end = 12 + n                                      # payload offset after the string
    if n == 0 or end + 4 > len(data):
        raise CdrError("header frame_id runs past the end")
    return sec * _NS + nsec, end


# ---- decoding --------------------------------------------------------------------------------
def without_stamp(data: bytes | memoryview) -> bytes:
    """The bytes of a message that starts with a std_msgs/Header, after its stamp: equal for two
    messages that differ in nothing else."""
    return bytes(data[12:])



def decode_imu(data: bytes | memoryview) -> tuple[int, tuple[float, float, float],
                                                  tuple[float, float, float]]:
    """sensor_msgs/Imu bytes -> ``(stamp [ns], (ax, ay, az), (wx, wy, wz))``.

    After the header: orientation (4 doubles), its covariance (9), angular_velocity (3), its
    covariance (9), linear_acceleration (3), its covariance (9): 37 doubles, 8-aligned.
    """
    stamp_ns, end = _skip_header(data)
    base = 4 + _align(end, 8)
    if base + 37 * 8 > len(data):
        raise CdrError(f"{len(data)} bytes: truncated Imu")
    return stamp_ns, _VEC3.unpack_from(data, base + 25 * 8), _VEC3.unpack_from(data, base + 13 * 8)


class ImageFields(NamedTuple):
    """sensor_msgs/Image as plain fields; ``data`` a read-only uint8 view of the message bytes."""

    stamp_ns: int
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: np.ndarray


def decode_image(data: bytes | memoryview) -> ImageFields:
    """sensor_msgs/Image bytes -> :class:`ImageFields` (the pixel data is not copied)."""
    stamp_ns, end = _skip_header(data)
    o = 4 + _align(end, 4)
    if o + 12 > len(data):
        raise CdrError("truncated Image")
    height, width, n = struct.unpack_from("<3I", data, o)
    o += 12
    if n == 0 or o + n > len(data):
        raise CdrError("Image encoding runs past the end")
    encoding = bytes(data[o:o + n - 1]).decode("utf-8", "replace")
    o += n
    if o + 1 > len(data):
        raise CdrError("truncated Image after its encoding")
    is_bigendian = data[o]
    o = 4 + _align(o + 1 - 4, 4)
    if o + 8 > len(data):
        raise CdrError("truncated Image")
    step, size = struct.unpack_from("<2I", data, o)
    o += 8
    if o + size > len(data):
        raise CdrError(f"Image data: {size} bytes announced, {len(data) - o} present")
    return ImageFields(stamp_ns, height, width, encoding, is_bigendian, step,
                       np.frombuffer(data, np.uint8, size, o))


# ---- encoding --------------------------------------------------------------------------------
class _Writer:
    """A CDR payload under construction (offsets count from after the encapsulation header)."""

    def __init__(self) -> None:
        self.buf = bytearray(_HEADER_LE)

    @property
    def offset(self) -> int:
        return len(self.buf) - 4

    def align(self, n: int) -> None:
        self.buf += b"\x00" * (_align(self.offset, n) - self.offset)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += _U32.pack(v)

    def stamp(self, stamp_ns: int) -> None:
        self.align(4)
        self.buf += _STAMP.pack(*divmod(max(0, int(stamp_ns)), _NS))

    def string(self, s: str) -> None:
        raw = s.encode("utf-8")
        self.u32(len(raw) + 1)
        self.buf += raw + b"\x00"

    def doubles(self, n: int) -> int:
        """Reserve n zero doubles; returns their byte position in ``buf``."""
        self.align(8)
        at = len(self.buf)
        self.buf += bytes(8 * n)
        return at


class OdometryEncoder:
    """nav_msgs/Odometry bytes for one pair of frame ids (the template is built once)."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        w = _Writer()
        w.stamp(0)
        w.string(frame_id)
        w.string(child_frame_id)
        self._pose_at = w.doubles(7 + 36)             # pose, pose covariance
        self._twist_at = w.doubles(6 + 36)            # twist, twist covariance
        assert self._twist_at == self._pose_at + 43 * 8   # both 8-aligned: one contiguous block
        self._template = w.buf
        self.frame_id, self.child_frame_id = frame_id, child_frame_id

    def encode(self, stamp_ns: int, values: np.ndarray) -> bytes:
        """``values``: the (85,) numbers of :data:`ODOMETRY_VALUES` order."""
        buf = self._template
        _STAMP.pack_into(buf, 4, *divmod(max(0, int(stamp_ns)), _NS))
        np.frombuffer(buf, np.float64, ODOMETRY_VALUES, self._pose_at)[:] = values
        return bytes(buf)


class PathEncoder:
    """nav_msgs/Path bytes: header (stamp, frame) and PoseStamped entries in the same frame."""

    def __init__(self, frame_id: str) -> None:
        self.frame_id = frame_id
        self._frame = frame_id.encode("utf-8") + b"\x00"
        # every entry after the first starts 8-aligned (the previous one ends with doubles), so
        # they all share one layout: stamp, frame string, padding, 7 doubles
        head = 12 + len(self._frame)
        self._pose_off = _align(head, 8)
        self._itemsize = self._pose_off + 56
        self._dtype = np.dtype({"names": ["sec", "nsec", "len", "frame", "pose"],
                                "formats": ["<i4", "<u4", "<u4", f"S{len(self._frame)}",
                                            ("<f8", 7)],
                                "offsets": [0, 4, 8, 12, self._pose_off],
                                "itemsize": self._itemsize})

    def encode(self, stamp_ns: int, stamps_ns: np.ndarray, poses: np.ndarray) -> bytes:
        """``stamps_ns`` (n,) int, ``poses`` (n, 7): position and orientation xyzw."""
        stamps_ns = np.maximum(np.asarray(stamps_ns, np.int64).reshape(-1), 0)
        poses = np.asarray(poses, np.float64).reshape(-1, 7)
        n = stamps_ns.size
        w = _Writer()
        w.stamp(stamp_ns)
        w.string(self.frame_id)
        w.u32(n)
        if n == 0:
            return bytes(w.buf)
        # the first entry, aligned by hand (it may start 4 bytes off an 8 boundary)
        w.stamp(int(stamps_ns[0]))
        w.string(self.frame_id)
        at = w.doubles(7)
        w.buf[at:at + 56] = poses[0].tobytes()
        rest = np.zeros(n - 1, self._dtype)
        rest["sec"], rest["nsec"] = np.divmod(stamps_ns[1:], _NS)
        rest["len"] = len(self._frame)
        rest["frame"] = self._frame
        rest["pose"] = poses[1:]
        return bytes(w.buf) + rest.tobytes()


class ImuBiasEncoder:
    """sensor_msgs/Imu bytes carrying a bias estimate (:data:`IMU_BIAS_VALUES`): no orientation
    (``orientation_covariance[0] = -1``, REP-145; the orientation field is the identity)."""

    def __init__(self, frame_id: str) -> None:
        w = _Writer()
        w.stamp(0)
        w.string(frame_id)
        at = w.doubles(4 + 9 + IMU_BIAS_VALUES)
        self._values_at = at + 13 * 8
        np.frombuffer(w.buf, np.float64, 5, at + 3 * 8)[:] = (1.0, -1.0, 0.0, 0.0, 0.0)
        self._template = w.buf
        self.frame_id = frame_id

    def encode(self, stamp_ns: int, values: np.ndarray) -> bytes:
        """``values``: the (24,) numbers in :data:`IMU_BIAS_VALUES` order."""
        buf = self._template
        _STAMP.pack_into(buf, 4, *divmod(max(0, int(stamp_ns)), _NS))
        np.frombuffer(buf, np.float64, IMU_BIAS_VALUES, self._values_at)[:] = values
        return bytes(buf)


class FrameUpdateEncoder:
    """std_msgs/Float64MultiArray bytes of :data:`FRAME_UPDATE_FIELDS` (one dimension labelled
    with the field names; the template is built once, a message costs one array copy)."""

    def __init__(self) -> None:
        n = len(FRAME_UPDATE_FIELDS)
        w = _Writer()
        w.u32(1)                                      # layout.dim: one MultiArrayDimension
        w.string(FRAME_UPDATE_LABEL)
        w.u32(n)                                      # size
        w.u32(n)                                      # stride
        w.u32(0)                                      # layout.data_offset
        w.u32(n)                                      # data: n doubles
        self._at = w.doubles(n)
        self._template = w.buf

    def encode(self, values: np.ndarray) -> bytes:
        np.frombuffer(self._template, np.float64, len(FRAME_UPDATE_FIELDS), self._at)[:] = values
        return bytes(self._template)
