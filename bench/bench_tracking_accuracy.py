"""Tracking accuracy of one tree against the truth, for comparing trees whose numerics differ
(track9c). Run with ``PYTHONPATH`` set to the tree:

* ``python bench/bench_tracking_accuracy.py`` prints one JSON line per set: bench_tracking's
  three sequences (with their own chains of priors, keyframe every 20), test_tracking's
  sequence (40 frames at 1.35 m, keyframe every 10), test/vision's 60 ``rendered_frames`` and
  bench_vision's 3 x 100 detection frames (the last two full frame): frames by mode, recall
  (markers fully in view, >= 20 px edges), wrong ids (a reported id whose corners are a median
  3 px from that id's true corners), the median corner error, the r_C error against the truth
  and its NEES with the renders' corner noise (sigma_px 0.045, sigma_edge_px 1.43), and a
  digest of every r_C and corner (the same on a second run: deterministic);
* ``... --dump FILE`` writes bench_tracking's 300 frames (ids, statuses, corners, mode, unseen,
  camera pose, solution rows) with the default config; ``... --compare A B`` compares two
  dumps: frames whose ids, statuses, corners, modes and camera poses are bit-identical, and
  the per-marker r_C difference in sigma (Mahalanobis with A's R_C) and R_C's relative one.
"""
import pickle
import sys, json, hashlib
import numpy as np, cv2
cv2.setNumThreads(1)
from fiducial_ins_ros.sim.render import (FloorRenderer, moving_downward_poses, markers_fully_in_view,
                                         true_corners_px, random_downward_poses)
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig
from fiducial_ins_ros.vision.tracking import TrackingConfig, TrackScheduler
mm = MarkerMap.grid(21, 21, 0.5, 0.2); cam = CameraModel.from_fov(640, 480, 90.0)
REND = dict(sigma_px=0.045, sigma_edge_px=1.43)
def stats(name, frames, interval):
    cfg = MeasurementConfig(**REND, tracking=TrackingConfig(enabled=interval > 1, keyframe_interval=max(interval, 2)))
    meas = MarkerMeasurer(mm, cam, cfg)
    sched = TrackScheduler(cfg.tracking)
    modes = {}; hits = ntruth = wrong = 0; cerr = []; rerr = []; nees = []
    h = hashlib.sha1()
    for j, (image, D, r) in enumerate(frames):
        if interval > 1:
            i = sched.next_frame(); prior = sched.prior(i); sched.sent(i)
        else:
            prior = None
        _, rep = meas.process(j / 30.0, image, prior)
        if interval > 1:
            sched.record(i, rep.track); modes[rep.track.mode] = modes.get(rep.track.mode, 0) + 1
        truth = markers_fully_in_view(mm, cam, D, r, min_edge_px=20.0)
        ntruth += len(truth)
        ok = [m for m in rep.results if m.status == "ok"]
        ids = np.array([m.marker_id for m in ok], int)
        found = {m.marker_id: m for m in ok}
        hits += sum(1 for k in truth if k in found)
        if len(ids):
            tid, tuv, trc = true_corners_px(mm, cam, D, r, ids)
            for k, m in enumerate(ok):
                e = np.linalg.norm(m.corners - tuv[k], axis=1)
                if np.median(e) > 3.0:
                    wrong += 1; continue
                cerr.extend(e)
                d = m.r_C_iC - trc[k]
                rerr.append(np.linalg.norm(d)); nees.append(float(d @ np.linalg.solve(m.R_C, d)))
                h.update(m.r_C_iC.tobytes()); h.update(m.corners.tobytes())
    nees = np.array(nees)
    return dict(set=name, modes=modes, recall=round(hits / max(ntruth, 1), 4), wrong=wrong,
                n=len(rerr), corner_med_px=float(np.median(cerr)), rC_med_mm=1e3 * float(np.median(rerr)),
                rC_rms_mm=1e3 * float(np.sqrt(np.mean(np.square(rerr)))),
                nees_mean=float(nees.mean()), nees_med=float(np.median(nees)), hash=h.hexdigest()[:10])


def _sets() -> list:
    out = []
    ren = FloorRenderer(mm, cam, seed=21)
    for h in (0.8, 1.35, 2.15):
        fr = [(ren.render(D, r, frame=j), D, r)
              for j, (D, r) in enumerate(moving_downward_poses(100, 30.0, height=h))]
        out.append(stats(f"bench_tracking h={h}", fr, 20))
    fr = [(ren.render(D, r, frame=j), D, r)
          for j, (D, r) in enumerate(moving_downward_poses(40, 30.0, height=1.35))]
    out.append(stats("test_tracking sequence", fr, 10))
    ren11 = FloorRenderer(mm, cam, seed=11)
    fr = [(ren11.render(D, r), D, r) for D, r in random_downward_poses(60, seed=5)]
    out.append(stats("test/vision rendered_frames (full)", fr, 1))
    for k, h in enumerate((0.8, 1.35, 2.15)):
        fr = [(ren.render(D, r), D, r) for D, r in random_downward_poses(
            100, seed=100 + k, height=(0.9 * h, 1.1 * h), xy_half_range=2.0, tilt_sigma_rad=0.1)]
        out.append(stats(f"bench_vision detection h={h} (full)", fr, 1))
    return out


def dump(path: str) -> None:
    cfg = MeasurementConfig(tracking=TrackingConfig(enabled=True, keyframe_interval=20))
    trk, ren, out = MarkerMeasurer(mm, cam, cfg), FloorRenderer(mm, cam, seed=21), []
    for h in (0.8, 1.35, 2.15):
        sched = TrackScheduler(cfg.tracking)
        for j, (D, r) in enumerate(moving_downward_poses(100, 30.0, height=h)):
            i = sched.next_frame()
            prior = sched.prior(i)
            sched.sent(i)
            p = trk.process_many_packed([(j / 30, ren.render(D, r, frame=j))], [prior])[0]
            sched.record(i, p.track)
            ps = p.track.pose
            out.append((p.ids, p.status, p.corners, p.track.mode, p.track.unseen,
                        None if ps is None else (ps.R_CG, ps.t_C), p.sol.copy()))
    with open(path, "wb") as f:
        pickle.dump(out, f)


def compare(path_a: str, path_b: str) -> None:
    from fiducial_ins_ros.vision.packed import SOL
    with open(path_a, "rb") as f:
        a = pickle.load(f)
    with open(path_b, "rb") as f:
        b = pickle.load(f)
    same, m, rel = 0, [], []
    for x, y in zip(a, b):
        same += x[0] == y[0] and x[1] == y[1] and np.array_equal(x[2], y[2]) \
            and x[3:5] == y[3:5] and (x[5] is None) == (y[5] is None) \
            and (x[5] is None or all(np.array_equal(u, v) for u, v in zip(x[5], y[5])))
        ok = [k for k, s in enumerate(x[1]) if s == "ok"]
        if not ok or x[1] != y[1]:
            continue
        Rx = x[6][ok][:, SOL["R_C"]].reshape(-1, 3, 3)
        Ry = y[6][ok][:, SOL["R_C"]].reshape(-1, 3, 3)
        d = y[6][ok][:, SOL["r_C"]] - x[6][ok][:, SOL["r_C"]]
        m.extend(np.sqrt(np.einsum("ni,nij,nj->n", d, np.linalg.inv(Rx), d)))
        rel.extend(np.abs(Ry - Rx).max((1, 2)) / np.abs(Rx).max((1, 2)))
    m, rel = np.array(m), np.array(rel)
    print(f"frames bit-identical (ids, statuses, corners, modes, unseen, camera poses): {same} "
          f"of {len(a)}; {m.size} markers: r_C difference in sigma median {np.median(m):.1e} "
          f"p99 {np.percentile(m, 99):.1e} max {m.max():.1e}; R_C relative median "
          f"{np.median(rel):.1e} p99 {np.percentile(rel, 99):.1e} max {rel.max():.1e}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--dump"]:
        dump(sys.argv[2])
    elif sys.argv[1:2] == ["--compare"]:
        compare(sys.argv[2], sys.argv[3])
    else:
        for o in _sets():
            print(json.dumps(o))
