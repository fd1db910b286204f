"""Offline, no DDS: write a simulated bag, and run the estimator over a bag as fast as it goes.

``run_bag`` feeds the :class:`~fiducial_ins_ros.pipeline.Pipeline` exactly as the node does (same
conversions, same calls, in the bag's order), so that its /fiducial_ins/odom equals what the node
publishes for the same bag (test/test_pipeline.py and the end-to-end test check this). Detection
of the next images runs ahead in ``workers`` detection processes
(:class:`~fiducial_ins_ros.detect_worker.DetectorProcess`, one core each; 0: in this process);
results are applied in bag order, so the output does not depend on how many there are.
"""
from __future__ import annotations

import select
import sys
import time
from collections import deque
from multiprocessing.connection import wait as wait_any
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from .core.config import load_yaml, validate_params
from .detect_worker import DetectorProcess, WorkerDied
from .errors import BagError, InputRejected
from .io.bag import BagReader, BagWriter
from .pipeline import PipelineOptions, marker_map_from_params, pipeline_from_params

__all__ = ["load_params_file", "simulate_bag", "run_bag", "RunSummary"]

# images sent to a detection worker at a time (each worker holds two such batches: one being
# measured, one filling)
_BATCH = 6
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
    from .ros.sim_source import sim_messages

    bar = _Progress(settings.duration_s, "simulate") if progress else None
    t_start = None
    with BagWriter(out) as w:
        for ns, topic, msg in sim_messages(settings):
            w.write(topic, msg, ns)
            if bar is not None:
                t_start = ns if t_start is None else t_start
                bar.update((ns - t_start) * 1e-9)
    if bar is not None:
        bar.done()
    return w.count


@dataclass
class RunSummary:
    """What ``run_bag`` did: counts, the bag's duration [s], wall time [s], speed (x real time)."""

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

    @property
    def speed(self) -> float:
        return self.bag_duration_s / self.wall_s if self.wall_s > 0 else 0.0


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

    def done(self) -> None:
        self.last = 0.0
        self.update(self.total)
        sys.stderr.write("\n")


def run_bag(bag_in: str | Path, bag_out: str | Path, params: Mapping[str, Any] | None = None,
            progress: bool = True, workers: int = 2,
            on_output: Callable[[Any], None] | None = None) -> RunSummary:
    """The estimator over ``bag_in``; writes /fiducial_ins/odom (and /ground_truth/odom when the
    input has it) to ``bag_out``. A damaged input stops the run with ``summary.error`` set after
    the output (everything up to the damage) was closed as a valid bag. ``workers``: detection
    processes (0: detect in this process). ``on_output`` gets each odometry message written; the
    message object is reused for the next one, so copy what you keep.

    The hot messages are handled as CDR bytes (:mod:`.io.cdr`): IMU and raw images are read from
    the bag's bytes and odometry is written as bytes, the same numbers the node publishes."""
    t_wall = time.perf_counter()
    values = dict(params) if params is not None else load_params_file(None)
    marker_map = marker_map_from_params(values)
    measurement = PipelineOptions.from_params(values).measurement
    dets: list[DetectorProcess] = []
    try:
        # the workers start first: their interpreters start while this process builds the
        # filter and opens the bags
        for _ in range(max(0, workers)):
            dets.append(DetectorProcess(marker_map, measurement, slots=2 * _BATCH,
                                        batch=_BATCH, nice=_WORKER_NICE))
        return _run(bag_in, bag_out, values, marker_map, dets, progress, on_output, t_wall)
    finally:
        for d in dets:
            d.close()


def _run(bag_in: str | Path, bag_out: str | Path, values: dict[str, Any], marker_map: Any,
         dets: list[DetectorProcess], progress: bool, on_output: Callable[[Any], None] | None,
         t_wall: float) -> RunSummary:
    """:func:`run_bag` once its detection workers ``dets`` were started."""
    from .io.cdr import OdometryEncoder, without_stamp
    from .ros import conversions as cv
    from .ros import feed

    pipe = pipeline_from_params(values, marker_map)
    world, body = values["frames.world"], values["frames.body"]
    compressed = bool(values["image.compressed"])
    image_topic = "/camera/image_raw/compressed" if compressed else "/camera/image_raw"
    summary = RunSummary()
    reader = BagReader(bag_in)
    topics = reader.topics()
    if "/imu/data" not in topics:
        reader.close()
        raise BagError(f"bag {bag_in} has no /imu/data topic (topics: {sorted(topics)})")
    wanted = [t for t in ("/imu/data", image_topic, "/camera/camera_info", "/ground_truth/odom")
              if t in topics] if not reader.truncated else None
    start, end = reader.start_ns, reader.end_ns
    bar = _Progress((end - start) * 1e-9 if start is not None and end else 0.0, "run") \
        if progress else None
    pending: deque[tuple[str, Any]] = deque()     # ("imu", sample) / ("image", job), bag order
    results: dict[int, tuple] = {}                  # job -> the worker's answer
    owner: dict[int, DetectorProcess] = {}

    poller: list = [None, ()]                     # a select.poll over the workers' pipes, their fds

    def ready_now(busy: list[DetectorProcess]) -> list[DetectorProcess]:
        """The busy workers with an answer waiting, without blocking: one poll(0) on a poller
        kept across calls (multiprocessing's wait builds a selector per call, which cost more
        than the rest of this loop)."""
        fds = tuple(d.conn.fileno() for d in dets if d.conn is not None)
        if poller[1] != fds:
            poller[0], poller[1] = select.poll(), fds
            for fd in fds:
                poller[0].register(fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        hot = {fd for fd, _ in poller[0].poll(0)}
        return [d for d in busy if d.conn is None or d.has_result or d.conn.fileno() in hot]

    def collect(block: bool) -> None:
        """Move the workers' answers into ``results`` (wait for one when ``block``; the jobs
        still kept for a batch are sent first, or the wait could be for ever)."""
        busy = [d for d in dets if d.busy]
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
            busy = ready_now(busy)
        for d in busy:
            try:
                while True:                         # the answers of one batch come together
                    res = d.recv()
                    results[res[1]] = res
                    if not d.has_result:
                        break
            except WorkerDied as e:
                for job in d.restart():
                    results[job] = ("error", job, str(e))
                summary.detector_restarts += 1

    def submit(job: int, got: tuple) -> None:
        t, img, camera = got
        try:
            camera = pipe.check_image(img, camera)
        except InputRejected:
            results[job] = ("rejected", job)
            return
        if not dets:                                # workers=0: detect here
            results[job] = ("ok", job, *pipe.measure(t, img, camera))
            return
        while True:
            free = [d for d in dets if d.has_free_slot()]
            if free:
                # the busiest worker with a free slot, and the jobs are sent ``_BATCH`` at a
                # time: the worker measures them as one batch, cheaper per image than alone
                # (detect_worker; 1.1 ms per image in sixes, 2.0 ms alone, on the default
                # bag's frames)
                d = max(free, key=lambda x: x.busy)
                try:
                    d.submit(job, t, img, camera, send=False)
                    owner[job] = d
                    if d.unsent >= _BATCH:
                        d.flush()
                    return
                except WorkerDied:
                    for lost in d.restart():
                        results[lost] = ("error", lost, "detection worker died")
                    summary.detector_restarts += 1
                    if job in owner:
                        return
                    continue
            collect(block=True)

    def apply(kind: str, item: Any) -> None:
        if kind == "imu":
            out = pipe.add_imu(item)
            if out is None:
                return
            v = feed.odometry_values(pipe, out)
            if v is not None:
                w.write_raw("/fiducial_ins/odom", "nav_msgs/msg/Odometry",
                            odom_enc.encode(out.stamp_ns, v), out.stamp_ns)
                summary.odom += 1
                if on_output is not None:
                    on_output(cv.values_to_odometry(out.stamp_ns, v, world, body, odom_msg))
            return
        while item not in results:
            collect(block=True)
        res = results.pop(item)
        owner.pop(item, None)
        if res[0] == "ok":
            pipe.add_frame(res[2], res[3])
        elif res[0] == "error":                     # a detector fault must not end the run
            pipe.count_rejection("image_detector_error")
            summary.detector_errors.append(res[2])

    from nav_msgs.msg import Odometry

    odom_msg = Odometry()        # for on_output: one message reused
    odom_enc = OdometryEncoder(world, body)
    first_ns = None
    last_info = None
    n_jobs = 0
    try:
        with BagWriter(bag_out) as w:
            ahead = 2 * _BATCH * max(1, len(dets))
            try:
                for m in reader.messages(wanted):
                    first_ns = m.log_time_ns if first_ns is None else first_ns
                    if bar is not None:
                        bar.update((m.log_time_ns - first_ns) * 1e-9)
                    if m.topic == "/ground_truth/odom":
                        w.write_raw(m.topic, m.msgtype, m.data, m.log_time_ns)
                        summary.truth += 1
                    elif m.topic == "/imu/data":
                        summary.imu += 1
                        pending.append(("imu", _raw_or_decoded(feed.imu_sample, pipe, m)))
                    elif m.topic == "/camera/camera_info":
                        # the same calibration again changes nothing (set_camera would say
                        # so): skip decoding it. The bytes after the stamp are compared, and
                        # only once they were accepted, so rejections still count (a writer that
                        # leaves CDR padding uninitialised can defeat this: it then decodes)
                        info = without_stamp(m.data)
                        if info != last_info:
                            ok = feed.camera_info(pipe, m.decode())
                            last_info = info if ok is not None else None
                    elif m.topic == image_topic:
                        summary.images += 1
                        got = (feed.image_mono(pipe, m.decode(), True) if compressed else
                               _raw_or_decoded(lambda p, d: feed.image_mono(p, d, False), pipe, m))
                        if got is None:
                            summary.rejected_images += 1
                        else:
                            n_jobs += 1
                            submit(n_jobs, got)
                            pending.append(("image", n_jobs))
                    # detection runs ahead by up to two batches per worker; all is applied in
                    # bag order. While an image waits for its result, the workers are polled
                    # at each image read (answers come a batch at a time; polling at every
                    # message was 7 % of this process's profile samples, and polling per image
                    # saved 3 % of its CPU), and waited for, a batch still filling
                    # sent first, once the workers hold all they can
                    if m.topic == image_topic and pending and pending[0][0] == "image" \
                            and pending[0][1] not in results:
                        collect(block=False)
                    while pending and (pending[0][0] == "imu" or pending[0][1] in results
                                       or len(owner) >= ahead):
                        apply(*pending.popleft())
            except BagError as e:
                summary.error = str(e)
            while pending:
                apply(*pending.popleft())
    finally:
        reader.close()
        if bar is not None:
            bar.done()
    summary.wall_s = time.perf_counter() - t_wall
    if start is not None and end:
        summary.bag_duration_s = (end - start) * 1e-9
    return summary


def _raw_or_decoded(convert: Callable[[Any, Any], Any], pipe: Any, m: Any) -> Any:
    """``convert(pipe, bytes)``; bytes that do not deserialise are a damaged bag (BagError, as
    ``m.decode()`` says it)."""
    try:
        return convert(pipe, m.data)
    except BagError:
        raise
    except Exception:
        m.decode()                                  # raises BagError naming the message
        raise
