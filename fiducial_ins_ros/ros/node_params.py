"""The nodes' own parameters, as :class:`~fiducial_ins_ros.core.config.ParamSpec` tables, and the
helpers that declare them as ROS parameters (description, range, read-only) and read them back.

``estimator_node`` declares :data:`ESTIMATOR_PARAMS` (the filter core's keys) plus
:data:`NODE_PARAMS`; ``sim_node`` declares :data:`SIM_PARAMS`. ``config/estimator.yaml`` documents
every estimator key with its unit and default; a test checks that file against these tables.

A value that is wrong (type, range, unknown key in a params file) is reported as a
:class:`~fiducial_ins_ros.errors.ConfigError` naming the key and the reason; the nodes log it and
exit non-zero.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

from ..core.config import ESTIMATOR_PARAMS, ParamSpec, validate_params
from ..errors import ConfigError

__all__ = ["NODE_PARAMS", "SIM_PARAMS", "ALL_ESTIMATOR_NODE_PARAMS", "LIVE_PARAMS",
           "declare_and_read", "descriptor_for", "validate_changes", "check_params_files",
           "init_rclpy"]

#: estimator_node parameters beyond the filter core's.
NODE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("frames.world", "map", "world frame G: header.frame_id of odometry, path, markers "
              "and the TF parent"),
    ParamSpec("frames.body", "base_link", "body frame B: child_frame_id of odometry (its twist is "
              "in this frame) and the TF child"),
    ParamSpec("frames.imu", "imu_link", "IMU frame: with extrinsics_from_tf, the mounting "
              "imu.orientation_in_body_xyzw is read from the TF transform frames.body -> this"),
    ParamSpec("frames.camera", "camera_optical_frame", "camera optical frame: with "
              "extrinsics_from_tf, camera.orientation_in_body_xyzw and camera.position_in_body "
              "are read from the TF transform frames.body -> this"),
    ParamSpec("extrinsics_from_tf", False, "read the IMU and camera mountings from /tf_static "
              "(tf2_ros; a robot's URDF through robot_state_publisher) instead of the "
              "imu./camera. parameters; a transform not found within extrinsics_tf_timeout keeps "
              "its parameters; the node logs which it used"),
    ParamSpec("extrinsics_tf_timeout", 2.0, "how long to wait for each mounting transform at "
              "start-up", "s", 0.0, 60.0),
    ParamSpec("publish_tf", True, "broadcast world -> body on /tf (needs tf2_ros; without it the "
              "node says once that TF is off)"),
    ParamSpec("marker_map", "", "marker map YAML file; empty: the package's config/markers.yaml"),
    ParamSpec("camera_info_file", "", "camera intrinsics YAML (camera_calibration layout or "
              "CameraInfo fields) used until /camera/camera_info arrives; empty: wait for the topic"),
    ParamSpec("vision.sigma_px", 0.2, "corner noise floor per pixel coordinate of the "
              "measurement covariance R of seed (7) (real cameras: with sigma_edge_px 10, "
              "0.54 / 0.39 / 0.28 px at 20 / 30 / 50 px edges; the package's own renders need only "
              "0.045 and 1.43; with vision.corner_noise auto the prior, until 10 markers were "
              "seen)", "px", 1e-4, 10.0),
    ParamSpec("vision.corner_noise", "auto", "auto: the corner noise of R (7) is scaled to what "
              "the markers' own pose-fit residuals measure (robust, over the last "
              "vision.corner_noise_window markers; vision.sigma_px is the prior); fixed: R from "
              "vision.sigma_px as given (the estimate is still reported in /diagnostics as "
              "vision.corner_sigma_px)", choices=("auto", "fixed")),
    ParamSpec("vision.corner_noise_window", 1000, "markers the corner noise estimate is based on "
              "(the last ones; the estimate is recomputed every 10)", "", 50, 1000000),
    ParamSpec("vision.sigma_edge_px", 10.0, "corner noise that falls with the marker's edge e: "
              "sigma = sqrt(sigma_px^2 + (sigma_edge_px / e)^2)", "px", 0.0, 100.0),
    ParamSpec("vision.max_range", 15.0, "markers farther from the camera are rejected (too_far)",
              "m", 0.01, 1000.0),
    ParamSpec("vision.min_edge_px", 12.0, "markers with a shorter edge in the image are rejected "
              "(too_small)", "px", 0.0, 10000.0),
    ParamSpec("vision.max_view_angle", 75.0, "markers seen more obliquely are rejected "
              "(too_oblique)", "deg", 1.0, 90.0),
    ParamSpec("vision.tracking", True, "between keyframes, measure the mapped markers where "
              "the previous frames' camera poses predict them (refined and verified by their "
              "code, ids known) instead of detecting over the whole frame; falls back to a "
              "full-frame detection when a prediction is uncertain or a marker predicted in view "
              "is not found. Deterministic: the node and fiducial_ins run still agree"),
    ParamSpec("vision.keyframe_interval", 20, "with vision.tracking, a full-frame detection "
              "every this many images", "", 1, 1000),
    ParamSpec("image.compressed", False, "subscribe /camera/image_raw/compressed "
              "(sensor_msgs/CompressedImage, jpeg or png) instead of /camera/image_raw"),
    ParamSpec("image.queue_size", 2, "images waiting for detection; when the detector falls "
              "behind the oldest waiting image is dropped and counted (image_dropped_busy)", "",
              1, 100),
    ParamSpec("image.worker_nice", 0, "the detection worker process runs this much below the "
              "node in scheduling priority (nice): when the cores are busy the IMU path gets one "
              "first (a shorter latency tail at start-up) and detection waits: its images are "
              "dropped and counted (image_dropped_busy) and the position is worse, so 0 unless "
              "the latency matters more than the accuracy", "", 0, 19),
    ParamSpec("image.max_wait_for_detection", 0.0,
              "0: the IMU path never waits (default). > 0: reproducible replays, the published "
              "odometry exactly that of the offline 'fiducial_ins run': an IMU sample waits until "
              "an image stamped after it has arrived and the images before it are applied, up to "
              "this long after it arrived (held samples go out together: a recorder may need "
              "odom_queue_depth raised; at the end of a replay, once the IMU and camera "
              "publishers are gone, they go at once)", "s", 0.0, 60.0),
    ParamSpec("image.imu_lag_samples", 5, "with image.max_wait_for_detection > 0: an IMU sample is "
              "processed only after this many newer ones arrived as well (or it waited "
              "image.max_wait_for_detection)", "", 0, 1000),
    ParamSpec("init.use_given_pose", False, "start from init.position / init.orientation_xyzw at "
              "the first IMU sample instead of waiting for markers (sigmas: initial.*)"),
    ParamSpec("init.position", [0.0, 0.0, 0.0], "the given initial position of B in G", "m",
              -1e6, 1e6, length=3),
    ParamSpec("init.orientation_xyzw", [0.0, 0.0, 0.0, 1.0], "the given initial attitude "
              "(quaternion rotating body vectors into G)", "", -1.0, 1.0, length=4),
    ParamSpec("diagnostics.period", 1.0, "period of /diagnostics (wall clock)", "s", 0.05, 60.0),
    ParamSpec("diagnostics.warn_after", 0.5, "loss-of-markers policy: WARN when no marker update "
              "was accepted for this long", "s", 0.0, 3600.0),
    ParamSpec("diagnostics.error_after", 2.0, "loss-of-markers policy: ERROR when no marker update "
              "was accepted for this long", "s", 0.0, 3600.0),
    ParamSpec("diagnostics.max_position_sigma", 0.5, "ERROR when the largest position 1-sigma "
              "exceeds this", "m", 1e-4, 1e3),
    ParamSpec("path.period", 0.1, "stamp interval between poses kept in /fiducial_ins/path", "s",
              0.0, 60.0),
    ParamSpec("path.max_length", 1000, "poses kept in /fiducial_ins/path (oldest dropped)", "",
              1, 100000),
    ParamSpec("path.publish_period", 0.5, "period of /fiducial_ins/path (wall clock)", "s", 0.05, 60.0),
    ParamSpec("markers.map_period", 2.0, "the whole map is included in /fiducial_ins/markers at "
              "most this often (seen and used markers after every image)", "s", 0.1, 3600.0),
    ParamSpec("executor", "single", "rclpy executor for the IMU path: single "
              "(SingleThreadedExecutor), multi, or events (rclpy.experimental.EventsExecutor: "
              "less CPU per message, but in this rclpy build its steady-clock timers spin and it "
              "ignores SIGINT); detection always runs in a worker process",
              choices=("single", "multi", "events")),
    ParamSpec("imu_reader", "thread", "who serves /imu/data: thread (a thread of its own waiting "
              "on that subscription alone: no executor round per message, the lowest latency) or "
              "executor (a callback of the executor, like the other inputs)",
              choices=("thread", "executor")),
    ParamSpec("warm_up", True, "before subscribing to the sensors, run a throwaway pipeline "
              "over 0.5 s of the synthetic stream so that every compiled step is compiled or "
              "loaded from numba's cache (about 0.6 s when cached; without it the first images "
              "after an install stalled the IMU path while numba compiled)"),
    ParamSpec("imu_queue_depth", 200, "subscription depth of /imu/data (best effort, volatile: "
              "sensor-data QoS with a deeper queue, so that a 1 kHz burst is not dropped)", "",
              1, 10000),
    ParamSpec("image_queue_depth", 5, "subscription depth of the image topic (best effort, "
              "volatile: sensor-data QoS); an image overwritten in it before the executor took it "
              "is counted as image_lost_before_take", "", 1, 1000),
    ParamSpec("odom_queue_depth", 100, "history depth of the /fiducial_ins/odom publisher "
              "(reliable): a subscriber further behind than this loses states. Raise it where "
              "states come in bursts to a recorder, as in a reproducible replay "
              "(image.max_wait_for_detection > 0 releases held IMU samples together)", "", 1,
              100000),
)

ALL_ESTIMATOR_NODE_PARAMS: tuple[ParamSpec, ...] = ESTIMATOR_PARAMS + NODE_PARAMS

#: estimator_node parameters that may be changed while it runs (``ros2 param set``): the IMU
#: noise model, the gate, the vision thresholds (they restart the detection worker), the
#: diagnostics thresholds and the path settings. The others are read-only (READ_ONLY_REASON).
LIVE_PARAMS: frozenset[str] = frozenset({
    "imu.gyro_noise_density", "imu.gyro_bias_random_walk", "imu.accel_noise_density",
    "imu.accel_bias_random_walk", "gate.probability",
    "vision.sigma_px", "vision.sigma_edge_px", "vision.max_range", "vision.min_edge_px",
    "vision.max_view_angle",
    "diagnostics.warn_after", "diagnostics.error_after", "diagnostics.max_position_sigma",
    "path.period", "path.max_length",
})
READ_ONLY_REASON = ("read-only: fixed at start-up (frames, mountings, topics, QoS, threads, the "
                    "marker map and the filter's structure are built from it); restart the node "
                    "to change it")
LIVE_NOTE = "settable at runtime"

#: sim_node parameters.
SIM_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("mode", "synthetic", "synthetic: simulate; replay: play the rosbag2 'bag'",
              choices=("synthetic", "replay")),
    ParamSpec("bag", "", "replay mode: the rosbag2 mcap (file or directory) to play"),
    ParamSpec("rate", 1.0, "playback speed as a multiple of real time", "", 0.01, 1000.0),
    ParamSpec("scenario", "figure8", "synthetic: trajectory name (hover, figure8, aggressive)"),
    ParamSpec("duration", 60.0, "synthetic: simulated duration", "s", 0.1, 86400.0),
    ParamSpec("imu_rate", 200.0, "synthetic: IMU sample rate", "Hz", 1.0, 10000.0),
    ParamSpec("camera_rate", 30.0, "synthetic: image rate", "Hz", 0.1, 1000.0),
    ParamSpec("seed", 0, "synthetic: noise seed", "", 0, 2 ** 31 - 1),
    ParamSpec("profile", "ideal", "synthetic: sensor errors (sim/profiles.py): ideal, or "
              "realistic (a real vehicle's IMU errors, lens distortion, map errors, dropped "
              "frames)", choices=("ideal", "realistic")),
    ParamSpec("start_time", 100.0, "synthetic: stamp of the first sample (ROS time)", "s",
              0.0, 4e9),
    ParamSpec("marker_map", "", "synthetic: marker map YAML; empty: the package's config/markers.yaml"),
    ParamSpec("compressed", False, "synthetic: also publish /camera/image_raw/compressed (png)"),
    ParamSpec("camera_outage_start", 0.0, "synthetic: sim time from which no images are "
              "published (a covered or failed camera; camera_info goes on)", "s", 0.0, 86400.0),
    ParamSpec("camera_outage_duration", 0.0, "synthetic: how long the outage lasts (0: none)",
              "s", 0.0, 86400.0),
    ParamSpec("publish_clock", True, "publish /clock (rosgraph_msgs/Clock) from the stamps"),
    ParamSpec("exit_when_done", True, "exit after the last message (else stay up idle)"),
    ParamSpec("wait_for_subscribers", 0, "before the first message, wait until each of "
              "wait_for_topics has this many matched subscribers (the estimator subscribes once "
              "it is ready)", "", 0, 100),
    ParamSpec("wait_for_topics", "/imu/data,/camera/image_raw,/camera/image_raw/compressed,"
              "/ground_truth/odom", "the topics wait_for_subscribers waits on (comma-separated; "
              "those this node does not publish are skipped)"),
    ParamSpec("wait_for_subscribers_timeout", 300.0, "how long wait_for_subscribers waits at most "
              "(a first start compiles the estimator's steps: 25 s on a quiet machine, 108 s seen "
              "with a fresh cache and both cores busy)",
              "s", 0.0, 3600.0),
    ParamSpec("start_delay", 0.5, "wall time to wait before the first message, for subscribers "
              "to match", "s", 0.0, 60.0),
)


def descriptor_for(spec: ParamSpec, live: frozenset[str] = frozenset()):
    """rcl_interfaces/ParameterDescriptor for ``spec``: description with unit and choices, range;
    read-only (with the reason in the description) unless ``spec.name`` is in ``live``."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    text = spec.description
    if spec.unit:
        text += f" [{spec.unit}]"
    if spec.choices:
        text += f"; one of {', '.join(spec.choices)}"
    read_only = spec.name not in live
    text += f" ({READ_ONLY_REASON if read_only else LIVE_NOTE})"
    d = ParameterDescriptor(description=text, read_only=read_only)
    kind = spec.kind
    if kind is float and (spec.min is not None or spec.max is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min if spec.min is not None else -1e308),
            to_value=float(spec.max if spec.max is not None else 1e308), step=0.0)]
    elif kind is int and (spec.min is not None or spec.max is not None):
        d.integer_range = [IntegerRange(from_value=int(spec.min if spec.min is not None else -2 ** 63),
                                        to_value=int(spec.max if spec.max is not None else 2 ** 63 - 1),
                                        step=1)]
    else:
        lo, hi = spec.min, spec.max
        if kind is list and (lo is not None or hi is not None):
            d.additional_constraints = f"each element in [{lo}, {hi}]"
    return d


def _default_for_ros(spec: ParamSpec) -> Any:
    if spec.kind is list:
        return [float(v) for v in spec.default]
    return spec.default


def declare_and_read(node: Any, specs: Iterable[ParamSpec],
                     allowed_extra: Iterable[str] = ("use_sim_time",),
                     live: frozenset[str] = frozenset()) -> dict[str, Any]:
    """Declare every spec on ``node`` (rclpy Node) and return the validated dotted values; those
    named in ``live`` are declared settable, the others read-only.

    Raises ConfigError naming the key and the reason for: a value of the wrong type or out of
    range, and a key given in a params file or on the command line that no spec declares.
    """
    from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                                  ParameterException)

    specs = tuple(specs)
    raw: dict[str, Any] = {}
    for spec in specs:
        try:
            p = node.declare_parameter(spec.name, _default_for_ros(spec),
                                       descriptor_for(spec, live))
        except InvalidParameterTypeException as e:
            raise ConfigError(f"parameter '{spec.name}' has the wrong type: {e}; expected "
                              f"{spec.kind.__name__} like {spec.default!r}") from None
        except InvalidParameterValueException as e:
            raise ConfigError(f"parameter '{spec.name}' is out of range: {e}") from None
        except ParameterException as e:
            raise ConfigError(f"parameter '{spec.name}': {e}") from None
        raw[spec.name] = p.value if spec.kind is not list else list(p.value)
    names = {s.name for s in specs} | set(allowed_extra)
    overrides: Mapping[str, Any] = getattr(node, "_parameter_overrides", {}) or {}
    unknown = sorted(k for k in overrides if k not in names and not k.startswith("qos_overrides."))
    if unknown:
        raise ConfigError(f"unknown parameter(s) {unknown} for node '{node.get_name()}'; "
                          f"known: {sorted(names)}")
    return validate_params(raw, specs)


def spec_table_markdown(specs: Iterable[ParamSpec]) -> str:
    """A markdown table of the specs (for the README)."""
    rows = ["| key | default | unit | range | description |", "| --- | --- | --- | --- | --- |"]
    for s in specs:
        rng = "" if s.min is None and s.max is None else f"[{s.min}, {s.max}]"
        if s.choices:
            rng = ", ".join(s.choices)
        rows.append(f"| `{s.name}` | `{s.default}` | {s.unit} | {rng} | {s.description} |")
    return "\n".join(rows)


def check_policy(values: Mapping[str, Any]) -> None:
    """Cross-key checks the per-key ranges cannot express."""
    if values["diagnostics.error_after"] < values["diagnostics.warn_after"]:
        raise ConfigError("parameter 'diagnostics.error_after' must be >= 'diagnostics.warn_after' "
                          f"({values['diagnostics.error_after']} < {values['diagnostics.warn_after']})")


def validate_changes(current: Mapping[str, Any], changes: Mapping[str, Any],
                     specs: Iterable[ParamSpec], live: frozenset[str]) -> dict[str, Any]:
    """The node's values after the runtime ``changes`` (dotted name -> new value), validated with
    the same tables as at start-up and :func:`check_policy`; ConfigError naming the key and the
    reason for a value out of range, of the wrong type, a read-only or an unknown key."""
    table = {s.name: s for s in specs}
    out = dict(current)
    for name, value in changes.items():
        if name not in table:
            raise ConfigError(f"unknown parameter '{name}'")
        if name not in live:
            raise ConfigError(f"parameter '{name}' is {READ_ONLY_REASON}")
        out[name] = table[name].validate(list(value) if table[name].kind is list else value)
    check_policy(out)
    return out


def check_params_files(argv: Iterable[str]) -> None:
    """Read every ``--params-file FILE`` of ``argv`` before rclpy does: a file that is missing or
    not valid YAML is a ConfigError naming the file, the line and the reason (rcl would only
    raise a bare RCLError from ``rclpy.init``)."""
    from ..core.config import load_yaml

    args = list(argv)
    for flag, path in zip(args, args[1:]):
        if flag == "--params-file":
            load_yaml(path)


def init_rclpy(args: list[str] | None, logger_name: str) -> bool:
    """``rclpy.init(args)`` for a node's ``main``; False (after a fatal log line naming the file
    and the reason, no traceback) when a params file or the ROS arguments are malformed."""
    import sys

    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    RCLError = _rclpy.RCLError

    log = rclpy.logging.get_logger(logger_name)
    try:
        check_params_files(sys.argv if args is None else args)
        rclpy.init(args=args)
    except ConfigError as e:
        log.fatal(f"invalid configuration: {e}")
        return False
    except RCLError as e:
        log.fatal(f"invalid ROS arguments: {e}")
        return False
    return True
