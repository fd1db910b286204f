"""Marker detection in worker processes, so that it never holds the GIL of the process that runs
the IMU path (the estimator node) and runs on several cores (the offline run).

A :class:`DetectorProcess` is one worker: a plain ``python -m fiducial_ins_ros.detection_worker``
child (no rclpy is imported there; not a multiprocessing child either, because spawn and
forkserver children re-import the parent's main module, which imports rclpy in the node) that
owns a :class:`~..vision.measurement.MarkerMeasurer`. Images travel through a ring of
``slots`` shared-memory buffers (one copy, no pickling); the job, the camera model when it
changed, and the result travel pickled over a private socket pair
(:mod:`multiprocessing.connection`). The result goes as the
:class:`~..vision.packed.PackedFrame` the measurement wrote its solutions into
(``MarkerMeasurer.process_many_packed``: two arrays and a few lists, a small pickle, no objects
made and packed again in the worker) and :meth:`recv` makes the MarkerFrame and FrameReport of
it (:func:`~..vision.packed.unpack_frame`), the objects ``MarkerMeasurer.process`` gives
in-process.
Jobs that are already waiting when the worker takes one (up to ``batch``) are measured
together and answered in one message. The offline run keeps jobs back (``submit(...,
send=False)``) and sends them six at a time (:meth:`DetectorProcess.flush`), so that its
batches are full: per image 1.1 ms in sixes against 1.7 ms on average when each image was sent
as it was read (most batches then held one image). A slot is reused only after the result of
its image came back, so the worker never sees an image change under it.

Start-up: once it has imported what it runs and attached the shared memory, the worker says
``ready``; :meth:`DetectorProcess.wait_ready` waits for that (the node does, before it
subscribes to images: a worker still importing cv2 on a busy machine otherwise made the node drop
its first seconds of images, 2 s seen). :meth:`recv` passes over a ``ready`` it finds first.

Lifetime: the worker ignores SIGINT (a Ctrl-C in the terminal reaches the whole process group;
the parent decides when it ends), exits on ``stop`` or when its socket closes (the parent ended,
also by SIGKILL). :meth:`DetectorProcess.close` asks it to stop, then terminates / kills it.
A worker that died is seen as EOF on the socket (:class:`WorkerDied`);
:meth:`DetectorProcess.restart` starts a new one and returns the jobs that were lost.

Results are those of an in-process ``MarkerMeasurer.process`` on the same image (and tracking
prior): same code and same numbers (tested), so the node and ``fiducial_ins run`` stay equal
whatever runs where. The worker keeps no state across images that changes results: a tracked
image's prior (:mod:`..vision.tracking`) travels with its job, built by the parent from earlier
results; each marker's fit residual and the
corner sigma its R was computed with travel back in the PackedFrame, and the corner noise is
estimated from them in the parent, where the frames are applied in their order
(:class:`~..vision.corner_noise.CornerNoiseEstimator`, test/vision/test_corner_noise.py).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections import deque
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DetectorProcess", "WorkerDied", "serve"]

SLOT_BYTES = 640 * 480


class WorkerDied(RuntimeError):
    """The worker process ended without being asked to (its socket closed)."""


class DetectorProcess:
    """One detection worker process (module docstring).

    ``submit(job, t, image, camera)`` copies ``image`` ((H, W) uint8) into a free slot and sends
    the job (or keeps it for :meth:`flush`); False when all slots are in use. ``recv()``
    returns ``("ok", job, frame, report)`` or ``("error", job, text)``, or raises WorkerDied.
    ``conn`` can be waited on with :func:`multiprocessing.connection.wait`, once
    :attr:`has_result` is False (the rest of a batch's answers are then read already). Not
    thread-safe: one thread submits and receives, or the caller holds a lock around both.
    ``batch`` (default: ``slots``): how many waiting jobs the worker measures together
    (``MarkerMeasurer.process_many_packed``: the same results; the refinement's and
    measurement's numpy steps cost about as much for one image's markers as for several
    images', on the default bag's frames 2.0 ms per image alone, 1.3 in threes, 1.1 in sixes);
    it never waits for a batch to fill. ``nice``: the worker lowers its scheduling priority by
    this much (``os.nice``).
    """

    def __init__(self, marker_map: Any, config: Any, slots: int = 3,
                 slot_bytes: int = SLOT_BYTES, cv_threads: int = 1, batch: int | None = None,
                 nice: int = 0) -> None:
        self.marker_map = marker_map
        self.config = config
        self.n_slots = max(1, int(slots))
        self.batch = self.n_slots if batch is None else max(1, int(batch))
        self.slot_bytes = int(slot_bytes)
        self.cv_threads = int(cv_threads)
        self.nice = max(0, int(nice))
        self.shm = shared_memory.SharedMemory(create=True, size=self.n_slots * self.slot_bytes)
        self._buf = np.ndarray((self.n_slots, self.slot_bytes), np.uint8, self.shm.buf)
        self.restarts = 0
        self.in_flight: dict[int, int] = {}          # job -> slot (-1: image sent inline)
        self._free = list(range(self.n_slots))
        self._camera_sent: Any = None
        self._unsent: list[tuple] = []              # messages kept by submit(send=False)
        self._results: deque[tuple] = deque()       # received, not yet returned by recv
        from ..vision.packed import unpack_frame   # here: the worker imports it after init
        self._unpack = unpack_frame
        self.proc: subprocess.Popen | None = None
        self.conn: Connection | None = None
        self.ready = False                          # the worker said ``ready`` (wait_ready)
        try:
            self._start()
        except BaseException:                       # no worker: nobody else frees the memory
            self._kill()
            self.shm.close()
            self.shm.unlink()
            raise

    # ---- process -------------------------------------------------------------------------------
    def _start(self) -> None:
        a, b = socket.socketpair()
        env = dict(os.environ)
        pkg_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = pkg_root + os.pathsep + env.get("PYTHONPATH", "")
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[k] = "1"
        # glibc malloc: keep freed memory (up to 64 MB) instead of returning it to the system,
        # and serve blocks up to 64 MB from the heap rather than fresh mmaps: each image's
        # frame-sized buffers (ArucoDetector's thresholded image, contours) otherwise cost
        # about 120 page faults, 0.1-0.2 ms of system time per image
        for k in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_"):
            env.setdefault(k, str(64 << 20))
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "fiducial_ins_ros.detection_worker",
                                          str(b.fileno())], pass_fds=[b.fileno()], env=env,
                                         stdin=subprocess.DEVNULL)
        except BaseException:
            a.close()
            raise
        finally:
            b.close()
        self.conn = Connection(a.detach())
        self.conn.send(("init", self.marker_map, self.config, self.shm.name, self.slot_bytes,
                        self.n_slots, self.cv_threads, self.batch, self.nice))
        self._camera_sent = None
        self.ready = False

    def wait_ready(self, timeout: float) -> bool:
        """Wait up to ``timeout`` [s] until the worker said ``ready`` (module docstring); False
        when it did not in time (it may still, :meth:`recv` passes over the message). WorkerDied
        if it ended instead."""
        while not self.ready and not self._results:
            try:
                if not self.conn.poll(timeout):
                    return False
            except (EOFError, OSError) as e:
                raise WorkerDied(f"detection worker {self.pid} died at start ({e})") from None
            self._read()
        return self.ready

    def _read(self) -> None:
        """Read one message from the worker into the results (a ``ready`` sets :attr:`ready`)."""
        try:
            msg = self.conn.recv()
        except (EOFError, OSError, AttributeError) as e:
            raise WorkerDied(f"detection worker {self.pid} died (exit status "
                             f"{self.proc.poll() if self.proc else None}; "
                             f"{type(e).__name__})") from None
        if msg[0] == "ready":
            self.ready = True
        else:
            self._results.extend(msg[1] if msg[0] == "many" else (msg,))

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc is not None else -1

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def restart(self) -> list[int]:
        """Start a new worker after this one died; returns the jobs it had (now lost)."""
        lost = sorted(self.in_flight)
        self._kill()
        self.in_flight.clear()
        self._results.clear()           # received, not returned: counted among the lost
        self._unsent.clear()
        self._free = list(range(self.n_slots))
        self.restarts += 1
        self._start()
        return lost

    def _kill(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                pass

    def close(self, timeout: float = 2.0) -> None:
        """Ask the worker to stop, then terminate / kill it; free the shared memory."""
        if self.conn is not None:
            try:
                self.conn.send(("stop",))
            except (OSError, ValueError):
                pass
        if self.proc is not None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5.0)
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        self._buf = None  # type: ignore[assignment]
        try:
            self.shm.close()
            self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass

    # ---- jobs ----------------------------------------------------------------------------------
    @property
    def busy(self) -> int:
        return len(self.in_flight)

    def has_free_slot(self) -> bool:
        return bool(self._free)

    def submit(self, job: int, t: float, image: np.ndarray, camera: Any, send: bool = True,
               track: Any = None) -> bool:
        """Put one image in a free slot and send the job; False (nothing done) when every slot
        is in use. ``send=False`` keeps the job here until :meth:`flush` sends all kept jobs in
        one message, so that the worker measures them as one batch. ``track``: the image's
        :class:`~..vision.tracking.TrackPrior` (None: full-frame detection). WorkerDied if the
        worker is gone."""
        if not self._free:
            return False
        h, w = image.shape[:2]
        n = h * w
        if camera is not self._camera_sent:
            self._unsent.append(("camera", camera))
            self._camera_sent = camera
        if n <= self.slot_bytes:
            slot = self._free.pop()
            np.copyto(self._buf[slot, :n].reshape(h, w), image)
            self._unsent.append(("job", job, t, slot, h, w, None, track))
        else:                                       # larger than a slot: inline bytes
            slot = -1
            self._unsent.append(("job", job, t, -1, h, w, np.ascontiguousarray(image).tobytes(),
                                 track))
        self.in_flight[job] = slot
        if send:
            self.flush()
        return True

    @property
    def unsent(self) -> int:
        """Jobs submitted with ``send=False`` and not yet flushed."""
        return sum(1 for m in self._unsent if m[0] == "job")

    def flush(self) -> None:
        """Send the jobs kept by ``submit(..., send=False)`` (one message). WorkerDied if the
        worker is gone."""
        if not self._unsent:
            return
        msgs, self._unsent = self._unsent, []
        try:
            self.conn.send(msgs[0] if len(msgs) == 1 else ("many", msgs))
        except (OSError, EOFError, ValueError, AttributeError) as e:
            raise WorkerDied(f"detection worker {self.pid} is gone ({e})") from None

    def recv(self) -> tuple:
        """The next result (blocks); frees the job's slot. WorkerDied when the worker ended.
        The worker answers a batch in one message: its other results wait here
        (:attr:`has_result`)."""
        while not self._results:
            self._read()
        res = self._results.popleft()
        slot = self.in_flight.pop(res[1], -1)
        if slot >= 0:
            self._free.append(slot)
        if res[0] == "ok":
            return ("ok", res[1], *self._unpack(res[2]))
        return res

    @property
    def has_result(self) -> bool:
        """A result already received (recv returns it without reading the socket)."""
        return bool(self._results)

    def poll(self, timeout: float = 0.0) -> bool:
        """A result waiting (recv returns without blocking), within ``timeout`` [s]. True also
        when the worker is gone (recv raises WorkerDied). A ``ready`` is read and passed over."""
        if self._results:
            return True
        try:
            if self.conn is None or not self.conn.poll(timeout):
                return False
            if self.ready:
                return True
            self._read()                            # a new worker's first message: ``ready``
            return bool(self._results) or self.conn.poll(0)
        except (WorkerDied, EOFError, OSError):
            return True                             # recv() will raise WorkerDied


# ---- the worker side ------------------------------------------------------------------------------
def serve(fd: int) -> int:
    """The worker's loop (module docstring); returns its exit status."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import cv2                                      # while the parent is still busy

    from ..vision.measurement import MarkerMeasurer

    conn = Connection(fd)
    try:
        init = conn.recv()
    except EOFError:
        return 0
    _, marker_map, config, shm_name, slot_bytes, n_slots, cv_threads, batch, nice = init
    if nice:
        os.nice(nice)                               # below the process that feeds it

    if cv_threads > 0:
        cv2.setNumThreads(cv_threads)
    shm = _attach_shared_memory(shm_name)
    buf = np.ndarray((n_slots, slot_bytes), np.uint8, shm.buf)
    try:
        conn.send(("ready", os.getpid()))
    except (OSError, ValueError):
        return 0                                    # the parent ended
    camera = None
    measurer = None
    inbox: deque[tuple] = deque()                   # messages read, in their order
    while True:
        try:
            if not inbox:
                _take(inbox, conn.recv())
            while len(inbox) < batch and conn.poll():   # the jobs already waiting, too
                _take(inbox, conn.recv())
        except (EOFError, OSError):
            break                                   # the parent ended
        kind = inbox[0][0]
        if kind == "stop":
            break
        if kind == "camera":
            camera, measurer = inbox.popleft()[1], None
            continue
        # the jobs waiting (up to ``batch``) are measured together
        jobs = []
        while inbox and inbox[0][0] == "job" and len(jobs) < batch:
            jobs.append(inbox.popleft())
        try:
            if measurer is None:
                measurer = MarkerMeasurer(marker_map, camera, config)
            outs = _measure_jobs(measurer, buf, jobs)
        except Exception as e:                      # reported, the worker goes on
            outs = [("error", job[1], f"{type(e).__name__}: {e}") for job in jobs]
        try:
            conn.send(outs[0] if len(outs) == 1 else ("many", outs))
        except (OSError, ValueError):
            break
    del buf
    shm.close()
    return 0


def _take(inbox: deque, msg: tuple) -> None:
    """Queue one message from the parent (a ``("many", messages)`` as its messages)."""
    inbox.extend(msg[1] if msg[0] == "many" else (msg,))


def _attach_shared_memory(name: str) -> shared_memory.SharedMemory:
    """The parent's segment ``name``, not registered with a resource tracker: the parent owns
    it and unlinks it. Before Python 3.13 every attach registers the segment, which starts a
    tracker process (another interpreter, 10-30 ms of CPU) in each worker, only for the worker
    to unregister it again."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg]
    except TypeError:                               # Python < 3.13: no track argument
        pass
    from multiprocessing import resource_tracker

    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None  # type: ignore[assignment]
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register


def _measure_jobs(measurer: Any, buf: np.ndarray, jobs: list[tuple]) -> list[tuple]:
    """The answers to ``jobs`` (``("job", job, t, slot, h, w, data, track)``), measured in one
    batch; if the batch fails, one by one, so that only the image at fault reports the error."""
    def image(msg: tuple) -> np.ndarray:
        _, _, _, slot, h, w, data, _ = msg
        return buf[slot, :h * w].reshape(h, w) if data is None else \
            np.frombuffer(data, np.uint8).reshape(h, w)

    if len(jobs) > 1:
        try:
            measured = measurer.process_many_packed([(m[2], image(m)) for m in jobs],
                                                    [m[7] for m in jobs])
            return [("ok", m[1], p) for m, p in zip(jobs, measured)]
        except Exception:
            pass
    outs = []
    for m in jobs:
        try:
            p, = measurer.process_many_packed([(m[2], image(m))], [m[7]])
            outs.append(("ok", m[1], p))
        except Exception as e:                      # reported, the worker goes on
            outs.append(("error", m[1], f"{type(e).__name__}: {e}"))
    return outs
