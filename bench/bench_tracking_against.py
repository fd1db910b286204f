"""Tracking side by side: this tree's tracked frames against another tree's (e.g. main's) and
AprilTag 3, in one run (bench_vision.bench_tracking's setup: per SCENARIOS height, TRACK_FRAMES
frames of the 1 m/s pass at 30 Hz, keyframe every TRACK_INTERVAL frames).

Each tree runs in its own process (``PYTHONPATH`` set to the tree) with its own TrackScheduler,
so each builds its priors from its own results; the driver renders the frames once, sends each
frame to both and runs AprilTag 3 itself, alternating per repeat: tree A, tree B, AprilTag 3,
REPEATS times, the fastest of each counting. Reported per tree and height: the median tracked
frame, the mean over all frames (keyframes and fall-backs included), frames by mode, tracking
and full-frame recall (markers fully in view with >= 20 px edges, as bench_vision), the
AprilTag 3 median and the ratios; and whether both trees gave bit-identical packed frames
(ids, statuses, corners, solution rows, tracking poses) on every frame.

Run: ``.venv/bin/python bench/bench_tracking_against.py /path/to/other/tree`` (about 2 min).
"""
from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


def _worker() -> None:
    """A tree's side: commands (pickled on stdin), answers (pickled on stdout)."""
    import cv2
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.markers import MarkerMap
    from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig
    from fiducial_ins_ros.vision.tracking import TrackingConfig, TrackScheduler
    cv2.setNumThreads(1)
    interval = int(sys.argv[2])
    mm = MarkerMap.grid(21, 21, 0.5, 0.2)
    cam = CameraModel.from_fov(640, 480, 90.0)
    cfg = MeasurementConfig(tracking=TrackingConfig(enabled=True, keyframe_interval=interval))
    trk, full = MarkerMeasurer(mm, cam, cfg), MarkerMeasurer(mm, cam)
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sched = state = None
    while True:
        cmd = pickle.load(inp)
        if cmd[0] == "quit":
            return
        if cmd[0] == "start":
            sched, ans = TrackScheduler(cfg.tracking), None
        elif cmd[0] == "frame":
            _, t, image = cmd
            i = sched.next_frame()
            prior = sched.prior(i)
            sched.sent(i)
            state = [i, t, image, prior, None]
            ans = None
        elif cmd[0] == "run":
            _, t, image, prior, _ = state
            t0 = time.perf_counter()
            p = trk.process_many_packed([(t, image)], [prior])[0]
            from fiducial_ins_ros.vision.packed import unpack_frame
            _, rep = unpack_frame(p)
            ans = time.perf_counter() - t0
            state[4] = (p, rep)
        elif cmd[0] == "record":
            i, t, image, _, (p, rep) = state
            sched.record(i, p.track)
            _, rep_full = full.process(t, image)
            ans = (p._replace(detect_ms=0.0, measure_ms=0.0),
                   {m.marker_id: m.corners for m in rep.results},
                   {m.marker_id: m.corners for m in rep_full.results})
        pickle.dump(ans, out)
        out.flush()


class _Tree:
    def __init__(self, root: str, interval: int) -> None:
        env = dict(os.environ, PYTHONPATH=str(root))
        self.root = root
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", str(interval)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                     cwd=str(root))

    def ask(self, *cmd):
        pickle.dump(cmd, self.proc.stdin)
        self.proc.stdin.flush()
        return pickle.load(self.proc.stdout)

    def close(self) -> None:
        pickle.dump(("quit",), self.proc.stdin)
        self.proc.stdin.flush()
        self.proc.wait(30)


def _same(a, b) -> bool:
    if a.ids != b.ids or a.status != b.status or a.track.mode != b.track.mode \
            or a.track.unseen != b.track.unseen:
        return False
    if (a.track.pose is None) != (b.track.pose is None):
        return False
    arrays = [(a.corners, b.corners), (a.sol, b.sol)]
    if a.track.pose is not None:
        arrays += [(a.track.pose.R_CG, b.track.pose.R_CG), (a.track.pose.t_C, b.track.pose.t_C)]
    return all(np.array_equal(x, y, equal_nan=True) for x, y in arrays)


def main(other: str) -> str:
    import cv2
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE / "bench"))
    from bench_vision import (REPEATS, SCENARIOS, TRACK_FRAMES, TRACK_INTERVAL,
                              _apriltag_detector, _release_apriltag, _score)
    from fiducial_ins_ros.sim.render import (FloorRenderer, markers_fully_in_view,
                                             moving_downward_poses)
    from fiducial_ins_ros.vision.camera import CameraModel
    from fiducial_ins_ros.vision.markers import MarkerMap
    cv2.setNumThreads(1)
    marker_map = MarkerMap.grid(21, 21, 0.5, 0.2)
    camera = CameraModel.from_fov(640, 480, 90.0)
    renderer = FloorRenderer(marker_map, camera, seed=21)
    trees = {"other": _Tree(other, TRACK_INTERVAL), "this": _Tree(str(HERE), TRACK_INTERVAL)}
    apriltag = _apriltag_detector()
    rows = []
    try:
        for label, h in SCENARIOS:
            for tr in trees.values():
                tr.ask("start")
            st = {k: {"t": [], "modes": [], "hits": 0, "hits_full": 0} for k in trees}
            t_at, n_truth, identical = [], 0, 0
            for j, (D, r) in enumerate(moving_downward_poses(TRACK_FRAMES, 30.0, height=h)):
                image = renderer.render(D, r, frame=j)
                truth = markers_fully_in_view(marker_map, camera, D, r, min_edge_px=20.0)
                n_truth += len(truth)
                best = {k: math.inf for k in trees}
                best_at = math.inf
                for tr in trees.values():
                    tr.ask("frame", j / 30.0, image)
                for _ in range(REPEATS):
                    for k, tr in trees.items():
                        best[k] = min(best[k], tr.ask("run"))
                    if apriltag is not None:
                        t0 = time.perf_counter()
                        apriltag.detect(image)
                        best_at = min(best_at, time.perf_counter() - t0)
                t_at.append(best_at)
                packed = {}
                for k, tr in trees.items():
                    p, res, res_full = tr.ask("record")
                    packed[k] = p
                    st[k]["t"].append(best[k])
                    st[k]["modes"].append(p.track.mode)
                    st[k]["hits"] += _score(res, truth)[0]
                    st[k]["hits_full"] += _score(res_full, truth)[0]
                identical += _same(packed["other"], packed["this"])
            at_ms = 1e3 * float(np.median(t_at))
            for k in trees:
                s = st[k]
                tracked = [t for t, m in zip(s["t"], s["modes"]) if m == "tracked"]
                trk_ms = 1e3 * float(np.median(tracked)) if tracked else math.nan
                mean_ms = 1e3 * float(np.mean(s["t"]))
                rows.append((label, k, len(tracked), s["modes"].count("fallback"), trk_ms,
                             mean_ms, at_ms, s["hits"] / n_truth, s["hits_full"] / n_truth,
                             identical))
    finally:
        for tr in trees.values():
            tr.close()
        _release_apriltag(apriltag)
    lines = [f"this tree: {HERE}; other: {other}", "",
             "| markers | tree | tracked / fell back | tracked ms (median) | all frames ms (mean) "
             "| AprilTag 3 ms | tracked / AT3 | all frames / AT3 | recall tracking / full frame "
             "| frames bit-identical |", "|---|---|---|---|---|---|---|---|---|---|"]
    for label, k, nt, nf, trk, mean, at, rec, rec_full, same in rows:
        lines.append(f"| {label} | {k} | {nt} / {nf} | {trk:.2f} | {mean:.2f} | {at:.2f} | "
                     f"{trk / at:.2f} | {mean / at:.2f} | {rec:.4f} / {rec_full:.4f} | "
                     f"{same} of {TRACK_FRAMES} |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker()
    else:
        print(main(sys.argv[1] if len(sys.argv) > 1 else "/work/main"))
