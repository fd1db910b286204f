"""Offline, no DDS: write a simulated bag, and run the estimator over a bag as fast as it goes.

``run_bag`` feeds the :class:`~fiducial_ins_ros.pipeline.Pipeline` exactly as the node does (same
conversions, same calls, in the bag's order), so that its /fiducial_ins/odom equals what the node
publishes for the same bag (test/test_pipeline.py and the end-to-end test check this). Detection
of the next images runs ahead in ``workers`` detection processes
(:class:`~fiducial_ins_ros.detection_worker.DetectorProcess`, one core each; 0: in this process);
results are applied in bag order, so the output does not depend on how many there are. With
``vision.tracking`` an image between keyframes is sent only once the result of the image before
it is back (its prior is built from that result, :class:`~.vision.tracking.TrackScheduler`):
the images of one keyframe interval are a serial chain, the chains run in parallel, and the run
reads ahead as many intervals as the workers have slots, so that each worker always has a batch
of chains waiting (:meth:`_Detection.ahead`).

What the run writes (:data:`RUN_OUTPUT_TOPICS`): the odometry, ``/diagnostics`` (the key/values
the node publishes, once per second of bag time and at the end), ``/fiducial_ins/imu_bias`` (the
bias estimate as sensor_msgs/Imu after each applied marker frame, :func:`.ros.feed.imu_bias`),
``/fiducial_ins/frame_updates`` (one std_msgs/Float64MultiArray per applied image,
:data:`.io.cdr.FRAME_UPDATE_FIELDS`) and the input's ground truth (odometry and biases),
unchanged. A message whose bytes do not decode is counted as rejected (``imu_malformed``,
``image_malformed``, ``camera_info_malformed``) and the run goes on; damage to the bag itself
stops it.
"""
from __future__ import annotations

import math
import select
import sys
import time
from collections import deque
from multiprocessing.connection import wait as wait_any
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .core.config import load_yaml, validate_params
from .detection_worker import DetectorProcess, WorkerDied
from .errors import BagError, ConfigError, InputRejected
from .io.bag import BagReader, BagWriter, check_output
from .pipeline import PipelineConfig, marker_map_from_params, pipeline_from_params
from .vision.tracking import TrackScheduler

__all__ = ["load_params_file", "simulate_bag", "run_bag", "RunSummary", "INPUT_TOPICS",
           "RUN_OUTPUT_TOPICS", "parse_remaps"]

#: The topics ``run`` reads, by role, under their default names (``remap`` renames them).
INPUT_TOPICS = {"imu": "/imu/data", "image": "/camera/image_raw",
                "compressed": "/camera/image_raw/compressed", "camera_info": "/camera/camera_info",
                "truth": "/ground_truth/odom", "bias_truth": "/ground_truth/imu_bias"}
#: The topics ``run`` writes (besides the ground truth, copied under its input name).
RUN_OUTPUT_TOPICS = {"/fiducial_ins/odom": "nav_msgs/msg/Odometry",
                     "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
                     "/fiducial_ins/imu_bias": "sensor_msgs/msg/Imu",
                     "/fiducial_ins/frame_updates": "std_msgs/msg/Float64MultiArray"}
_DIAG_PERIOD_NS = 1_000_000_000                   # /diagnostics once per second of bag time

# images sent to a detection worker at a time (each worker holds two such batches: one being
# measured, one filling)
_BATCH = 6
_SLOTS = 2 * _BATCH
# the detection workers run at nice 10: the main process (bag, filter, output) is the run's one
# serial path, and with three busy processes on two cores it otherwise got two thirds of a
# core; 11 % faster on the default bag (median of 8 alternating pairs, 30.2x -> 33.0x). On a
# machine busy with other work the workers yield to it
_WORKER_NICE = 10


def load_params_file(path: str | Path | None) -> dict[str, Any]:
    """Validated dotted estimator-node parameters from a ROS params file (or the defaults)."""
    from .ros.node_params import ALL_ESTIMATOR_NODE_PARAMS, check_policy

    raw = {} if path is None else load_yaml(path)
    raw.pop("use_sim_time", None)
    values = validate_params(raw, ALL_ESTIMATOR_NODE_PARAMS)
    check_policy(values)
    return values


def simulate_bag(out: str | Path, settings: Any, progress: bool = True) -> int:
    """Write :func:`~fiducial_ins_ros.ros.sim_source.sim_messages` to a bag; returns the count."""
    from .ros.sim_source import SIM_TOPICS, sim_messages

    bar = _Progress(settings.duration_s, "simulate") if progress else None
    t_start = None
    with BagWriter(out) as w:
        for ns, topic, msg in sim_messages(settings):
            if isinstance(msg, bytes):
                w.write_raw(topic, SIM_TOPICS[topic], msg, ns)
            else:
                w.write(topic, msg, ns)
            if bar is not None:
                t_start = ns if t_start is None else t_start
                bar.update((ns - t_start) * 1e-9)
    if bar is not None:
        bar.done()
    return w.count


def parse_remaps(items: list[str] | None) -> dict[str, str]:
    """``["/imu/data:=/mavros/imu/data", ...]`` (ROS's ``-r FROM:=TO``) -> {default: bag topic}.
    ConfigError for a malformed item or a FROM that is not one of :data:`INPUT_TOPICS`."""
    out: dict[str, str] = {}
    for item in items or ():
        src, sep, dst = item.partition(":=")
        src, dst = src.strip(), dst.strip()
        if not sep or not src or not dst:
            raise ConfigError(f"remapping {item!r} must be FROM:=TO, e.g. "
                              "/imu/data:=/mavros/imu/data")
        if src not in INPUT_TOPICS.values():
            raise ConfigError(f"remapping {item!r}: {src} is not a topic run reads; remap one of "
                              f"{sorted(INPUT_TOPICS.values())}")
        out[src] = dst
    return out


@dataclass
class RunSummary:
    """What ``run_bag`` did: counts, the bag's duration [s], wall time [s], speed (x real time),
    and what happened to the inputs (:meth:`text` prints it):

    ``rejections``: every input rejected, by reason (pipeline keys: ``image_*``, ``imu_*``,
    ``filter.*``, ``markers_rejected.*``, ...); ``filter_counters``: the fusion's counters
    (``resets``, ``recoveries`` when the filter has them, ...); ``first_odom_ns`` and
    ``first_marker_image_ns``: stamps of the first odometry and of the first image that showed a
    mapped marker (None: none); ``tracking``: with ``vision.tracking``, the images detected as
    keyframes, tracked, and tracked with a fall-back to a full-frame detection."""

    imu: int = 0
    images: int = 0
    odom: int = 0
    truth: int = 0
    rejected_images: int = 0
    bag_duration_s: float = 0.0
    wall_s: float = 0.0
    error: str = ""
    detector_errors: list = field(default_factory=list)
    detector_restarts: int = 0
    frame_updates: int = 0
    bias_messages: int = 0
    diagnostics: int = 0
    markers_measured: int = 0
    markers_accepted: int = 0
    rejections: dict = field(default_factory=dict)
    filter_counters: dict = field(default_factory=dict)
    first_odom_ns: int | None = None
    first_marker_image_ns: int | None = None
    tracking: dict = field(default_factory=dict)
    #: adapt.process_noise: the final factor on the configured noise densities (None: off)
    noise_density_scale: float | None = None
    #: camera.estimate_time_offset: the final estimate of t_d and its sigma [s] (None: off)
    time_offset: tuple[float, float] | None = None

    @property
    def speed(self) -> float:
        return self.bag_duration_s / self.wall_s if self.wall_s > 0 else 0.0

    def text(self) -> str:
        """The summary ``fiducial_ins run`` prints."""
        def stamp(ns: int | None) -> str:
            return "never" if ns is None else f"{ns * 1e-9:.3f} s"

        gated = self.rejections.get("markers_rejected.marker_gated", 0)
        lines = [f"{self.imu} IMU samples, {self.images} images ({self.rejected_images} "
                 f"rejected) -> {self.odom} odometry messages in {self.wall_s:.1f} s "
                 f"({self.speed:.1f}x real time)",
                 f"markers: {self.markers_measured} measured, {self.markers_accepted} accepted, "
                 f"{gated} gated; {self.frame_updates} image updates, {self.bias_messages} bias "
                 f"estimates, {self.diagnostics} diagnostics written",
                 f"start: first image with a mapped marker {stamp(self.first_marker_image_ns)}, "
                 f"first odometry {stamp(self.first_odom_ns)}",
                 f"resets {self.filter_counters.get('resets', 0)}, recoveries from divergence "
                 f"{self.filter_counters.get('recoveries', 0)}, bias covariance inflations "
                 f"{self.filter_counters.get('bias_inflations', 0)}"]
        if self.tracking:
            lines.append("detection: {keyframe} keyframes, {tracked} tracked, {fallback} "
                         "fell back to a full frame".format(**self.tracking))
        if self.noise_density_scale is not None:
            lines.append(f"process-noise adaptation: noise densities x "
                         f"{self.noise_density_scale:.3g} of the configured ones")
        if self.time_offset is not None:
            lines.append(f"camera time offset estimated: {1e3 * self.time_offset[0]:.2f} ms "
                         f"+- {1e3 * self.time_offset[1]:.2f} ms")
        shown = {k: n for k, n in sorted(self.rejections.items()) if n}
        lines.append("rejected by reason: " + (", ".join(f"{k} {n}" for k, n in shown.items())
                                               or "none"))
        other = {k: n for k, n in sorted(self.filter_counters.items())
                 if n and f"filter.{k}" not in self.rejections
                 and f"markers_rejected.{k}" not in self.rejections
                 and k not in ("resets", "recoveries")}
        if other:
            lines.append("filter counters: " + ", ".join(f"{k} {n}" for k, n in other.items()))
        return "\n".join(lines)


class _Progress:
    """A one-line progress bar on stderr, redrawn at most 4 times a second."""

    def __init__(self, total_s: float, label: str) -> None:
        self.total = max(total_s, 1e-9)
        self.label = label
        self.t0 = time.perf_counter()
        self.last = 0.0

    def update(self, done_s: float) -> None:
        now = time.perf_counter()
        if now - self.last < 0.25:
            return
        self.last = now
        frac = min(1.0, max(0.0, done_s / self.total))
        wall = now - self.t0
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        sys.stderr.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%  {done_s:7.1f} s of "
                         f"{self.total:.1f} s  {done_s / wall if wall > 0 else 0:5.1f}x real time")
        sys.stderr.flush()

    def done(self, complete: bool = True) -> None:
        """End the line: at 100 % when ``complete`` (a run that stopped early stays where it
        stopped)."""
        if complete:
            self.last = 0.0
            self.update(self.total)
        sys.stderr.write("\n")


def run_bag(bag_in: str | Path, bag_out: str | Path, params: Mapping[str, Any] | None = None,
            progress: bool = True, workers: int = 2,
            on_output: Callable[[Any], None] | None = None,
            remap: Mapping[str, str] | None = None, force: bool = False) -> RunSummary:
    """The estimator over ``bag_in``; writes :data:`RUN_OUTPUT_TOPICS` (and the ground truth
    when the input has it) to ``bag_out``. A damaged input stops the run with ``summary.error``
    set after the output (everything up to the damage) was closed as a valid bag. ``workers``:
    detection processes (0: detect in this process). ``on_output`` gets each odometry message
    written; the message object is reused for the next one, so copy what you keep. ``remap``:
    {default input topic: the bag's topic} (:func:`parse_remaps`). The input and the output
    (its folder exists and is writable; it does not exist, or ``force`` removes it) are checked
    before any work: BagError.

    The hot messages are handled as CDR bytes (:mod:`.io.cdr`): IMU and raw images are read from
    the bag's bytes and odometry is written as bytes, the same numbers the node publishes."""
    t_wall = time.perf_counter()
    values = dict(params) if params is not None else load_params_file(None)
    remap = dict(remap or {})
    unknown = sorted(set(remap) - set(INPUT_TOPICS.values()))
    if unknown:
        raise ConfigError(f"cannot remap {unknown}: run reads {sorted(INPUT_TOPICS.values())}")
    topics = {role: remap.get(name, name) for role, name in INPUT_TOPICS.items()}
    image_role = "compressed" if values.get("image.compressed") else "image"
    used = [topics[r] for r in ("imu", image_role, "camera_info", "truth", "bias_truth")]
    if len(set(used)) < len(used):
        raise ConfigError(f"two inputs would read the same topic: {sorted(used)}; check -r")
    if not Path(bag_in).exists():
        raise BagError(f"bag {bag_in} does not exist")
    check_output(bag_out, force, bag_in)
    marker_map = marker_map_from_params(values)
    measurement = PipelineConfig.from_params(values).measurement
    dets: list[DetectorProcess] = []
    reader = None
    try:
        # the workers start first: their interpreters start while this process opens the bags
        # and builds the filter
        for _ in range(max(0, workers)):
            dets.append(DetectorProcess(marker_map, measurement, slots=_SLOTS,
                                        batch=_BATCH, nice=_WORKER_NICE))
        reader = BagReader(bag_in)
        return _run(reader, bag_out, values, marker_map, dets, progress, on_output, t_wall,
                    topics)
    finally:
        if reader is not None:
            reader.close()
        for d in dets:
            d.close()


def _run(reader: BagReader, bag_out: str | Path, values: dict[str, Any], marker_map: Any,
         dets: list[DetectorProcess], progress: bool, on_output: Callable[[Any], None] | None,
         t_wall: float, names: dict[str, str]) -> RunSummary:
    """:func:`run_bag` once its detection workers ``dets`` were started; ``names``: role ->
    the bag's topic (:data:`INPUT_TOPICS`)."""
    run = _BagRun(reader, values, marker_map, dets, names, on_output)
    bar = run.progress_bar() if progress else None
    try:
        with BagWriter(bag_out) as w:
            run.out = _RunWriter(w, run.pipe, run.summary, values["frames.body"])
            run.read(bar)
            run.finish_stream()
    finally:
        if bar is not None:
            bar.done(complete=not run.summary.error)
    return run.summarize(t_wall)


class _Detection:
    """The images' detection, ahead of the filter: jobs sent to the workers ``dets`` in
    batches (or measured here without workers), with tracking's serial chains
    (:class:`~.vision.tracking.TrackScheduler`: a frame between keyframes waits for the result
    of the frame before it); answers kept in :attr:`results` by job until applied."""

    def __init__(self, pipe: Any, dets: list[DetectorProcess], summary: RunSummary):
        self.pipe = pipe
        self.dets = dets
        self.summary = summary
        self.results: dict[int, tuple] = {}        # job -> the worker's answer
        self.owner: dict[int, DetectorProcess] = {}
        self.sched = TrackScheduler(pipe.settings.measurement.tracking)
        self.frame_of: dict[int, int] = {}         # job -> tracking frame index
        self.held: dict[int, tuple] = {}           # frame -> (job, t, image, camera)
        self._unblocked: deque[int] = deque()      # held frames whose previous result came
        self._releasing = False
        self._poller: Any = None                   # a select.poll over the workers' pipes
        self._poll_fds: tuple = ()

    def ahead(self) -> int:
        """How many jobs may be in flight before the oldest is waited for."""
        n = 2 * _BATCH * max(1, len(self.dets))
        if self.sched.enabled:
            # chains are serial, one job of each at a worker at a time: as many chains in
            # flight as the workers have slots (two batches each), so that a worker's next
            # batch is waiting while it measures one and this process answers the other. With
            # three intervals per worker (6 chains in all, each worker's one batch) a worker
            # idled while its answers came back and the next frames went out: on the default
            # bag one of the two workers did all the work, at half a core (issue 13)
            n = max(n, _SLOTS * int(self.sched.config.keyframe_interval) * max(1, len(self.dets)))
        return n

    def in_flight(self) -> int:
        return len(self.owner) + len(self.held)

    def _ready_now(self, busy: list[DetectorProcess]) -> list[DetectorProcess]:
        """The busy workers with an answer waiting, without blocking: one poll(0) on a poller
        kept across calls (multiprocessing's wait builds a selector per call, which cost more
        than the rest of this loop)."""
        fds = tuple(d.conn.fileno() for d in self.dets if d.conn is not None)
        if self._poll_fds != fds:
            self._poller, self._poll_fds = select.poll(), fds
            for fd in fds:
                self._poller.register(fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        hot = {fd for fd, _ in self._poller.poll(0)}
        # a readable socket may hold only the worker's ``ready``: poll(0) reads it and says
        # whether a result is left (recv would otherwise block on jobs still kept for a batch)
        return [d for d in busy if d.conn is None or d.has_result
                or (d.conn.fileno() in hot and (d.ready or d.poll(0)))]

    def _take_result(self, res: tuple) -> None:
        """One answer: kept for apply; its tracking result recorded and the frame that waited
        for it (if any) sent."""
        self.results[res[1]] = res
        i = self.frame_of.pop(res[1], None)
        if i is not None:
            self.sched.record(i, res[3].track if res[0] == "ok" else None)
            if i + 1 in self.held:                  # the only frame this result can unblock
                self._unblocked.append(i + 1)

    def _release(self) -> None:
        """Send the held frames whose prior can now be built (in the order their previous
        results came; with hundreds of frames held, scanning them all per call cost more than
        the sends)."""
        if self._releasing:
            return
        self._releasing = True
        try:
            while self._unblocked:
                i = self._unblocked.popleft()
                if i in self.held and self.sched.ready(i):
                    self._send(i, *self.held.pop(i))
        finally:
            self._releasing = False

    def collect(self, block: bool) -> None:
        """Move the workers' answers into ``results`` (wait for one when ``block``; the jobs
        still kept for a batch are sent first, or the wait could be for ever); then send the
        tracked frames that waited for them."""
        self._collect(block)
        self._release()

    def _collect(self, block: bool) -> None:
        busy = [d for d in self.dets if d.busy]
        if not busy:
            return
        if block:
            for d in busy:
                try:
                    d.flush()
                except WorkerDied:
                    pass                            # its socket reads EOF: handled below
            ready = [d for d in busy if d.has_result]
            if not ready:
                ready = wait_any([d.conn for d in busy], None)
                ready = [d for d in busy if d.conn in ready]
            busy = ready
        else:
            busy = self._ready_now(busy)
        for d in busy:
            try:
                while True:                         # the answers of one batch come together
                    self._take_result(d.recv())
                    if not d.has_result:
                        break
            except WorkerDied as e:
                self._restarted(d, str(e))

    def _restarted(self, d: DetectorProcess, why: str) -> None:
        for job in d.restart():
            self._take_result(("error", job, why))
        self.summary.detector_restarts += 1

    def submit(self, job: int, image: tuple) -> None:
        t, img, camera = image
        try:
            camera = self.pipe.check_image(img, camera)
        except InputRejected:
            self.results[job] = ("rejected", job)
            return
        i = self.sched.next_frame()
        self.frame_of[job] = i
        if self.sched.ready(i):
            self._send(i, job, t, img, camera)
        else:
            self.held[i] = (job, t, img, camera)

    def _send(self, i: int, job: int, t: float, img: Any, camera: Any) -> None:
        """Frame i (job ``job``) to a worker, with its tracking prior."""
        track = self.sched.prior(i)
        if not self.dets:                           # workers=0: detect here
            self.sched.sent(i)
            self._take_result(("ok", job, *self.pipe.measure(t, img, camera, track)))
            return
        # a tracked frame waited for the one before it: sent at once (the chain is serial)
        chained = self.sched.depends_on(i) is not None
        while True:
            free = [d for d in self.dets if d.has_free_slot()]
            if free:
                # the least busy worker with a free slot (the busiest, as before, kept every
                # tracked frame on one worker: its chains never filled its slots), and the jobs
                # are sent ``_BATCH`` at a time (a tracked frame at once): the worker measures
                # what waits as one batch, cheaper per image than alone (detection_worker; 1.1
                # ms per image in sixes, 2.0 ms alone, on the default bag's frames)
                d = min(free, key=lambda x: x.busy)
                try:
                    d.submit(job, t, img, camera, send=False, track=track)
                    self.sched.sent(i)
                    self.owner[job] = d
                    if d.unsent >= _BATCH or chained:
                        d.flush()
                    return
                except WorkerDied:
                    self._restarted(d, "detection worker died")
                    if job in self.owner:
                        return
                    continue
            self._collect(block=True)

    def take(self, job: int) -> tuple:
        """The answer for ``job``, waited for."""
        while job not in self.results:
            self.collect(block=True)
        self.owner.pop(job, None)
        return self.results.pop(job)


class _RunWriter:
    """The run's outputs into the bag ``w``: odometry, per-image records, bias estimates and
    /diagnostics as the node publishes them."""

    def __init__(self, w: BagWriter, pipe: Any, summary: RunSummary, body: str):
        from .io.cdr import FrameUpdateEncoder, ImuBiasEncoder
        from .ros import conversions as cv     # here, not per call: they run per frame
        from .ros import feed

        self._cv, self._feed = cv, feed
        self.w = w
        self.pipe = pipe
        self.summary = summary
        self.updates: list = []                     # FrameUpdates applied, not yet written
        pipe.frame_listeners.append(self.updates.append)
        self.frame_enc, self.bias_enc = FrameUpdateEncoder(), ImuBiasEncoder(body)
        self.diag_next_ns: int | None = None
        self.diag_ref: tuple[int, dict] | None = None
        self.diag_last_ns: int | None = None

    def records(self) -> None:
        """The FrameUpdates applied since the last call, then the bias estimate after them."""
        for fu in self.updates:
            ns = self.pipe.time.ns(fu.t)
            self.w.write_raw("/fiducial_ins/frame_updates", RUN_OUTPUT_TOPICS[
                "/fiducial_ins/frame_updates"],
                self.frame_enc.encode(_frame_update_values(ns, fu)), ns)
            self.summary.frame_updates += 1
        self.updates.clear()
        out = self._feed.imu_bias(self.pipe, self.bias_enc)
        if out is not None:
            self.w.write_raw("/fiducial_ins/imu_bias", "sensor_msgs/msg/Imu", out[1], out[0])
            self.summary.bias_messages += 1

    def diagnostics_at(self, ns: int) -> None:
        """/diagnostics once per second of bag time."""
        self.diag_last_ns = ns
        if self.diag_next_ns is None or ns >= self.diag_next_ns:
            self.diagnostics(ns)
            self.diag_next_ns = ns + _DIAG_PERIOD_NS

    def diagnostics(self, ns: int) -> None:
        """/diagnostics as the node publishes them (its rates per second of bag time)."""
        from .pipeline import LEVEL_NAMES

        level, message, values = self.pipe.status()
        counts = {k: int(values.get(k, 0)) for k in _RATE_KEYS}
        if self.diag_ref is not None and ns > self.diag_ref[0]:
            dt = (ns - self.diag_ref[0]) * 1e-9
            for k, n in counts.items():
                values[f"rate.{k}_hz"] = (n - self.diag_ref[1][k]) / dt
        self.diag_ref = (ns, counts)
        values["level"] = LEVEL_NAMES[level]
        self.w.write("/diagnostics", self._cv.diagnostic_array(
            ns, "fiducial_ins: estimator", "fiducial_ins", level, message, values), ns)
        self.summary.diagnostics += 1

    def final_diagnostics(self) -> None:
        """The state at the end, unless the last /diagnostics was written at it."""
        if self.diag_ref is not None and self.diag_ref[0] < self.diag_last_ns:
            self.diagnostics(self.diag_last_ns)


class _BagRun:
    """One ``fiducial_ins run``: :meth:`read` the bag's messages in order, hand images to
    :class:`_Detection`, :meth:`fuse` IMU samples and detections in bag order, write through
    :class:`_RunWriter` (:attr:`out`, set by the caller once the bag is open), then
    :meth:`summarize`."""

    def __init__(self, reader: BagReader, values: dict[str, Any], marker_map: Any,
                 dets: list[DetectorProcess], names: dict[str, str],
                 on_output: Callable[[Any], None] | None):
        from nav_msgs.msg import Odometry

        from .io.cdr import OdometryEncoder, without_stamp
        from .ros import conversions as cv     # here, not per message (about 1 us per import)
        from .ros import feed

        self._cv, self._feed, self._without_stamp = cv, feed, without_stamp
        self.reader = reader
        self.pipe = pipeline_from_params(values, marker_map)
        self.world, self.body = values["frames.world"], values["frames.body"]
        self.compressed = bool(values["image.compressed"])
        self.imu_topic, self.info_topic = names["imu"], names["camera_info"]
        self.truth_topic = names["truth"]
        self.image_topic = names["compressed" if self.compressed else "image"]
        self.summary = RunSummary()
        topics = reader.topics()
        if self.imu_topic not in topics:
            raise BagError(f"bag {reader.path} has no {self.imu_topic} topic (topics: "
                           f"{sorted(topics)}); remap it with -r /imu/data:=TOPIC")
        self.copied = {self.truth_topic, names["bias_truth"]}          # written as they are
        self.wanted = [t for t in (self.imu_topic, self.image_topic, self.info_topic,
                                   *self.copied) if t in topics] if not reader.truncated else None
        self.detection = _Detection(self.pipe, dets, self.summary)
        self.pending: deque[tuple[str, Any]] = deque()   # ("imu", sample) / ("image", job)
        self.on_output = on_output
        self.odom_msg = Odometry()        # for on_output: one message reused
        self.odom_enc = OdometryEncoder(self.world, self.body)
        self.out: _RunWriter | None = None
        self._last_info = None
        self._n_jobs = 0

    def progress_bar(self) -> _Progress:
        start, end = self.reader.start_ns, self.reader.end_ns
        return _Progress((end - start) * 1e-9 if start is not None and end else 0.0, "run")

    # ---- read ------------------------------------------------------------------------------
    def read(self, bar: _Progress | None) -> None:
        """Every wanted message in bag order; a damaged bag ends the reading (summary.error)."""
        first_ns = None
        det, pending = self.detection, self.pending
        ahead = det.ahead()
        try:
            # views of the memory-mapped bag: the images read ahead are not copied until they
            # go to a worker's shared memory
            for m in self.reader.messages(self.wanted, views=True):
                first_ns = m.log_time_ns if first_ns is None else first_ns
                if bar is not None:
                    bar.update((m.log_time_ns - first_ns) * 1e-9)
                self._dispatch(m)
                # detection runs ahead by up to two batches per worker; all is applied in bag
                # order. While an image waits for its result, the workers are polled at each
                # image read (answers come a batch at a time; polling at every message was 7 %
                # of this process's profile samples, and polling per image saved 3 % of its
                # CPU), and waited for, a batch still filling sent first, once the workers hold
                # all they can. Tracked images held for their chain's previous result are a
                # reason to poll too: each answer lets the next image of that chain go
                if m.topic == self.image_topic and (
                        det.held or pending and pending[0][0] == "image"
                        and pending[0][1] not in det.results):
                    det.collect(block=False)
                while pending and (pending[0][0] == "imu" or pending[0][1] in det.results
                                   or det.in_flight() >= ahead):
                    self.fuse(*pending.popleft())
        except BagError as e:
            self.summary.error = str(e)

    def _dispatch(self, m: Any) -> None:
        """One message: copied, or converted and queued (images sent to detection)."""
        feed = self._feed
        pipe, summary = self.pipe, self.summary
        if m.topic in self.copied:
            self.out.w.write_raw(m.topic, m.msgtype, m.data, m.log_time_ns)
            summary.truth += m.topic == self.truth_topic
        elif m.topic == self.imu_topic:
            summary.imu += 1
            sample = _raw_or_decoded(feed.imu_sample, pipe, m, "imu_malformed")
            if sample is not None:
                self.pending.append(("imu", sample))
        elif m.topic == self.info_topic:
            # the same calibration again changes nothing (set_camera would say so): skip
            # decoding it. The bytes after the stamp are compared, and only once they were
            # accepted, so rejections still count (a writer that leaves CDR padding
            # uninitialised can defeat this: it then decodes)
            info = self._without_stamp(m.data)
            if info != self._last_info:
                msg = _decoded(pipe, m, "camera_info_malformed")
                ok = None if msg is None else feed.camera_info(pipe, msg)
                self._last_info = info if ok is not None else None
        elif m.topic == self.image_topic:
            summary.images += 1
            if self.compressed:
                msg = _decoded(pipe, m, "image_malformed")
                got = None if msg is None else feed.image_mono(pipe, msg, True)
            else:
                got = _raw_or_decoded(lambda p, d: feed.image_mono(p, d, False), pipe, m,
                                      "image_malformed")
            if got is None:
                summary.rejected_images += 1
            else:
                self._n_jobs += 1
                self.detection.submit(self._n_jobs, got)
                self.pending.append(("image", self._n_jobs))

    # ---- fuse ------------------------------------------------------------------------------
    def fuse(self, kind: str, item: Any) -> None:
        """An IMU sample, or a detection job's answer, into the pipeline; its outputs written."""
        if kind == "imu":
            self._fuse_imu(item)
            return
        res = self.detection.take(item)
        pipe, summary = self.pipe, self.summary
        if res[0] == "ok":
            if summary.first_marker_image_ns is None and res[3] is not None and res[3].results:
                summary.first_marker_image_ns = pipe.time.ns(res[2].t)
            pipe.add_frame(res[2], res[3])
            if self.out.updates:
                self.out.records()
        elif res[0] == "error":                     # a detector fault must not end the run
            pipe.count_rejection("image_detector_error")
            summary.detector_errors.append(res[2])

    def _fuse_imu(self, sample: Any) -> None:
        pipe, out, summary = self.pipe, self.out, self.summary
        odom = pipe.add_imu(sample)
        if out.updates:                             # a frame that waited for this sample
            out.records()
        out.diagnostics_at(odom.stamp_ns if odom is not None else pipe.time.ns(sample.t))
        if odom is None:
            return
        v = self._feed.odometry_values(pipe, odom)
        if v is not None:
            out.w.write_raw("/fiducial_ins/odom", "nav_msgs/msg/Odometry",
                            self.odom_enc.encode(odom.stamp_ns, v), odom.stamp_ns)
            summary.odom += 1
            if summary.first_odom_ns is None:
                summary.first_odom_ns = odom.stamp_ns
            if self.on_output is not None:
                self.on_output(self._cv.values_to_odometry(odom.stamp_ns, v, self.world, self.body,
                                                     self.odom_msg))

    # ---- write -----------------------------------------------------------------------------
    def finish_stream(self) -> None:
        """What is still queued, then the final /diagnostics."""
        while self.pending:
            self.fuse(*self.pending.popleft())
        self.out.final_diagnostics()

    def summarize(self, t_wall: float) -> RunSummary:
        """The summary, counted since ``t_wall`` (perf_counter at the call of run_bag)."""
        s, pipe = self.summary, self.pipe
        s.wall_s = time.perf_counter() - t_wall
        start, end = self.reader.start_ns, self.reader.end_ns
        if start is not None and end:
            s.bag_duration_s = (end - start) * 1e-9
        s.rejections = pipe.rejection_counts()
        s.filter_counters = dict(pipe.fusion.all_counters())
        s.markers_measured = pipe.counters["markers_measured"]
        s.markers_accepted = pipe.counters["markers_accepted"]
        if self.detection.sched.enabled:
            s.tracking = dict(self.detection.sched.counts)
        if pipe.fusion.adapter is not None:
            s.noise_density_scale = pipe.fusion.adapter.density_scale
        td = pipe.fusion.ekf.time_offset
        if td is not None:
            s.time_offset = (td.mean, math.sqrt(td.var))
        return s


_RATE_KEYS = ("imu_received", "images_received", "states_out", "images_processed")


def _frame_update_values(stamp_ns: int, fu: Any) -> np.ndarray:
    """The :data:`.io.cdr.FRAME_UPDATE_FIELDS` of one applied image's update."""
    nis = [r.nis for r in fu.results if math.isfinite(r.nis)]
    gated = sum(r.reason == "marker_gated" for r in fu.results)
    n_ok = fu.n_accepted
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return np.array((sec, nsec, len(fu.results), n_ok, gated, fu.nis_accepted, fu.dof_accepted,
                     max(nis) if nis else math.nan))


def _decoded(pipe: Any, m: Any, reason: str) -> Any:
    """The rclpy message of ``m``, or None (counted as ``reason``) when its bytes do not
    decode."""
    try:
        return m.decode()
    except BagError:
        pipe.count_rejection(reason)
        return None


def _raw_or_decoded(convert: Callable[[Any, Any], Any], pipe: Any, m: Any, reason: str) -> Any:
    """``convert(pipe, bytes)``, or None (counted as ``reason``) when the bytes do not
    deserialise as the message's type; a failure of bytes that do deserialise is raised."""
    try:
        return convert(pipe, m.data)
    except BagError:
        raise
    except Exception:
        if _decoded(pipe, m, reason) is None:
            return None
        raise
