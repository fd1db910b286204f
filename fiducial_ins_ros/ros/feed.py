"""Message in, plain sample into the pipeline: the few lines the node's callbacks and the offline
run share, so that both feed the pipeline identically. Each converts with :mod:`.conversions`
and hands the result on; rejections are counted in the pipeline under their reason.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..core.measurements import ImuSample
from ..errors import InputRejected
from ..pipeline import OdometryOutput, Pipeline
from . import conversions as cv

__all__ = ["imu_sample", "image_mono", "camera_info", "odometry", "reason_of"]


def reason_of(e: Exception) -> str:
    """The counter key of an InputRejected message (the text before the first colon)."""
    return str(e).split(":", 1)[0].strip() or "rejected"


def imu_sample(pipe: Pipeline, msg: Any) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample on the pipeline's time base."""
    ns = cv.stamp_to_ns(msg.header.stamp)
    pipe.time.seconds(ns)            # fixes the epoch on the first stamp seen
    return cv.imu_to_sample(msg, int(pipe.time.epoch_ns))


def image_mono(pipe: Pipeline, msg: Any, compressed: bool) -> tuple[float, np.ndarray, Any] | None:
    """Image or CompressedImage -> ``(t [s], mono (H, W) uint8, camera model now)``; None (and the
    reason counted) when the message is unusable."""
    pipe.count_rejection("images_received")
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


def odometry(pipe: Pipeline, out: OdometryOutput, world: str, body: str,
             reuse: Any | None = None) -> Any | None:
    """The Odometry to publish for ``out``, or None (counted) if any number is not finite.
    ``reuse``: a message to overwrite (see conversions.state_to_odometry)."""
    msg = cv.output_to_odometry(out, world, body, reuse)
    if msg is None:
        pipe.count_rejection("odom_non_finite")
    return msg
