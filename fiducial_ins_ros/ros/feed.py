"""Message in, plain sample into the pipeline: the few lines the node's callbacks and the offline
run share, so that both feed the pipeline identically. Each converts with :mod:`.conversions`
and hands the result on; rejections are counted in the pipeline under their reason.

On the hot paths (IMU in, images in, odometry out) the message may also be its CDR bytes, read
and written by :mod:`..io.cdr` without building Python messages (the node takes the IMU raw,
the offline run reads the bag's bytes); anything those codecs do not handle (a big-endian
sender, say) goes through rclpy's deserialiser, with the same result.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..core.measurements import ImuSample
from ..errors import InputRejected
from ..io import cdr
from ..pipeline import OdometryOutput, Pipeline
from . import conversions as cv

__all__ = ["imu_sample", "image_mono", "camera_info", "odometry_values", "imu_bias", "reason_of"]

_RAW = (bytes, bytearray, memoryview)


def _deserialize(data: Any, msg_type: Any) -> Any:
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(data), msg_type)


def reason_of(e: Exception) -> str:
    """The counter key of an InputRejected message (the text before the first colon)."""
    return str(e).split(":", 1)[0].strip() or "rejected"


def imu_sample(pipe: Pipeline, msg: Any) -> ImuSample:
    """sensor_msgs/Imu (or its CDR bytes) -> ImuSample on the pipeline's time base. Bytes that do
    not deserialise raise what rclpy's deserialiser raises."""
    if isinstance(msg, _RAW):
        try:
            ns, a, w = cdr.decode_imu(msg)
        except cdr.CdrError:
            from sensor_msgs.msg import Imu

            msg = _deserialize(msg, Imu)
        else:
            pipe.time.seconds(ns)
            return ImuSample((ns - int(pipe.time.epoch_ns)) * 1e-9, np.array(a), np.array(w))
    ns = cv.stamp_to_ns(msg.header.stamp)
    pipe.time.seconds(ns)            # fixes the epoch on the first stamp seen
    return cv.imu_to_sample(msg, int(pipe.time.epoch_ns))


def image_mono(pipe: Pipeline, msg: Any, compressed: bool) -> tuple[float, np.ndarray, Any] | None:
    """Image or CompressedImage (or an Image's CDR bytes) -> ``(t [s], mono (H, W) uint8, camera
    model now)``; None (and the reason counted) when the message is unusable."""
    pipe.count_rejection("images_received")
    if isinstance(msg, _RAW):
        try:
            f = cdr.decode_image(msg)
        except cdr.CdrError:
            from sensor_msgs.msg import Image

            msg = _deserialize(msg, Image)
        else:
            t = pipe.time.seconds(f.stamp_ns)
            try:
                img = cv.mono_from_fields(f.encoding, f.height, f.width, f.step, f.data)
            except InputRejected as e:
                pipe.count_rejection(reason_of(e))
                return None
            return t, img, pipe.camera
    t = pipe.time.seconds(cv.stamp_to_ns(msg.header.stamp))
    try:
        img = cv.compressed_to_mono(msg) if compressed else cv.image_to_mono(msg)
    except InputRejected as e:
        pipe.count_rejection(reason_of(e))
        return None
    return t, img, pipe.camera


def camera_info(pipe: Pipeline, msg: Any) -> bool | None:
    """CameraInfo -> the pipeline's camera model. True if it changed, None if rejected."""
    try:
        return pipe.set_camera(cv.camera_info_to_model(msg))
    except InputRejected as e:
        pipe.count_rejection(reason_of(e))
        return None


def odometry_values(pipe: Pipeline, out: OdometryOutput) -> np.ndarray | None:
    """The 85 numbers of the Odometry for ``out`` (:func:`.conversions.odometry_values`; encode
    with :class:`..io.cdr.OdometryEncoder`), or None (counted) if any number is not finite."""
    v = cv.output_values(out)
    if v is None:
        pipe.count_rejection("odom_non_finite")
    return v


def imu_bias(pipe: Pipeline, encoder: cdr.ImuBiasEncoder) -> tuple[int, bytes] | None:
    """``(stamp [ns], sensor_msgs/Imu bytes)`` of the current bias estimate (node and offline run
    publish it after each applied marker frame), or None: not initialised, or not finite
    (counted as ``imu_bias_non_finite``)."""
    est = pipe.bias_estimate()
    if est is None:
        return None
    v = cv.imu_bias_values(est[1], est[2])
    if v is None:
        pipe.count_rejection("imu_bias_non_finite")
        return None
    return est[0], encoder.encode(est[0], v)
