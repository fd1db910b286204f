"""``estimator_node`` (node name ``fiducial_ins``): IMU + downward camera over mapped markers.

Subscribes ``/imu/data`` (sensor_msgs/Imu), ``/camera/image_raw`` (sensor_msgs/Image mono8, bgr8,
rgb8) or, with ``image.compressed``, ``/camera/image_raw/compressed``, and ``/camera/camera_info``,
all with sensor-data QoS (best effort, volatile); ``~/set_pose``
(geometry_msgs/PoseWithCovarianceStamped). Publishes ``/fiducial_ins/odom`` at every IMU sample
once initialised, ``/fiducial_ins/path``, ``/fiducial_ins/markers``, ``/diagnostics`` and TF
world -> body when tf2_ros is importable. Service ``~/reset`` (std_srvs/Trigger).
The IMU bias estimate goes to ``/fiducial_ins/imu_bias`` (sensor_msgs/Imu, :func:`.feed.imu_bias`)
after each applied marker frame, from the result thread.

Threads and processes: with ``imu_reader:=thread`` (default) the IMU subscription is served by a
thread of its own that waits on it alone (an rclpy wait set with one subscription: no executor
round per message) and runs convert, predict, publish; with ``imu_reader:=executor`` the
executor runs it like any callback. The executor thread runs camera_info, the image callback
(convert, check, hand over), the services and the timers. Detection runs in a worker process
(:class:`~fiducial_ins_ros.detection_worker.DetectorProcess`: images through shared memory, no
rclpy there), so it never holds this process's GIL; a result thread applies its results at the
image's own stamp (roll-back and IMU replay in the fusion) under the pipeline's lock. The
worker has one image at a time, so with ``vision.tracking`` each image's prior is built from
the result of the image before it, as ``fiducial_ins run`` builds it (:mod:`.vision.tracking`).
A worker that dies is restarted and counted (``detector_worker_restarts`` in /diagnostics).
The IMU path
never waits for detection (unless
``image.max_wait_for_detection`` > 0 asks for reproducible replays: then each IMU sample is
processed once ``image.imu_lag_samples`` newer ones and an image stamped after it have arrived
and the images at or before it are out of detection (however late a loaded machine delivers
and detects them; at the latest ``max_wait_for_detection`` after the sample came, or once the
IMU and camera publishers are gone), so that the published odometry is that of the offline
run; the IMU thread does not wait for any of it).
Every callback only converts the message (:mod:`.feed`, :mod:`.conversions`) and feeds the shared
:class:`~fiducial_ins_ros.pipeline.Pipeline`.

Start-up: parameters (with ``extrinsics_from_tf``, the IMU and camera mountings from TF), the
publishers, the pipeline, :func:`warm_up` (numba compiles or loads every step the node calls),
then the subscriptions and ``ready`` in the log: a publisher waiting for subscribers waits for a
node that can keep up. At runtime the parameters in
:data:`~fiducial_ins_ros.ros.node_params.LIVE_PARAMS` can be set (validated with the start-up
tables, applied to the running pipeline); the others are read-only.
"""
from __future__ import annotations

import dataclasses
import gc
import itertools
import math
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from ..core.measurements import ImuSample
from ..core.rotations import quat_xyzw_to_euler
from ..detection_worker import DetectorProcess, WorkerDied
from ..vision.tracking import TrackScheduler
from ..errors import FiducialInsError, InputRejected
from ..io.cdr import ImuBiasEncoder, OdometryEncoder, PathEncoder
from ..pipeline import (LEVEL_NAMES, Pipeline, PipelineConfig,
                        pipeline_from_params)
from . import conversions as cv
from . import feed
from .node_stats import LatencyHistogram, LatencyTimeline, SequenceGaps
from .node_params import (ALL_ESTIMATOR_NODE_PARAMS, LIVE_PARAMS, check_policy, declare_and_read,
                          init_rclpy, validate_changes)

__all__ = ["EstimatorNode", "main", "warm_up"]

NODE_NAME = "fiducial_ins"
GIL_SWITCH_INTERVAL_S = 0.0005     # see main()
WARM_UP_SECONDS = 0.5              # of the synthetic stream, see warm_up()
WARM_UP_FRAME_LAG = 3              # IMU samples an image is held back, see warm_up()
WORKER_READY_TIMEOUT_S = 60.0      # at start, how long the node waits for the detection worker


def warm_up(values: dict[str, Any] | None = None) -> dict[str, float]:
    """Run a throwaway pipeline over :data:`WARM_UP_SECONDS` of the synthetic stream along the
    node's own code paths (IMU as CDR bytes, images and camera_info as messages, detection and
    measurement, start-up, marker updates at the image's stamp after :data:`WARM_UP_FRAME_LAG`
    newer IMU samples, i.e. roll-back and replay, odometry and path encoding), so that numba
    compiles, or loads from its cache, every specialisation the running node will call.

    Without it the first run after an install or a change compiled some of them at the first
    image or odometry (with the GIL held): 181 of 2001 odometry messages in a 10 s demo with a
    fresh cache. ``values``: the node's validated parameters (default: the defaults); the map
    and camera are the package's defaults, whatever the node uses (the types are the same).
    Returns ``{"seconds", "imu", "images", "states", "updates"}``.
    """
    from rclpy.serialization import serialize_message

    from ..core.config import validate_params
    from .sim_source import SimSettings, sim_messages

    t0 = time.monotonic()
    v = dict(validate_params({}, ALL_ESTIMATOR_NODE_PARAMS) if values is None else values)
    v.update(marker_map="", camera_info_file="", **{"init.use_given_pose": False})
    pipe = pipeline_from_params(v)
    odom_enc = OdometryEncoder("map", "base_link")
    path: list[tuple[int, list[float]]] = []
    held: deque[tuple[int, Any]] = deque()
    n = {"imu": 0, "images": 0, "states": 0, "updates": 0}
    settings = SimSettings(duration_s=WARM_UP_SECONDS, marker_map=pipe.marker_map,
                           estimator=pipe.config)
    for _, topic, msg in sim_messages(settings):
        if topic == "/imu/data":
            out = pipe.add_imu(feed.imu_sample(pipe, serialize_message(msg)))
            n["imu"] += 1
            if out is not None:
                vals = feed.odometry_values(pipe, out)
                if vals is not None:
                    odom_enc.encode(out.stamp_ns, vals)
                    path.append((out.stamp_ns, vals[0:7].tolist()))
                    n["states"] += 1
            while held and n["imu"] - held[0][0] >= WARM_UP_FRAME_LAG:
                frame, report = held.popleft()[1]
                n["updates"] += pipe.add_frame(frame, report) is not None
        elif topic == "/camera/camera_info":
            feed.camera_info(pipe, msg)
        elif topic == "/camera/image_raw":
            got = feed.image_mono(pipe, msg, False)
            if got is not None:
                t, img, camera = got
                held.append((n["imu"], pipe.measure(t, img, camera)))
                n["images"] += 1
    if path:
        stamps, poses = zip(*path)
        PathEncoder("map").encode(stamps[-1], stamps, poses)
    return {"seconds": time.monotonic() - t0, **{k: float(x) for k, x in n.items()}}


class EstimatorNode(Node):
    """The estimator node. ``kwargs`` go to rclpy's Node (e.g. ``parameter_overrides``).

    Raises ConfigError / MarkerMapError (from the constructor) for an invalid configuration.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = declare_and_read(self, ALL_ESTIMATOR_NODE_PARAMS, live=LIVE_PARAMS)
        check_policy(values)
        if values["extrinsics_from_tf"]:
            values = self._mountings_from_tf(values)
        self.values = values
        self.world = values["frames.world"]
        self.body = values["frames.body"]
        self._log_config(values)
        # Outputs first, then the pipeline and the warm-up, then the inputs: the node subscribes
        # to its sensors only once it can process them at their rate, so that a publisher that
        # waits for subscribers (sim_node's wait_for_subscribers) waits until it is ready.
        self._create_outputs(values)
        self._create_pipeline(values)
        # the detection worker imports cv2 and the vision code while this process warms up
        self._detector = DetectorProcess(self.pipe.marker_map, self.pipe.settings.measurement,
                                         slots=2, nice=int(values["image.worker_nice"]))
        t_worker = time.monotonic()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        try:
            self._warm_up(values)
            self._await_worker(t_worker)
            self._subscribe(values, steady)
            self._start_detection(values, steady)
            self._init_output_state(values)
        except BaseException:                   # the worker must not outlive a failed start
            self._detector.close()
            raise
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(f"ready; waiting for data: {self.pipe.waiting_reason()}")

    def _create_outputs(self, values: dict) -> None:
        """The publishers: odometry (history ``odom_queue_depth``), path, markers, diagnostics,
        bias estimates."""
        out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                             depth=int(values["odom_queue_depth"]),
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        self.pub_odom = self.create_publisher(Odometry, "/fiducial_ins/odom", out_qos)
        self.pub_path = self.create_publisher(Path, "/fiducial_ins/path", 5)
        self.pub_markers = self.create_publisher(MarkerArray, "/fiducial_ins/markers", 5)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # the IMU bias estimate (sensor_msgs/Imu: feed.imu_bias), after each applied marker frame
        self.pub_bias = self.create_publisher(Imu, "/fiducial_ins/imu_bias", 10)
        self._bias_enc = ImuBiasEncoder(self.body)
        self._bias_due = False

    def _create_pipeline(self, values: dict[str, Any]) -> None:
        """The pipeline (warmed up by :meth:`_warm_up` before any input is subscribed)."""
        self.compressed = bool(values["image.compressed"])
        self.pipe: Pipeline = pipeline_from_params(values)
        self.pipe.frame_listeners.append(self._on_frame_update)

    def _warm_up(self, values: dict[str, Any]) -> None:
        """:func:`warm_up` along the pipeline's paths, unless ``warm_up`` is false."""
        if values["warm_up"]:
            w = warm_up(values)
            self.get_logger().info(
                f"warmed up in {w['seconds']:.2f} s ({w['imu']:.0f} IMU samples, "
                f"{w['images']:.0f} images, {w['updates']:.0f} marker updates, "
                f"{w['states']:.0f} states; compiled steps loaded or compiled)")

    def _subscribe(self, values: dict[str, Any], steady: Clock) -> None:
        """The inputs (the IMU on its own thread or the executor's, camera, commands), TF and
        the timers."""
        imu_qos = _sensor_qos(values["imu_queue_depth"])
        # camera_info first: when both are ready in one executor round, it is taken first
        self.create_subscription(CameraInfo, "/camera/camera_info", self._on_camera_info,
                                 qos_profile_sensor_data)
        self._imu_reader = values["imu_reader"]
        self._imu_handle = None
        if self._imu_reader == "thread":
            # the subscription belongs to this node (remapped the usual way, seen in the graph)
            # but is not given to the executor: the IMU thread waits on it alone
            from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
            from rclpy.type_support import check_is_valid_msg_type

            check_is_valid_msg_type(Imu)            # loads the type support (as rclpy does)
            self._rclpy = _rclpy
            with self.handle:
                self._imu_handle = _rclpy.Subscription(self.handle, Imu, "/imu/data",
                                                       imu_qos.get_c_qos_profile())
            self._imu_wake = _rclpy.GuardCondition(self.context.handle)
        else:
            self.create_subscription(Imu, "/imu/data", self._on_imu, imu_qos)
        image_qos = _sensor_qos(values["image_queue_depth"])

        def on_image(msg: Any, info: Any) -> None:     # two arguments: rclpy passes the info
            self._on_image(msg, info)

        if self.compressed:
            self.create_subscription(CompressedImage, "/camera/image_raw/compressed", on_image,
                                     image_qos)
        else:
            self.create_subscription(Image, "/camera/image_raw", on_image, image_qos)
        self.create_subscription(PoseWithCovarianceStamped, "~/set_pose", self._on_set_pose, 10)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_timer(values["diagnostics.period"], self._publish_diagnostics, clock=steady)
        self.create_timer(values["path.publish_period"], self._publish_path, clock=steady)
        self._tf = None
        if values["publish_tf"]:
            try:
                from tf2_ros import TransformBroadcaster

                self._tf = TransformBroadcaster(self)
            except ImportError:
                self.get_logger().warning("TF is off: tf2_ros is not importable here; world -> "
                                          "body is still published as /fiducial_ins/odom")

    def _await_worker(self, t0: float) -> None:
        """The detection worker process (started at ``t0``) ready (imports done) before the node
        subscribes to images: one still starting on a busy machine made the node drop its first
        images."""
        try:
            ready = self._detector.wait_ready(WORKER_READY_TIMEOUT_S)
        except WorkerDied as e:                 # the result thread restarts it
            self.get_logger().error(f"{e}; it will be restarted")
            return
        if ready:
            self.get_logger().info(f"detection worker process {self._detector.pid} ready in "
                                   f"{time.monotonic() - t0:.2f} s")
        else:
            self.get_logger().warning(f"detection worker process {self._detector.pid} not ready "
                                      f"after {WORKER_READY_TIMEOUT_S:.0f} s; going on")

    def _start_detection(self, values: dict[str, Any], steady: Clock) -> None:
        """The detection worker's result thread (the worker runs: _await_worker) and the IMU
        thread."""
        self._cond = threading.Condition()
        self._queue: deque[tuple[int, float, np.ndarray, Any, int]] = deque()  # waiting images
        self._jobs: dict[int, tuple[float, int]] = {}      # sent to the worker: job -> (t, ns)
        # tracking (vision/tracking.py): one job at a time in the worker, so frame i's prior is
        # built once frame i - 1's result was recorded, as in fiducial_ins run
        self._track = TrackScheduler(self.pipe.settings.measurement.tracking)
        self._job_frame: dict[int, int] = {}
        self._job_ids = iter(range(1, 1 << 62))
        self._in_detection: list[float] = []          # stamps queued or being detected
        self._queue_size = int(values["image.queue_size"])
        self._max_wait = float(values["image.max_wait_for_detection"])
        self._imu_lag: deque[tuple[ImuSample, float]] = deque()   # (sample, arrival monotonic)
        self._imu_lag_n = int(values["image.imu_lag_samples"])
        self._newest_image_t = -math.inf               # the newest image stamp received [s]
        # the inputs' publishers, looked up when the held samples went quiet (_stream_ended)
        self._input_topics = [self.resolve_topic_name(t) for t in (
            "/imu/data", "/camera/image_raw/compressed" if self.compressed
            else "/camera/image_raw")]
        self._ended_logged = False
        # the executor's 0.1 s ticks (reproducible mode): the tick of the last image taken, and
        # the tick at which the publishers were first seen gone (_stream_ended)
        self._ticks = 0
        self._image_tick = 0
        self._gone_tick: int | None = None
        self._publishers_seen = False     # an input publisher was in the graph (_lag_tick)
        if self._max_wait > 0.0:
            self.create_timer(0.1, self._lag_tick, clock=steady)
        self._stop = False
        self._detector_config: Any = None          # vision settings changed at runtime, to apply
        self._restart_walls: deque[float] = deque(maxlen=5)
        self._worker = threading.Thread(target=self._result_loop, name="detection-results",
                                        daemon=True)
        self._worker.start()
        self._imu_thread = None
        if self._imu_handle is not None:
            self._imu_thread = threading.Thread(target=self._imu_loop, name="imu", daemon=True)
            self._imu_thread.start()

    def _init_output_state(self, values: dict[str, Any]) -> None:
        """What the outputs keep between messages: path, map, latency statistics, encoders."""
        self._path: deque = deque(maxlen=int(values["path.max_length"]))
        self._path_period_ns = int(values["path.period"] * 1e9)
        self._last_path_ns: int | None = None
        self._map_positions = {int(i): m.r_G_iG for i, m in self.pipe.marker_map.markers.items()}
        self._map_period = float(values["markers.map_period"])
        self._last_map_wall = -math.inf
        self._callback_us: deque[float] = deque(maxlen=5000)
        self._stamp_latency_ms: deque[float] = deque(maxlen=5000)
        self._imu_transport_ms: deque[float] = deque(maxlen=5000)
        self._imu_wakeup_ms: deque[float] = deque(maxlen=5000)
        self._imu_seq = SequenceGaps()
        self._image_seq = SequenceGaps()
        self._latency = LatencyTimeline()           # run, start-up, steady state, per second
        self._minute_hist = LatencyHistogram()       # the current wall-clock minute
        self._minute_start = time.monotonic()
        self._minute_stats: tuple[int, float, float, int] | None = None  # index, p50, p99, n
        self._minute_index = 0
        self._rate_ref: tuple[float, dict[str, int]] = (time.monotonic(), {})
        # odometry and path leave as CDR bytes (io.cdr): no Python message to build and convert
        self._odom_enc = OdometryEncoder(self.world, self.body)
        self._path_enc = PathEncoder(self.world)
        self._nan_logged = False
        self._rejections_logged: dict[str, int] = {}

    # ---- start-up --------------------------------------------------------------------------------
    def _log_config(self, values: dict[str, Any]) -> None:
        lines = [f"  {k} = {v}" for k, v in sorted(values.items())]
        self.get_logger().info("configuration:\n" + "\n".join(lines))

    def _mountings_from_tf(self, values: dict[str, Any]) -> dict[str, Any]:
        """``extrinsics_from_tf``: the values with the IMU and camera mountings of the TF
        transforms frames.body -> frames.imu / frames.camera (tf2_ros, from /tf_static), each
        waited for up to ``extrinsics_tf_timeout``; one not found (or malformed) keeps its
        parameters. Logs which source each mounting came from."""
        from ..core.config import validate_params

        log = self.get_logger()
        body = values["frames.body"]
        frames = {"IMU": values["frames.imu"], "camera": values["frames.camera"]}
        try:
            from tf2_ros import Buffer, TransformException, TransformListener
        except ImportError:
            log.warning("extrinsics_from_tf: tf2_ros is not importable here, so /tf_static "
                        "cannot be read; the IMU and camera mountings come from the parameters")
            return values
        from rclpy.duration import Duration
        from rclpy.time import Time

        timeout = float(values["extrinsics_tf_timeout"])
        buffer = Buffer()
        listener = TransformListener(buffer, self, spin_thread=True)
        found: dict[str, dict[str, list[float]]] = {}
        try:
            for what, frame in frames.items():
                try:
                    tf = buffer.lookup_transform(body, frame, Time(),
                                                 timeout=Duration(seconds=timeout))
                    found[what] = cv.extrinsics_params(
                        tf if what == "IMU" else None, tf if what == "camera" else None,
                        body, frames["IMU"], frames["camera"])
                except TransformException as e:
                    log.warning(f"extrinsics: no transform {body} -> {frame} within {timeout} s "
                                f"({type(e).__name__}: {e}); {what} mounting from the parameters")
                except FiducialInsError as e:
                    log.error(f"extrinsics: TF {body} -> {frame} unusable ({e}); {what} "
                              "mounting from the parameters")
        finally:
            unregister = getattr(listener, "unregister", None)
            if unregister is not None:
                unregister()           # no /tf subscription for the rest of the run
        merged = dict(values)
        for what, params in found.items():
            merged.update(params)
            log.info(f"extrinsics: {what} mounting from TF {body} -> {frames[what]}: " +
                     ", ".join(f"{k} = {np.round(v, 6).tolist()}" for k, v in params.items()))
        for what in frames:
            if what not in found:
                log.info(f"extrinsics: {what} mounting from the parameters")
        return validate_params(merged, ALL_ESTIMATOR_NODE_PARAMS)

    # ---- parameters at runtime ------------------------------------------------------------------
    def _own_changes(self, params: list) -> dict[str, Any]:
        names = {s.name for s in ALL_ESTIMATOR_NODE_PARAMS}
        return {p.name: p.value for p in params if p.name in names}

    def _check_parameters(self, params: list) -> Any:
        """``ros2 param set`` and friends: validate with the start-up tables (range, type,
        cross-key policy); only :data:`LIVE_PARAMS` may change (the others are declared
        read-only, so rclpy refuses them before this is asked)."""
        from rcl_interfaces.msg import SetParametersResult

        try:
            validate_changes(self.values, self._own_changes(params), ALL_ESTIMATOR_NODE_PARAMS,
                             LIVE_PARAMS)
        except FiducialInsError as e:
            self.get_logger().warning(f"parameter change rejected: {e}")
            return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list) -> None:
        """Apply accepted changes to the running pipeline (after rclpy has set them)."""
        changes = self._own_changes(params)
        if not changes:
            return
        new = validate_changes(self.values, changes, ALL_ESTIMATOR_NODE_PARAMS, LIVE_PARAMS)
        old, self.values = self.values, new
        pipe = self.pipe
        with pipe.lock:
            old_fresh = Pipeline(pipe.settings, pipe.marker_map)
            new_fresh = Pipeline(PipelineConfig.from_params(new), pipe.marker_map)
            for part in (lambda p: p, lambda p: p.fusion, lambda p: p.fusion.ekf,
                         lambda p: p.fusion.startup, lambda p: p.fusion.policy):
                adopt_configuration(part(pipe), part(old_fresh), part(new_fresh))
        if pipe.settings.measurement != old_fresh.settings.measurement:
            with self._cond:      # the worker measures with its own copy: the result thread,
                self._detector_config = pipe.settings.measurement     # which owns it, restarts it
        self._path_period_ns = int(new["path.period"] * 1e9)
        if new["path.max_length"] != self._path.maxlen:
            self._path = deque(self._path, maxlen=int(new["path.max_length"]))
        self.get_logger().info("parameters changed: " + ", ".join(
            f"{k} {old[k]} -> {new[k]}" for k in sorted(changes) if old[k] != new[k]))

    # ---- callbacks: convert and feed -----------------------------------------------------------
    def _imu_loop(self) -> None:
        """``imu_reader:=thread``: wait on the IMU subscription alone, take every message there
        is, process each (module docstring). Also flushes the reproducible mode's lag."""
        _rclpy = self._rclpy
        ws = _rclpy.WaitSet(1, 1, 0, 0, 0, 0, self.context.handle)
        h = self._imu_handle
        while not self._stop:
            try:
                ws.clear_entities()
                ws.add_subscription(h)
                ws.add_guard_condition(self._imu_wake)
                ws.wait(100_000_000)                # 0.1 s: also the lag drain period
                while not self._stop:
                    with h:
                        got = h.take_message(Imu, True)      # CDR bytes: io.cdr reads them
                    if got is None:
                        break
                    self._imu_arrival(got[1])
                    self._on_imu(got[0])
                if self._max_wait > 0.0:    # reproducible mode: most samples go from here
                    self._drain_imu_lag()
            except Exception as e:          # context shut down under us (SIGINT), or a bug
                if self._stop or not self.context.ok():
                    return
                self.get_logger().error(f"IMU thread: {type(e).__name__}: {e}",
                                        throttle_duration_sec=5.0)
                time.sleep(0.01)

    def _imu_arrival(self, info: dict) -> None:
        """Transport figures of one IMU message from its rmw message info: publish -> received
        by the middleware (``imu_transport_ms``), received -> taken here (``imu_wakeup_ms``: the
        thread's wake-up, GIL included), and messages lost between the publisher and this
        thread, counted from gaps in the publication sequence numbers (``imu_lost_before_take``:
        lost in transport, or overwritten in the subscription queue (``imu_queue_depth``) while
        this thread did not run; a number that goes back is a restarted publisher; with two
        publishers on the topic the count is meaningless)."""
        now = time.time_ns()
        src, rcv = info.get("source_timestamp"), info.get("received_timestamp")
        if src and rcv:
            self._imu_transport_ms.append((rcv - src) * 1e-6)
            self._imu_wakeup_ms.append((now - rcv) * 1e-6)
        lost = self._imu_seq.feed(info.get("publication_sequence_number"))
        if lost:
            self.pipe.count_rejection("imu_lost_before_take", lost)

    def _on_imu(self, msg: Imu) -> None:
        t_cb = time.perf_counter()
        sample = feed.imu_sample(self.pipe, msg)
        if self._max_wait <= 0.0:
            self._process_imu(sample, t_cb)
            return
        self._imu_lag.append((sample, time.monotonic()))   # reproducible mode (docstring)
        self._ended_logged = False
        self._drain_imu_lag()

    def _lag_tick(self) -> None:
        """Reproducible mode, every 0.1 s on the executor: count the tick (:meth:`_stream_ended`)
        and, when the IMU is read on the executor, drain the lag."""
        self._ticks += 1
        if not self._publishers_seen:
            self._publishers_seen = any(self.count_publishers(t) for t in self._input_topics)
        if self._imu_reader != "thread":
            self._drain_imu_lag()

    def _drain_imu_lag(self) -> None:
        """Reproducible mode: process the lag's samples that may go, in order: one with
        ``image.imu_lag_samples`` newer ones behind it, an image stamped after it received (the
        images arrive in stamp order: every image before it is here) and no image stamped at or
        before it still in detection; or one that waited ``image.max_wait_for_detection`` since
        it arrived (a camera that stopped, a worker far behind; counted as
        ``imu_wait_for_image_timeout`` or ``imu_wait_for_detection_timeout``); at the end of a
        replay (:meth:`_stream_ended`) every sample whose images are out of detection. Nothing here
        waits for detection: the thread goes on taking IMU messages from the subscription (a
        thread that waited let its queue overflow on a loaded machine), and a detection result
        wakes it (:meth:`_result_loop`); it only takes the image lock once per call, briefly.
        A pause of the IMU stream releases nothing: a publisher stalled for 0.3 s on a loaded
        machine did, and the samples passed images still on their way."""
        lag = self._imu_lag
        now = time.monotonic()
        ended = self._stream_ended(now)
        shift = self.pipe.fusion.camera_shift()
        newest = self._newest_image_t + shift                  # on the IMU clock
        # the oldest image in detection, on the IMU clock: a snapshot serves the whole call
        # (images only leave detection, or join it newer than every sample here)
        with self._cond:
            oldest = min(self._in_detection, default=math.inf) + shift
        while lag:
            sample, arrived = lag[0]
            imaged = newest > sample.t or ended
            detecting = oldest <= sample.t
            if now - arrived < self._max_wait:
                if (len(lag) <= self._imu_lag_n and not ended) or not imaged or detecting:
                    return
            elif not imaged:
                self.pipe.count_rejection("imu_wait_for_image_timeout")
            elif detecting:
                self.pipe.count_rejection("imu_wait_for_detection_timeout")
            if ended:
                self.pipe.count_rejection("imu_released_at_stream_end")
            lag.popleft()
            self._process_imu(sample, time.perf_counter())

    def _stream_ended(self, now: float) -> bool:
        """Reproducible mode: whether the held samples can have no image after them any more:
        they went quiet (0.1 s since the newest arrived), neither input topic has a publisher
        left of those once seen (the bag's player ended or the camera and IMU drivers are gone),
        and the executor ticked twice since that was first seen without taking an image (an
        image delivered before the player left but not taken yet, the executor busy or stalled,
        is taken in the executor's wait before its second tick). The held samples then go, those whose
        images are out of detection, without waiting ``image.max_wait_for_detection`` or for
        ``image.imu_lag_samples`` newer ones; counted as ``imu_released_at_stream_end``. So the
        wait can be long enough for a machine that stalls the player for seconds (a CI run
        did, for 5 s: 7 samples timed out and the replay differed from the run)."""
        lag = self._imu_lag
        # "gone" only after they were seen: a precaution (not observed), since the graph may
        # list a player's publishers later than their first messages arrive
        if not lag or not self._publishers_seen or now - lag[-1][1] < 0.1 \
                or any(self.count_publishers(t) for t in self._input_topics):
            self._gone_tick = None
            return False
        if self._gone_tick is None or self._image_tick > self._gone_tick:
            self._gone_tick = self._ticks       # (re)start: two ticks with no image from here
            return False
        if self._ticks - self._gone_tick < 2:
            return False
        if not self._ended_logged:
            self._ended_logged = True
            self.get_logger().info(f"the IMU and image publishers are gone: {len(lag)} held IMU "
                                   "samples go without waiting for an image after them")
        return True

    def _process_imu(self, sample: ImuSample, t_cb: float) -> None:
        out = self.pipe.add_imu(sample)
        self._log_events()
        if out is None:
            return
        v = feed.odometry_values(self.pipe, out)
        if v is None:
            if not self._nan_logged:
                self.get_logger().error("a non-finite state was not published (counted as "
                                        "odom_non_finite in /diagnostics)")
                self._nan_logged = True
            return
        self.pub_odom.publish(self._odom_enc.encode(out.stamp_ns, v))
        self._callback_us.append((time.perf_counter() - t_cb) * 1e6)
        lat_ms = (time.time_ns() - out.stamp_ns) * 1e-6
        self._stamp_latency_ms.append(lat_ms)
        self._latency.add(lat_ms, t_cb)
        self._minute_hist.add(lat_ms)
        if self._tf is not None:
            self._tf.sendTransform(cv.transform_stamped(out.stamp_ns, v[0:3], v[3:7], self.world,
                                                        self.body))
        if self._last_path_ns is None or out.stamp_ns - self._last_path_ns >= self._path_period_ns \
                or out.stamp_ns < self._last_path_ns:
            self._last_path_ns = out.stamp_ns
            self._path.append((out.stamp_ns, v[0:7].tolist()))

    def _on_image(self, msg: Any, info: Any = None) -> None:
        """Convert and check (executor thread), then queue for the worker; when the worker falls
        behind, the oldest waiting image is dropped and counted (image_dropped_busy). Images
        lost before the executor took them (overwritten in the ``image_queue_depth`` queue, or
        in transport) are counted from gaps in the publication sequence numbers
        (``image_lost_before_take``; ``info`` is the rmw message info, which rclpy passes to the
        subscription's two-argument callback)."""
        lost = self._image_seq.feed(info.get("publication_sequence_number")
                                    if isinstance(info, dict) else None)
        if lost:
            self.pipe.count_rejection("image_lost_before_take", lost)
        got = feed.image_mono(self.pipe, msg, self.compressed)
        if got is None:
            return
        t, img, camera = got
        stamp_ns = cv.stamp_to_ns(msg.header.stamp)
        with self._cond:
            if len(self._queue) >= self._queue_size:
                _, t_old, _, _, _ = self._queue.popleft()
                self._in_detection.remove(t_old)
                self.pipe.count_rejection("image_dropped_busy")
            self._queue.append((next(self._job_ids), t, img, camera, stamp_ns))
            self._in_detection.append(t)
            self._dispatch()
            self._cond.notify_all()
        if self._max_wait > 0.0:
            # reproducible mode: IMU samples before t may go (the newest, not the largest, stamp:
            # after a bag restarted the stamps start again; one out of order only holds longer)
            self._newest_image_t = t
            self._image_tick = self._ticks
            if self._imu_reader == "thread":
                self._imu_wake.trigger_guard_condition()

    def _dispatch(self) -> None:
        """Send waiting images to the worker while it has a free slot (``self._cond`` held).
        One image at a time in the worker: those waiting here can still be dropped for newer."""
        while self._queue and not self._jobs:
            job, t, img, camera, stamp_ns = self._queue[0]
            try:     # checked now, not on arrival: camera_info may come just after its image
                camera = self.pipe.check_image(img, camera)
            except InputRejected as e:
                self._queue.popleft()
                self._in_detection.remove(t)
                self.get_logger().warning(f"image rejected: {e}", throttle_duration_sec=5.0)
                continue
            i = self._track.upcoming
            try:
                if not self._detector.submit(job, t, img, camera, track=self._track.prior(i)):
                    return
            except WorkerDied:
                return                          # the result thread restarts it
            self._track.next_frame()
            self._track.sent(i)
            self._job_frame[job] = i
            self._queue.popleft()
            self._jobs[job] = (t, stamp_ns)

    def _result_loop(self) -> None:
        """Results of the worker, applied at their stamps; a dead worker is restarted."""
        while not self._stop:
            if self._detector_config is not None:
                self._reconfigure_detector()
            det = self._detector
            try:
                if not det.poll(0.2):
                    continue
                with self._cond:
                    res = det.recv()
            except WorkerDied as e:
                if self._stop:
                    return
                self._restart_detector(str(e))
                continue
            except (OSError, ValueError):       # closed by stop()
                return
            kind, job = res[0], res[1]
            with self._cond:
                t, stamp_ns = self._jobs.pop(job, (math.nan, 0))
                i = self._job_frame.pop(job, None)
                if i is not None:
                    self._track.record(i, res[3].track if kind == "ok" else None)
            try:
                if kind == "ok":
                    self.pipe.add_frame(res[2], res[3])
                    self._log_events()
                    self._publish_markers(stamp_ns)
                    self._publish_bias()
                else:
                    self.pipe.count_rejection("image_detector_error")
                    self.get_logger().error(f"image at {t:.3f} s: detection failed: {res[2]}",
                                            throttle_duration_sec=5.0)
            except Exception as e:       # a fault here must not stop the node
                self.pipe.count_rejection("image_apply_error")
                self.get_logger().error(f"image at {t:.3f} s: applying it failed: "
                                        f"{type(e).__name__}: {e}", throttle_duration_sec=5.0)
            finally:
                with self._cond:
                    if t in self._in_detection:
                        self._in_detection.remove(t)
                    self._dispatch()
                    self._cond.notify_all()
                if self._max_wait > 0.0 and self._imu_reader == "thread":
                    self._imu_wake.trigger_guard_condition()    # held IMU samples may go

    def _restart_worker(self, lost_reason: str) -> int:
        """Start a new detection worker (with ``self._detector.config``); the images the old one
        had are dropped and counted as ``lost_reason``. Returns how many."""
        with self._cond:
            lost = self._detector.restart()
            for job in lost:
                t, _ = self._jobs.pop(job, (None, 0))
                i = self._job_frame.pop(job, None)
                if i is not None:
                    self._track.record(i, None)
                if t is not None and t in self._in_detection:
                    self._in_detection.remove(t)
                self.pipe.count_rejection(lost_reason)
            self._dispatch()
            self._cond.notify_all()
        return len(lost)

    def _reconfigure_detector(self) -> None:
        """Restart the worker with the vision settings changed at runtime (result thread)."""
        with self._cond:
            self._detector.config, self._detector_config = self._detector_config, None
        n = self._restart_worker("image_lost_to_reconfiguration")
        self.get_logger().info(f"detection worker restarted with the new vision settings as "
                               f"process {self._detector.pid} ({n} image(s) lost)")

    def _restart_detector(self, why: str) -> None:
        """The worker died: count it, drop what it had, start a new one (at most 5 per 10 s)."""
        self.pipe.count_rejection("detector_worker_restarts")
        now = time.monotonic()
        if len(self._restart_walls) == self._restart_walls.maxlen and \
                now - self._restart_walls[0] < 10.0:
            time.sleep(1.0)                     # dying at once again and again: slow down
        self._restart_walls.append(time.monotonic())
        n = self._restart_worker("image_detector_error")
        self.get_logger().error(f"{why}; {n} image(s) lost; restarted as process "
                                f"{self._detector.pid}")

    def _on_camera_info(self, msg: CameraInfo) -> None:
        changed = feed.camera_info(self.pipe, msg)
        if changed:
            c = self.pipe.camera
            self.get_logger().info(f"camera: {c.width}x{c.height}, fx {c.fx:.1f}, fy {c.fy:.1f}, "
                                   f"{c.distortion_model} {np.round(c.D, 5).tolist()}")
        elif changed is None:
            self.get_logger().warning("camera_info rejected (see /diagnostics)",
                                      throttle_duration_sec=5.0)

    def _on_set_pose(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            stamp_ns = cv.stamp_to_ns(msg.header.stamp)
            self.pipe.time.seconds(stamp_ns)
            t, r, q, cov = cv.pose_with_covariance_to_plain(msg, int(self.pipe.time.epoch_ns))
            alpha = quat_xyzw_to_euler(q)
            cov_e = cv.pose_covariance_to_euler(alpha, cov)
            cov_e += np.eye(6) * 1e-12
            self.pipe.set_pose(t, r, alpha, cov_e)
        except (InputRejected, ValueError) as e:
            self.pipe.count_rejection("set_pose_rejected")
            self.get_logger().warning(f"~/set_pose rejected: {e}")
            return
        self.get_logger().info(f"pose set by ~/set_pose: position {np.round(r, 3).tolist()}")
        self._log_events()

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.pipe.reset("reset by the ~/reset service")
        self._path.clear()
        self._log_events()
        response.success = True
        response.message = "estimator reset; it re-initialises from the next image with enough markers"
        return response

    # ---- outputs ---------------------------------------------------------------------------------
    def _log_events(self) -> None:
        for e in self.pipe.new_events():
            text = f"{e.kind}: {e.message}"
            if e.kind in ("reset", "recovery"):
                self.get_logger().warning(text)
            else:
                self.get_logger().info(text)

    def _publish_markers(self, stamp_ns: int) -> None:
        now = time.monotonic()
        include_map = now - self._last_map_wall >= self._map_period
        if include_map:
            self._last_map_wall = now
        self.pub_markers.publish(cv.marker_array(
            stamp_ns, self.world, self._map_positions, self.pipe.marker_map.default_size,
            self.pipe.last_seen_ids, self.pipe.last_used_ids, include_map))

    def _on_frame_update(self, fu: Any) -> None:
        self._bias_due = True       # published by the result thread, never on the IMU path

    def _publish_bias(self) -> None:
        """The bias estimate once per applied marker frame (a frame applied later, in the IMU
        thread, is published with the next detection result)."""
        if not self._bias_due:
            return
        self._bias_due = False
        out = feed.imu_bias(self.pipe, self._bias_enc)
        if out is not None:
            self.pub_bias.publish(out[1])

    def _publish_path(self) -> None:
        if self._path:
            stamps, poses = zip(*list(self._path))  # list(): one atomic copy (GIL held)
            self.pub_path.publish(self._path_enc.encode(self._last_path_ns or 0, stamps, poses))

    def _publish_diagnostics(self) -> None:
        level, message, values = self.pipe.status()
        now = time.monotonic()
        t_ref, ref = self._rate_ref
        counts = {k: int(values.get(k, 0)) for k in ("imu_received", "images_received",
                                                      "states_out", "images_processed")}
        dt = now - t_ref
        if dt > 0 and ref:
            for k, n in counts.items():
                values[f"rate.{k}_hz"] = (n - ref.get(k, 0)) / dt
        self._rate_ref = (now, counts)
        with self._cond:
            values["images_waiting"] = len(self._queue)
            values["images_in_detection"] = len(self._jobs)
            values["detector_worker_pid"] = self._detector.pid
            values["detector_worker_alive"] = self._detector.alive()
            if self._track.enabled:                 # as fiducial_ins run prints them
                for mode, n in self._track.counts.items():
                    values[f"detection.{mode}_images"] = n
        for name, q in (("imu_callback_us", self._callback_us),
                        ("stamp_to_publish_ms", self._stamp_latency_ms),
                        ("imu_transport_ms", self._imu_transport_ms),
                        ("imu_wakeup_ms", self._imu_wakeup_ms)):
            if q:
                a = np.fromiter(q, float)
                values[f"{name}.p50"] = float(np.percentile(a, 50))
                values[f"{name}.p99"] = float(np.percentile(a, 99))
        if now - self._minute_start >= 60.0:      # close the minute (wall clock since start)
            h = self._minute_hist
            self._minute_index += 1
            if h.n:
                self._minute_stats = (self._minute_index, h.quantile(0.5), h.quantile(0.99), h.n)
            self._minute_hist = LatencyHistogram()
            self._minute_start = now
        if self._minute_stats is not None:
            k, p50, p99, n = self._minute_stats
            values["stamp_to_publish_ms.minute_index"] = k
            values["stamp_to_publish_ms.minute_p50"] = p50
            values["stamp_to_publish_ms.minute_p99"] = p99
            values["stamp_to_publish_ms.minute_count"] = n
        for k, v in itertools.chain(self._latency.values().items(),
                                    self._latency.close_window(time.perf_counter()).items()):
            values[f"stamp_to_publish_ms.{k}"] = v
        values["level"] = LEVEL_NAMES[level]
        self._log_new_rejections()
        self.pub_diag.publish(cv.diagnostic_array(
            self.get_clock().now().nanoseconds, f"{NODE_NAME}: estimator", NODE_NAME, level,
            message, values))

    def _log_new_rejections(self) -> None:
        """One warning per diagnostics period listing the inputs rejected since the last one."""
        now = self.pipe.rejection_counts()
        new = {k: n - self._rejections_logged.get(k, 0) for k, n in sorted(now.items())
               if n > self._rejections_logged.get(k, 0)}
        self._rejections_logged = now
        if new:
            self.get_logger().warning("rejected since the last report: " +
                                      ", ".join(f"{n} {k}" for k, n in new.items()))

    # ---- shutdown --------------------------------------------------------------------------------
    def stop(self) -> None:
        """End the IMU and result threads and the detection worker (also after SIGINT)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._imu_thread is not None:
            try:
                self._imu_wake.trigger_guard_condition()
            except Exception:
                pass
            self._imu_thread.join(timeout=2.0)
        self._worker.join(timeout=2.0)
        self._detector.close()
        if self._imu_handle is not None and not self._imu_thread.is_alive() \
                and not self._worker.is_alive():   # the result thread triggers the wake too
            self._imu_handle.destroy_when_not_in_use()
            self._imu_wake.destroy_when_not_in_use()
            self._imu_handle = None


def _same_value(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b))
    if dataclasses.is_dataclass(a):
        return all(_same_value(getattr(a, f.name), getattr(b, f.name))
                   for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b))
    return a == b


def _plain(v: Any) -> bool:
    """A value (not an object with a state or an identity): what a configuration derives."""
    if isinstance(v, (bool, int, float, str, type(None), np.ndarray, np.generic)):
        return True
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return all(_plain(getattr(v, f.name)) for f in dataclasses.fields(v))
    if isinstance(v, tuple):
        return all(_plain(x) for x in v)
    return False


def adopt_configuration(obj: Any, old_fresh: Any, new_fresh: Any) -> list[str]:
    """Give the running ``obj`` the configuration of ``new_fresh``, keeping its state: every
    plain attribute (numbers, arrays, configs; :func:`_plain`) in which a fresh instance built
    from the old configuration (``old_fresh``) and one built from the new (``new_fresh``) differ
    is derived from the configuration, and is copied from ``new_fresh``; the rest (state,
    counters, history, locks) stays. Returns the names copied. This keeps the one place where
    each derived quantity is computed (the constructors) the only one."""
    a, b = vars(old_fresh), vars(new_fresh)
    changed = [k for k, v in b.items()
               if k in vars(obj) and _plain(v) and not _same_value(a.get(k), v)]
    for k in changed:
        setattr(obj, k, b[k])
    return changed


def _sensor_qos(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with a queue of ``depth`` messages."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def make_executor(kind: str) -> Any:
    """The rclpy executor named by the ``executor`` parameter."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "multi":
        from rclpy.executors import MultiThreadedExecutor

        return MultiThreadedExecutor(num_threads=2)
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def main(args: list[str] | None = None) -> int:
    """``estimator_node [--ros-args ...]``: exit status 2 for an invalid configuration.
    ``estimator_node --warm-up``: only :func:`warm_up` with the defaults, to fill numba's cache
    (``make`` runs it after installing), then exit."""
    from rclpy.executors import ExternalShutdownException

    argv = sys.argv[1:] if args is None else list(args)
    if argv[:1] == ["--warm-up"]:
        w = warm_up()
        print(f"estimator_node: warmed up in {w['seconds']:.1f} s ({w['updates']:.0f} marker "
              f"updates, {w['states']:.0f} states)")
        return 0 if w["states"] > 0 and w["updates"] > 0 else 1

    if not init_rclpy(args, NODE_NAME):
        return 2
    try:
        node = EstimatorNode()
    except FiducialInsError as e:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid configuration: {e}")
        rclpy.try_shutdown()
        return 2
    executor = make_executor(node.values["executor"])
    executor.add_node(node)
    try:
        # Everything built so far (rclpy, numpy, cv2, the map, the pipeline) lives as long as the
        # node: move it out of the cyclic collector's view, so that full collections, which pause
        # every thread, only walk what the running node allocates. (Inside the try: a SIGINT
        # during the collection must shut down like one during spin.)
        gc.collect()
        gc.freeze()
        # The IMU thread wakes from a wait that released the GIL and then needs it back; a
        # thread running Python (the executor's image, path or diagnostics callbacks, the
        # roll-back in the result thread) only hands it over at the switch interval, 5 ms by
        # default: that was the tail of the IMU-to-odometry latency. 0.5 ms bounds the wait.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.stop()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
