"""The synthetic sensor stream as ROS messages, in stamp order: what ``sim_node`` publishes and
``fiducial_ins simulate`` writes to a bag (so that the two cannot differ).

Topics: ``/imu/data`` (sensor_msgs/Imu, IMU frame), ``/ground_truth/odom`` (nav_msgs/Odometry of
the true state, zero covariance, at every IMU sample), ``/ground_truth/imu_bias`` (the true IMU
biases at every :data:`BIAS_TRUTH_EVERY`-th IMU sample, as the estimator publishes its estimate:
sensor_msgs/Imu CDR bytes, :func:`.feed.imu_bias`'s layout, zero covariance),
``/camera/camera_info`` and
``/camera/image_raw`` (mono8; optionally ``/camera/image_raw/compressed`` as png) rendered from the
true camera pose with :class:`~fiducial_ins_ros.sim.render.FloorRenderer`.

The signals come from the core simulator (:mod:`fiducial_ins_ros.sim`): the trajectory, the IMU
per seed (3)-(6) with the estimator's mounting, and the camera pose from the estimator's camera
mounting (seed (9)). The sensors' errors come from the sensor profile (:mod:`..sim.profiles`):
``ideal`` (the ADIS16448 datasheet, the default renderer), or ``realistic`` (this seed's draw of
a real vehicle's IMU errors, lens distortion in the images and the camera_info, markers lying
off their mapped positions, dropped frames; the IMU mounting stays the parameters', since the
estimator reading the bag is told only those). Camera stamps are offset by half an IMU period from the IMU stamps by
default, as an unsynchronised camera would be; this also avoids ties between the two streams,
whose relative order would otherwise depend on the transport.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from ..core.config import EstimatorConfig
from ..core.rotations import euler_to_D
from ..core.state import N_STATE
from ..io.cdr import ImuBiasEncoder
from ..sim.imu import simulate_imu
from ..sim.profiles import get_profile, perturbed_map
from ..sim.render import FloorRenderer, camera_pose_from_body
from ..sim.trajectory import make_trajectory
from ..vision.camera import CameraModel
from ..vision.markers import MarkerMap
from .conversions import (camera_model_to_info, imu_bias_values, mono_to_compressed, mono_to_image,
                          sample_to_imu, state_to_odometry)

__all__ = ["SimSettings", "sim_messages", "SIM_TOPICS", "BIAS_TRUTH_EVERY"]

#: The bias truth goes out at every 10th IMU sample (20 Hz at 200 Hz): the biases are random
#: walks, slow against that, and every message is one more for ``fiducial_ins run`` to read and
#: copy on its serial path (at every sample: 5 % more main-process CPU on a 20 s bag, medians of
#: 6 alternating runs on a busy machine).
BIAS_TRUTH_EVERY = 10

SIM_TOPICS = {
    "/imu/data": "sensor_msgs/msg/Imu",
    "/ground_truth/odom": "nav_msgs/msg/Odometry",
    "/ground_truth/imu_bias": "sensor_msgs/msg/Imu",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/image_raw": "sensor_msgs/msg/Image",
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
}


@dataclass(frozen=True)
class SimSettings:
    """What to simulate. ``estimator`` supplies the mountings (default: EstimatorConfig.default());
    ``camera_time_offset_s`` None: half an IMU period."""

    scenario: str = "figure8"
    duration_s: float = 60.0
    imu_rate_hz: float = 200.0
    camera_rate_hz: float = 30.0
    seed: int = 0
    start_ns: int = 100_000_000_000
    marker_map: MarkerMap | None = None
    camera: CameraModel | None = None
    estimator: EstimatorConfig | None = None
    compressed: bool = False
    raw_images: bool = True
    camera_time_offset_s: float | None = None
    camera_outage_s: tuple[float, float] = (0.0, 0.0)   # (start, duration) without images
    world_frame: str = "map"
    body_frame: str = "base_link"
    imu_frame: str = "imu_link"
    camera_frame: str = "camera_optical"
    profile: str = "ideal"
    #: images (and their camera_info) are stamped this late [s]: taken at t, stamped t + delay
    camera_delay_s: float = 0.0
    #: still at the trajectory's first pose for this long before the motion [s] (a still segment
    #: for the IMU's Allan deviation, :mod:`..sim.trajectory`)
    still_s: float = 0.0


def sim_messages(s: SimSettings) -> Iterator[tuple[int, str, Any]]:
    """``(stamp_ns, topic, rclpy message)`` in stamp order (IMU and truth before camera messages
    of the same stamp; the bias truth as CDR bytes). Images are rendered lazily, one per camera
    stamp."""
    traj = make_trajectory(s.scenario, s.still_s)
    est = s.estimator or EstimatorConfig.default()
    marker_map = s.marker_map or MarkerMap.grid()
    base_camera = s.camera or CameraModel.from_fov()
    draw = get_profile(s.profile).draw(s.seed, base_camera)
    noise = draw.imu_noise
    imu = simulate_imu(traj, s.duration_s, s.imu_rate_hz, noise, seed=s.seed, D_BI=est.D_BI)
    renderer = FloorRenderer(perturbed_map(marker_map, draw.map_error_sigma, s.seed), base_camera,
                             seed=s.seed + 7, realism=draw.camera_settings)
    camera = renderer.camera                   # with the drawn lens distortion, if any
    accel_var = (noise.accel_noise_density ** 2) * s.imu_rate_hz
    gyro_var = (noise.gyro_noise_density ** 2) * s.imu_rate_hz
    offset = 0.5 / s.imu_rate_hz if s.camera_time_offset_s is None else s.camera_time_offset_s
    n_cam = int(math.floor((s.duration_s - offset) * s.camera_rate_hz)) + 1
    t_cam = offset + np.arange(max(n_cam, 0)) / s.camera_rate_hz
    to_ns = lambda t: s.start_ns + int(round(float(t) * 1e9))  # noqa: E731
    bias_enc, no_cov = ImuBiasEncoder(s.body_frame), np.zeros((N_STATE, N_STATE))

    def imu_items() -> Iterator[tuple[int, int, int, Any]]:
        chunk = 2000
        for k0 in range(0, len(imu), chunk):
            truths = traj.sample_many(imu.t[k0:k0 + chunk])
            for j, tr in enumerate(truths):
                k = k0 + j
                ns = to_ns(imu.t[k])
                yield ns, 0, k, ("imu", k, tr)

    def cam_items() -> Iterator[tuple[int, int, int, Any]]:
        for j, t in enumerate(t_cam):
            yield to_ns(t + s.camera_delay_s), 1, j, ("cam", j, float(t))

    for ns, _, _, (kind, k, payload) in heapq.merge(imu_items(), cam_items()):
        if kind == "imu":
            yield ns, "/imu/data", sample_to_imu(imu.accel[k], imu.gyro[k], ns, s.imu_frame,
                                                 accel_var, gyro_var)
            x = np.concatenate((imu.truth_nav[k], imu.accel_bias[k], imu.gyro_bias[k]))
            yield ns, "/ground_truth/odom", state_to_odometry(ns, x, None, payload.omega_B,
                                                               s.world_frame, s.body_frame)
            if k % BIAS_TRUTH_EVERY == 0:
                yield ns, "/ground_truth/imu_bias", bias_enc.encode(ns, imu_bias_values(x, no_cov))
        else:
            yield ns, "/camera/camera_info", camera_model_to_info(camera, ns, s.camera_frame)
            t0_out, dur_out = s.camera_outage_s
            if t0_out <= payload < t0_out + dur_out:
                continue                         # the outage: camera_info only, no image
            if renderer.is_dropped(k):
                continue                         # a dropped frame (realistic profile)
            tr = traj.sample(payload)
            D_CG, r_G_CG = camera_pose_from_body(euler_to_D(tr.alpha), tr.r_G, est.D_CB, est.r_B_CB)
            motion = None
            if draw.camera_settings is not None:   # motion blur over the exposure
                motion = renderer.motion(est.D_CB @ tr.omega_B, D_CG @ tr.v_G
                                         + est.D_CB @ np.cross(tr.omega_B, est.r_B_CB))
            img = renderer.render(D_CG, r_G_CG, frame=k, motion=motion)   # noise per frame
            if s.raw_images:
                yield ns, "/camera/image_raw", mono_to_image(img, ns, s.camera_frame)
            if s.compressed:
                yield ns, "/camera/image_raw/compressed", mono_to_compressed(img, ns, s.camera_frame)
