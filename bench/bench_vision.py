"""Vision benchmark: detection + measurement vs AprilTag 3 (pupil-apriltags), and rendering.

``main() -> str`` returns a markdown report (printed when run as a script): for 640x480 frames
with about 5, 20 and 50 markers in view (100 frames each, random poses around a height chosen
for that count, tilts of about 6 deg), the median milliseconds per frame of

* ours: ``MarkerMeasurer.process`` (cv2 ArucoDetector + edge-line refinement + IPPE/Gauss-Newton
  measurement (7) with covariance), and
* AprilTag 3: ``pupil_apriltags.Detector(quad_decimate=2, nthreads=1).detect`` (detection only;
  corners converted to OpenCV order, minus 0.5 px for its pixel-corner convention),

both timed on the same frames, on one thread each (``cv2.setNumThreads(1)``): per frame
``REPEATS`` runs of each, alternating ours / AprilTag 3, and the fastest run of each is its time
for that frame (a shared machine adds other jobs' time slices to some runs; the minimum is the
CPU cost, and alternating leaves both with the same cache state); recall of the markers fully in view with >= 20 px edges and the
median corner error against the rendered truth for both; the ratio of the median times; the CPU
a detection worker process spends per image of the ~20 scenario (fed one image at a time, and
sent six at a time with two such batches in flight, as ``fiducial_ins run`` does); and the
renderer's ms per frame with and without motion blur. Beside ours, the detector's former
settings (``FORMER_DETECTOR``) are timed on the same frames in the same alternating loop, so
the cost of today's settings is a ratio from one run. The real-photograph table
(:func:`bench_real_recall`, when ../shared/real is there): AprilTag 3's three swarmathon test
photographs, tags found against its own reference detections by ours, the former settings,
plain cv2 ArucoDetector at its defaults and pupil-apriltags. Numbers come from a single run on a
machine that may be shared: read the ratios, not the absolute times, and expect +-20 %.

Run: ``.venv/bin/python bench/bench_vision.py`` (about one to two minutes).
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.sim.render import (CameraRealism, FloorRenderer, Motion,  # noqa: E402
                                         markers_fully_in_view, random_downward_poses)
from fiducial_ins_ros.vision.camera import CameraModel  # noqa: E402
from fiducial_ins_ros.vision.detector import DetectorConfig, MarkerDetector  # noqa: E402
from fiducial_ins_ros.vision.markers import Marker, MarkerMap  # noqa: E402
from fiducial_ins_ros.vision.measurement import MarkerMeasurer  # noqa: E402
from fiducial_ins_ros.vision.reference import (apriltag_corners_to_opencv,  # noqa: E402
                                               match_reference, read_apriltag_reference)

# (label, camera height [m]) over a 0.5 m grid of 0.2 m tags: about 12 h^2 markers in view
SCENARIOS = (("~5", 0.8), ("~20", 1.35), ("~50", 2.15))
FRAMES = 100
REPEATS = 3           # timed runs per frame and detector, alternating; the fastest counts
SWARMATHON = Path(__file__).resolve().parents[2] / "shared" / "real" / "apriltag_swarmathon"
# the detector settings before they were chosen on real photographs (one 15 px window, 0.08
# perimeter rate, cv2's error correction and perspective sampling, no code check)
FORMER_DETECTOR = DetectorConfig(adaptive_win_min=15, adaptive_win_max=15, adaptive_win_step=10,
                                 adaptive_thresh_constant=7.0, min_perimeter_rate=0.08,
                                 error_correction_rate=0.6, perspective_px_per_cell=4,
                                 max_code_errors=-1, redecode_max_edge_px=0.0)
# today's settings without the second pass over undecoded small contours (issue 13)
NO_REDECODE = DetectorConfig(redecode_max_edge_px=0.0)


def _apriltag_detector():
    try:
        import pupil_apriltags
    except ImportError:
        return None
    return pupil_apriltags.Detector(families="tag36h11", nthreads=1, quad_decimate=2.0)


def _release_apriltag(detector) -> None:
    """pupil-apriltags' ``Detector.__del__`` frees the tag families before the detector, whose
    destroy then walks the freed families: an intermittent segfault when the detector is
    collected (1 in 2 to 3 runs here, at exit). Detaching the families first avoids it."""
    if detector is not None:
        detector.libc.apriltag_detector_clear_families(detector.tag_detector_ptr)


def _score(found: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> tuple[int, list]:
    hits, errs = 0, []
    for mid, corners in truth.items():
        if mid in found:
            hits += 1
            errs.extend(np.linalg.norm(found[mid] - corners, axis=1))
    return hits, errs


def _scenario_poses(k: int, h: float) -> list:
    return random_downward_poses(FRAMES, seed=100 + k, height=(0.9 * h, 1.1 * h),
                                 xy_half_range=2.0, tilt_sigma_rad=0.1)


def bench_detection(marker_map: MarkerMap, camera: CameraModel, apriltag) -> list[dict]:
    renderer = FloorRenderer(marker_map, camera, seed=21)
    measurer = MarkerMeasurer(marker_map, camera)
    former = MarkerMeasurer(marker_map, camera, detector_config=FORMER_DETECTOR)
    rows = []
    for k, (label, h) in enumerate(SCENARIOS):
        poses = _scenario_poses(k, h)
        t_ours, t_at, t_former, n_view = [], [], [], []
        parts: dict[str, list[float]] = {"aruco": [], "detect": [], "measure": []}
        n_truth = hits_ours = hits_at = hits_former = 0
        err_ours: list = []
        err_at: list = []
        for j, (D, r) in enumerate(poses):
            image = renderer.render(D, r, frame=j)
            truth = markers_fully_in_view(marker_map, camera, D, r, min_edge_px=20.0)
            n_view.append(len(truth))
            n_truth += len(truth)
            # REPEATS alternating runs of the two detectors on this frame, the fastest of each
            # kept (as timeit does: on a shared machine a run's time is its CPU cost plus
            # whatever else was scheduled; alternating keeps the cache state alike for both)
            best_ours = best_at = best_aruco = best_former = math.inf
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                _, rep = measurer.process(float(j), image)
                dt = time.perf_counter() - t0
                if dt < best_ours:
                    best_ours, report = dt, rep
                t0 = time.perf_counter()
                _, rep_former = former.process(float(j), image)
                best_former = min(best_former, time.perf_counter() - t0)
                if apriltag is not None:
                    t0 = time.perf_counter()
                    dets = apriltag.detect(image)
                    best_at = min(best_at, time.perf_counter() - t0)
            # where our time goes: ArucoDetector alone (same parameters), and the detector /
            # measurement split of the fastest process() run
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                measurer.detector.aruco_candidates(image)
                best_aruco = min(best_aruco, time.perf_counter() - t0)
            parts["aruco"].append(1e3 * best_aruco)
            parts["detect"].append(report.detect_ms)
            parts["measure"].append(report.measure_ms)
            t_ours.append(best_ours)
            t_former.append(best_former)
            ours = {r_.marker_id: r_.corners for r_ in report.results}
            h_, e_ = _score(ours, truth)
            hits_ours += h_
            err_ours += e_
            hits_former += _score({r_.marker_id: r_.corners for r_ in rep_former.results},
                                  truth)[0]
            if apriltag is not None:
                t_at.append(best_at)
                at = {int(d.tag_id): apriltag_corners_to_opencv(d.corners) for d in dets}
                h_, e_ = _score(at, truth)
                hits_at += h_
                err_at += e_
        row = {"label": label, "in_view": float(np.median(n_view)), "frames": FRAMES,
               "ours_ms": 1e3 * float(np.median(t_ours)), "ours_recall": hits_ours / n_truth,
               "ours_err": float(np.median(err_ours)),
               "former_ms": 1e3 * float(np.median(t_former)),
               "former_recall": hits_former / n_truth,
               **{f"{k}_ms": float(np.median(v)) for k, v in parts.items()}}
        if apriltag is not None:
            row.update(at_ms=1e3 * float(np.median(t_at)), at_recall=hits_at / n_truth,
                       at_err=float(np.median(err_at)))
        rows.append(row)
    return rows


TRACK_FRAMES = 100
TRACK_INTERVAL = 20


def bench_tracking(marker_map: MarkerMap, camera: CameraModel, apriltag) -> list[dict]:
    """Tracking (vision/tracking.py) against full-frame detection and AprilTag 3, side by side
    on the same frames: per SCENARIOS height, TRACK_FRAMES frames of a smooth 1 m/s pass at
    30 Hz (``moving_downward_poses``, yawing 0.3 rad/s), each frame's prior built by the
    TrackScheduler from the results before it (keyframe every TRACK_INTERVAL frames). Per
    frame the fastest of REPEATS alternating runs of: ours with tracking (the frame's own
    prior), ours full-frame, AprilTag 3. Reported: the median over the tracked frames, the
    mean over all frames (keyframes and fall-backs included: what a run costs per image), the
    full-frame and AprilTag 3 medians, and the recall of both of ours over the markers fully in
    view with >= 20 px edges."""
    from fiducial_ins_ros.sim.render import moving_downward_poses
    from fiducial_ins_ros.vision.measurement import MeasurementConfig
    from fiducial_ins_ros.vision.tracking import TrackingConfig, TrackScheduler

    renderer = FloorRenderer(marker_map, camera, seed=21)
    cfg = MeasurementConfig(tracking=TrackingConfig(enabled=True,
                                                    keyframe_interval=TRACK_INTERVAL))
    full, tracker = MarkerMeasurer(marker_map, camera), MarkerMeasurer(marker_map, camera, cfg)
    rows = []
    for label, h in SCENARIOS:
        sched = TrackScheduler(cfg.tracking)
        poses = moving_downward_poses(TRACK_FRAMES, 30.0, height=h)
        t_trk, t_full, t_at, modes, n_view = [], [], [], [], []
        hits_trk = hits_full = n_truth = 0
        for j, (D, r) in enumerate(poses):
            image = renderer.render(D, r, frame=j)
            truth = markers_fully_in_view(marker_map, camera, D, r, min_edge_px=20.0)
            n_view.append(len(truth))
            n_truth += len(truth)
            i = sched.next_frame()
            prior = sched.prior(i)
            sched.sent(i)
            best_trk = best_full = best_at = math.inf
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                _, rep = tracker.process(j / 30.0, image, prior)
                best_trk = min(best_trk, time.perf_counter() - t0)
                t0 = time.perf_counter()
                _, rep_full = full.process(j / 30.0, image)
                best_full = min(best_full, time.perf_counter() - t0)
                if apriltag is not None:
                    t0 = time.perf_counter()
                    apriltag.detect(image)
                    best_at = min(best_at, time.perf_counter() - t0)
            sched.record(i, rep.track)
            modes.append(rep.track.mode)
            t_trk.append(best_trk)
            t_full.append(best_full)
            t_at.append(best_at)
            hits_trk += _score({m.marker_id: m.corners for m in rep.results}, truth)[0]
            hits_full += _score({m.marker_id: m.corners for m in rep_full.results}, truth)[0]
        tracked = [t for t, m in zip(t_trk, modes) if m == "tracked"]
        row = {"label": label, "in_view": float(np.median(n_view)), "frames": TRACK_FRAMES,
               "tracked": len(tracked), "fallback": modes.count("fallback"),
               "tracked_ms": 1e3 * float(np.median(tracked)) if tracked else math.nan,
               "mean_ms": 1e3 * float(np.mean(t_trk)), "full_ms": 1e3 * float(np.median(t_full)),
               "trk_recall": hits_trk / n_truth, "full_recall": hits_full / n_truth}
        if apriltag is not None:
            row["at_ms"] = 1e3 * float(np.median(t_at))
        rows.append(row)
    return rows


def _tracking_lines(rows: list[dict]) -> list[str]:
    lines = ["", "### Tracking: measured where the previous frames predict the markers",
             "", "| markers in view (median) | frames: tracked / fell back | tracked frame ms "
             "(median) | all frames ms (mean) | full-frame ms | AprilTag 3 ms | tracked / "
             "AprilTag 3 | all frames / AprilTag 3 | recall tracking / full frame |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        at = (f"{r['at_ms']:.2f} | {r['tracked_ms'] / r['at_ms']:.2f} | "
              f"{r['mean_ms'] / r['at_ms']:.2f}") if "at_ms" in r else "n/a | n/a | n/a"
        lines.append(f"| {r['label']} ({r['in_view']:.0f}) | {r['tracked']} / {r['fallback']} of "
                     f"{r['frames']} | {r['tracked_ms']:.2f} | {r['mean_ms']:.2f} | "
                     f"{r['full_ms']:.2f} | {at} | {r['trk_recall']:.4f} / "
                     f"{r['full_recall']:.4f} |")
    lines += ["", f"A 1 m/s pass at 30 Hz (yawing 0.3 rad/s) over the same floor, "
              f"{TRACK_FRAMES} frames per height, keyframe every {TRACK_INTERVAL} frames "
              "(vision.tracking, vision.keyframe_interval); per frame the fastest of "
              f"{REPEATS} alternating runs of ours with tracking, ours full-frame and AprilTag 3, "
              "all three detection + measurement (7) except AprilTag 3 (detection only). The "
              "frame after each keyframe has no velocity yet: its markers are searched for "
              "near the keyframe's pose first (vision/tracking.py), a fall-back only when "
              "that fails; 'all frames' is the mean over keyframes, fall-backs and tracked "
              "frames."]
    return lines


def bench_real_recall() -> list[dict] | None:
    """Tags found on AprilTag 3's three real photographs (../shared/real/apriltag_swarmathon)
    against its own reference detections (quad_decimate 1, no edge refinement), matched by id
    and place: ours (MarkerDetector, today's settings and the former ones), pupil-apriltags as
    in the speed table (quad_decimate 2) and with the reference's settings, and plain cv2
    ArucoDetector at its defaults. Per detector: found / reference per photograph, median
    corner distance to the reference [px], tags decoded that match no reference tag, and the
    median time per photograph (fastest of REPEATS). None when the photographs are absent."""
    photos = sorted(SWARMATHON.glob("*.jpg")) if SWARMATHON.is_dir() else []
    if not photos:
        return None
    data = [(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
             read_apriltag_reference(p.with_suffix(".txt"))) for p in photos]
    mm = MarkerMap("DICT_APRILTAG_36h11", 0.1,
                   {i: Marker(i, np.zeros(3), 0.1) for i in range(587)})
    h, w = data[0][0].shape
    cam = CameraModel.from_fov(w, h, 60.0)             # no calibration: recall and corners only
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    plain = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())

    def ours(config):
        det = MarkerDetector(mm, cam, config)
        return lambda img: (lambda d: (d.ids, d.corners))(det.detect(img))

    def cv2_plain(img):
        corners, ids, _ = plain.detectMarkers(img)
        return (np.zeros(0, int), np.zeros((0, 4, 2))) if ids is None else \
            (ids.ravel(), np.array(corners, float).reshape(-1, 4, 2))

    detectors = [("ours", ours(DetectorConfig())),
                 ("ours without the second pass (redecode_max_edge_px 0)", ours(NO_REDECODE)),
                 ("ours, former settings", ours(FORMER_DETECTOR)),
                 ("plain cv2 ArucoDetector, defaults", cv2_plain)]
    ats = []
    try:
        import pupil_apriltags
        for label, dec in (("pupil-apriltags, quad_decimate 2", 2.0),
                           ("pupil-apriltags, quad_decimate 1, no edge refinement (the "
                            "reference's settings)", 1.0)):
            at = pupil_apriltags.Detector(families="tag36h11", nthreads=1, quad_decimate=dec,
                                          refine_edges=dec == 2.0)
            ats.append(at)
            detectors.append((label, (lambda a: lambda img: (
                lambda ds: (np.array([d.tag_id for d in ds], int),
                            apriltag_corners_to_opencv(np.array([d.corners for d in ds], float)
                                                       .reshape(-1, 4, 2))))(a.detect(img)))(at)))
    except ImportError:
        pass
    rows = []
    try:
        for label, fn in detectors:
            found, errs, extra, times = [], [], 0, []
            for img, ref in data:
                best = math.inf
                for _ in range(REPEATS):
                    t0 = time.perf_counter()
                    ids, corners = fn(img)
                    best = min(best, time.perf_counter() - t0)
                times.append(best)
                pairs = match_reference(ids, corners, ref)
                found.append(len(pairs))
                extra += len(ids) - len(pairs)
                errs += [np.linalg.norm(corners[j] - ref[k][1], axis=1) for k, j in pairs]
            e = np.concatenate(errs) if errs else np.zeros(0)
            rows.append({"label": label, "found": found, "ref": [len(r) for _, r in data],
                         "err": float(np.median(e)) if e.size else math.nan,
                         "within": float(np.mean(e <= 0.5)) if e.size else math.nan,
                         "extra": extra, "ms": 1e3 * float(np.median(times))})
    finally:
        for at in ats:
            _release_apriltag(at)
    return rows


def bench_far_tags(marker_map: MarkerMap, camera: CameraModel) -> dict | None:
    """Far, small tags on rendered frames (``realistic_frames(edge_px=(10, 16))``: the
    realistic camera at 4-6.4 m, 8 runs of 3 frames, as test_detector.py's far tests): recall
    over the markers fully in view with >= 12 px edges, and among those AprilTag 3 finds at the
    reference's settings (quad_decimate 1, no edge refinement), for ours, ours without the
    second pass and plain cv2 at its defaults; wrong ids (an id not on the floor, or over 3 px
    from its id's true corners) and the median ms per frame (detection only, one run each;
    these frames hold 100-200 markers). None without pupil-apriltags."""
    from fiducial_ins_ros.sim.render import realistic_frames, true_corners_px
    try:
        import pupil_apriltags
    except ImportError:
        return None
    frames = realistic_frames(marker_map, camera, n_runs=8, per_run=3, edge_px=(10.0, 16.0))
    at = pupil_apriltags.Detector(families="tag36h11", nthreads=1, quad_decimate=1.0,
                                  refine_edges=False)
    plain = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
        cv2.aruco.DetectorParameters())

    def ours(config):
        # one detector per run's camera, made before the frames are timed
        dets = {id(rd): MarkerDetector(marker_map, rd.camera, config) for rd, *_ in frames}

        def detect(renderer, image):
            d = dets[id(renderer)].detect(image)
            return d.ids, d.corners
        return detect

    def cv2_plain(renderer, image):
        corners, ids, _ = plain.detectMarkers(image)
        return (np.zeros(0, int), np.zeros((0, 4, 2))) if ids is None else \
            (ids.ravel(), np.array(corners, float).reshape(-1, 4, 2))

    cases = [("ours", ours(DetectorConfig())),
             ("ours without the second pass", ours(NO_REDECODE)),
             ("plain cv2 ArucoDetector, defaults", cv2_plain)]
    stats = {label: {"found": 0, "of_at": 0, "wrong": 0, "ms": []} for label, _ in cases}
    stats["AprilTag 3 (reference settings)"] = {"found": 0, "of_at": 0, "wrong": 0, "ms": []}
    n_truth = n_at = 0
    try:
        for renderer, image, D, r in frames:
            truth = set(markers_fully_in_view(marker_map, renderer.camera, D, r,
                                              min_edge_px=12.0))
            t0 = time.perf_counter()
            theirs = {int(d.tag_id) for d in at.detect(image)}
            st = stats["AprilTag 3 (reference settings)"]
            st["ms"].append(1e3 * (time.perf_counter() - t0))
            n_truth += len(truth)
            n_at += len(theirs & truth)
            st["found"] += len(theirs & truth)
            st["of_at"] += len(theirs & truth)
            for label, fn in cases:
                t0 = time.perf_counter()
                ids, corners = fn(renderer, image)
                stats[label]["ms"].append(1e3 * (time.perf_counter() - t0))
                # an id not on the floor is wrong; so is one over 3 px from its true corners
                on_floor = np.isin(ids, marker_map.ids)
                _, uv, _ = true_corners_px(marker_map, renderer.camera, D, r, ids[on_floor])
                far_off = ~(np.linalg.norm(corners[on_floor] - uv, axis=2).max(axis=1) < 3.0)
                got = set(ids[on_floor].tolist())
                stats[label]["found"] += len(got & truth)
                stats[label]["of_at"] += len(got & truth & theirs)
                stats[label]["wrong"] += int((~on_floor).sum() + far_off.sum())
    finally:
        _release_apriltag(at)
    return {"frames": len(frames), "truth": n_truth, "at": n_at, "rows": stats}


def _far_lines(far: dict) -> list[str]:
    lines = ["", "### Far, small tags on renders (10-16 px edges, realistic camera)", "",
             "| detector | recall (>= 12 px edges) | of AprilTag 3's | wrong ids | ms per frame "
             "(median) |", "|---|---|---|---|---|"]
    for label, st in far["rows"].items():
        lines.append(f"| {label} | {st['found'] / far['truth']:.4f} | "
                     f"{st['of_at'] / max(far['at'], 1):.4f} | {st['wrong']} | "
                     f"{float(np.median(st['ms'])):.1f} |")
    lines += ["", f"{far['frames']} frames of ``realistic_frames(edge_px=(10, 16))`` (4-6.4 m "
              f"with the 90 deg camera; blur, motion, uneven light, lens, JPEG): {far['truth']} "
              f"markers fully in view with >= 12 px edges, {far['at']} of them found by "
              "AprilTag 3 at the reference's settings (quad_decimate 1, no edge refinement). "
              "The second pass reads the small contours ArucoDetector could not decode "
              "through their edge-refined corners (vision/detector.py)."]
    return lines


def _beat_text(rows: list[dict]) -> str:
    """The 'what it would take' paragraph, with this run's figures."""
    lo, hi = rows[0], rows[-1]
    ours_py = [r["detect_ms"] - r["aruco_ms"] + r["measure_ms"] for r in (lo, hi)]
    per_marker = (ours_py[1] - ours_py[0]) / max(hi["in_view"] - lo["in_view"], 1.0)
    share = (f"{hi['aruco_ms'] / hi['at_ms']:.2f} of AprilTag 3's time" if "at_ms" in hi
             else f"{hi['aruco_ms']:.2f} ms")
    tracked = (f"{ours_py[1] / hi['at_ms']:.2f} of AprilTag 3's time" if "at_ms" in hi
               else f"{ours_py[1]:.1f} ms")
    return (f"What it would take to beat AprilTag 3 (read with the split above): at "
            f"{hi['label']} markers cv2's ArucoDetector alone costs {share} (contours of the "
            "whole frame, then a perspective warp and decode of about three candidates per "
            "marker: the black square, its white quiet-zone square, nested contours), and our "
            f"numpy edge refinement and measurement add {ours_py[1]:.1f} ms (about "
            f"{ours_py[0] - per_marker * lo['in_view']:.1f} ms of fixed per-call overhead plus "
            f"{1e3 * per_marker:.0f} us per marker in this run). Tuning ArucoDetector further "
            "(thresholds, window sizes, candidate distances, perspective sampling, the aruco3 "
            "pyramid) bought 10 % at most or lost recall, and cv2 does not expose the candidate "
            "stage to drop the quiet-zone squares before decoding. What would win: (1) the "
            "filter's prediction: in tracking, project each mapped marker's corners from the "
            "predicted pose and run only the edge refinement and measurement on those quads "
            "(they need a start within about a code cell; the ids are known, nothing to "
            "decode), with a full-frame detection every few frames or when the predicted "
            "corner uncertainty grows past a cell; the cost is then the 'detect minus "
            f"ArucoDetector' and measurement columns, {tracked} at {hi['label']} markers; (2) "
            "detecting only in the predicted regions of interest (ArucoDetector on crops around "
            "the predicted quads) when a full decode is wanted; (3) the refinement and "
            "measurement in compiled code (numba or C++), which removes most of their fixed "
            "overhead.")


def bench_worker(marker_map: MarkerMap, camera: CameraModel, scenario: int = 1,
                 passes: int = 3) -> dict[str, float]:
    """CPU of a detection worker (:class:`DetectorProcess`, the process ``fiducial_ins run`` and
    the node detect in) per image, over the frames of SCENARIOS[scenario] (``passes`` times):
    fed one image at a time (each job answered before the next is sent: the node at 30 Hz),
    and as ``fiducial_ins run`` feeds it: jobs kept back and sent six at a time, up to two such
    batches in flight (the worker measures each six as one batch). Start-up excluded (the
    first answer comes before the clock starts); from /proc, so Linux only."""
    from fiducial_ins_ros.detection_worker import DetectorProcess
    from fiducial_ins_ros.offline import _BATCH
    from fiducial_ins_ros.vision.measurement import MeasurementConfig

    label, h = SCENARIOS[scenario]
    renderer = FloorRenderer(marker_map, camera, seed=21)
    images = [renderer.render(D, r, frame=j)
              for j, (D, r) in enumerate(_scenario_poses(scenario, h))]
    tick = os.sysconf("SC_CLK_TCK")

    def cpu(pid: int) -> float:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / tick

    w = DetectorProcess(marker_map, MeasurementConfig(), slots=2 * _BATCH, batch=_BATCH)
    try:
        w.submit(0, 0.0, images[0], camera)
        w.recv()
        jobs = images * passes
        c0 = cpu(w.pid)
        for k, image in enumerate(jobs):
            w.submit(k, 0.0, image, camera)
            w.recv()
        c1 = cpu(w.pid)
        k = done = 0
        while done < len(jobs):
            while k < len(jobs) and w.submit(k, 0.0, jobs[k], camera, send=False):
                k += 1
                if w.unsent >= _BATCH:
                    w.flush()
            w.flush()
            w.recv()
            done += 1
            while w.has_result:                     # the rest of the batch's answers
                w.recv()
                done += 1
        c2 = cpu(w.pid)
    finally:
        w.close()
    return {"label": label, "images": len(jobs), "one_ms": 1e3 * (c1 - c0) / len(jobs),
            "batched_ms": 1e3 * (c2 - c1) / len(jobs), "batch": _BATCH}


def bench_render(marker_map: MarkerMap, camera: CameraModel, n: int = 60) -> dict[str, float]:
    """The renderer's median ms per frame: the ideal camera still and with motion blur, and
    CameraRealism.realistic() (its seed-3 draw, each lens model, the drawn 5-20 ms exposure)
    with the same motion."""
    poses = random_downward_poses(n, seed=7, height=(0.8, 2.5), xy_half_range=2.0)
    omega_C, v_C = np.array([0.6, -0.4, 0.3]), np.array([0.8, 0.3, 0.0])
    motion = Motion(omega_C=omega_C, v_C=v_C, exposure_s=0.005)
    ideal = FloorRenderer(marker_map, camera, seed=3)
    cases = [("no blur", ideal, None), ("motion blur (5 ms, 0.8 rad/s, 0.85 m/s)", ideal, motion)]
    for lens in ("plumb_bob", "equidistant"):
        real = FloorRenderer(marker_map, camera, seed=3, realism=replace(
            CameraRealism.realistic(), distortion_models=(lens,)))
        cases.append((f"realistic, {lens}, motion blur over its "
                      f"{1e3 * real.settings.exposure_s:.0f} ms exposure",
                      real, real.motion(omega_C, v_C)))
    out = {}
    for name, renderer, mot in cases:
        ts = []
        for j, (D, r) in enumerate(poses):
            t0 = time.perf_counter()
            renderer.render(D, r, motion=mot, frame=j)
            ts.append(time.perf_counter() - t0)
        out[name] = 1e3 * float(np.median(ts))
    return out


def main() -> str:
    cv2.setNumThreads(1)
    marker_map = MarkerMap.grid(21, 21, 0.5, 0.2)
    camera = CameraModel.from_fov(640, 480, 90.0)
    apriltag = _apriltag_detector()
    t_start = time.perf_counter()
    try:
        rows = bench_detection(marker_map, camera, apriltag)
        tracking = bench_tracking(marker_map, camera, apriltag)
    finally:
        _release_apriltag(apriltag)
    real = bench_real_recall()
    far = bench_far_tags(marker_map, camera)
    worker = bench_worker(marker_map, camera) if sys.platform.startswith("linux") else None
    render = bench_render(marker_map, camera)
    lines = ["## Vision benchmark (640x480, AprilTag 36h11 0.2 m tags, one thread)", "",
             "| markers in view (median) | frames | ours ms | ours recall | ours corner err px "
             "| AprilTag 3 ms | AprilTag 3 recall | AprilTag 3 corner err px | time ratio ours/AT3 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        at = (f"{r['at_ms']:.2f} | {r['at_recall']:.4f} | {r['at_err']:.3f} | "
              f"{r['ours_ms'] / r['at_ms']:.2f}") if "at_ms" in r else "n/a | n/a | n/a | n/a"
        lines.append(f"| {r['label']} ({r['in_view']:.0f}) | {r['frames']} | {r['ours_ms']:.2f} | "
                     f"{r['ours_recall']:.4f} | {r['ours_err']:.3f} | {at} |")
    lines += ["", "| markers in view | ours ms | ours, former detector settings ms | former / "
              "today | former recall |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['ours_ms']:.2f} | {r['former_ms']:.2f} | "
                     f"{r['former_ms'] / r['ours_ms']:.2f} | {r['former_recall']:.4f} |")
    lines += ["", "ours = MarkerMeasurer.process: detection + refinement + measurement (7) with "
              "covariance; AprilTag 3 = pupil-apriltags detect only (quad_decimate 2). Recall over "
              "markers fully in view with >= 20 px edges; corner error = median distance to the "
              "true corner.", "",
              "| markers in view | ArucoDetector alone ms | detect (Aruco + edge refinement) ms "
              "| measurement (7) ms | ArucoDetector / AprilTag 3 |", "|---|---|---|---|---|"]
    for r in rows:
        share = f"{r['aruco_ms'] / r['at_ms']:.2f}" if "at_ms" in r else "n/a"
        lines.append(f"| {r['label']} | {r['aruco_ms']:.2f} | {r['detect_ms']:.2f} | "
                     f"{r['measure_ms']:.2f} | {share} |")
    lines += _tracking_lines(tracking)
    if worker is not None:
        lines += ["", f"| detection worker CPU per image ({worker['label']} markers, "
                  f"{worker['images']} images) | ms |", "|---|---|",
                  f"| fed one image at a time (the node) | {worker['one_ms']:.2f} |",
                  f"| sent {worker['batch']} at a time, two batches in flight "
                  f"(fiducial_ins run) | {worker['batched_ms']:.2f} |"]
    if real is not None:
        lines += ["", "### Real photographs: AprilTag 3's swarmathon test images", "",
                  "| detector | tags found / AprilTag 3 reference, per photo | total | median "
                  "corner distance px | within 0.5 px | decoded, no reference tag there | "
                  "ms per photo |", "|---|---|---|---|---|---|---|"]
        for r in real:
            per = " ".join(f"{f}/{n}" for f, n in zip(r["found"], r["ref"]))
            lines.append(f"| {r['label']} | {per} | {sum(r['found'])}/{sum(r['ref'])} | "
                         f"{r['err']:.3f} | {100 * r['within']:.0f} % | {r['extra']} | "
                         f"{r['ms']:.1f} |")
        lines += ["", "Three sunlit 799x533 JPEG photographs (NASA Swarmathon, CC BY-SA 2.0) with "
                  "AprilTag 3's own detections from its regression test (AprilRobotics/apriltag, "
                  "test/data), 10-45 px tags, all of id 0 (several cubes per photo): matched by "
                  "id and place; its corners shifted by -0.5 px to the pixel-centre convention "
                  "and reordered to OpenCV's. 'decoded, no reference tag there' counts "
                  "detections that match no reference tag (a tag the reference missed, a second "
                  "decoding of one tag, or a wrong id)."]
    if far is not None:
        lines += _far_lines(far)
    lines += ["", "| render | ms per frame |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in render.items()]
    lines += ["", f"Medians and ratios from one run ({time.perf_counter() - t_start:.0f} s). Each "
              f"frame's time is the fastest of {REPEATS} alternating runs per detector; the "
              "machine may be shared, so absolute times still move by +-20 % between runs and "
              "the ratio is the steadier figure.", "",
              _beat_text(rows)]
    if apriltag is None:
        lines.append("pupil-apriltags is not installed (pip install -e '.[bench]'): no comparison.")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
    sys.stdout.flush()
