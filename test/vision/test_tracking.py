"""Tracking (fiducial_ins_ros/vision/tracking.py): the predictor, the tracked refinement and its
verification (ids never wrong), markers leaving the view, fall-back to a full-frame detection
on fast motion, the keyframe schedule, and results that do not depend on batching."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.vision.packed import pack_frame
from fiducial_ins_ros.sim.render import FloorRenderer, markers_fully_in_view, moving_downward_poses
from fiducial_ins_ros.vision.measurement import MarkerMeasurer, MeasurementConfig
from fiducial_ins_ros.vision.tracking import (CameraPose, MarkerTable, TrackInfo, TrackingConfig,
                                              TrackPrior, TrackScheduler, camera_pose,
                                              predict_pose, predict_quads)

RATE = 30.0
TRACKING = MeasurementConfig(tracking=TrackingConfig(enabled=True, keyframe_interval=10))


def _pose(D_CG: np.ndarray, r_G_CG: np.ndarray, t: float) -> CameraPose:
    """The truth as a CameraPose: x_C = D_CG (x_G - r_G_CG)."""
    return CameraPose(t, D_CG, -D_CG @ r_G_CG)


@pytest.fixture(scope="module")
def sequence(dense_map, camera):
    """40 frames of a 1 m/s pass at 1.35 m (about 17 markers in view), yawing 0.3 rad/s."""
    poses = moving_downward_poses(40, RATE, height=1.35)
    renderer = FloorRenderer(dense_map, camera, seed=21)
    return [(renderer.render(D, r, frame=j), D, r) for j, (D, r) in enumerate(poses)]


def _run_chain(measurer, frames, interval=10):
    """Each frame measured with the scheduler's prior, as the node and the run do."""
    sched = TrackScheduler(TrackingConfig(enabled=True, keyframe_interval=interval))
    reports = []
    for j, (image, _, _) in enumerate(frames):
        i = sched.next_frame()
        assert sched.ready(i)
        prior = sched.prior(i)
        sched.sent(i)
        _, rep = measurer.process(j / RATE, image, prior)
        sched.record(i, rep.track)
        reports.append(rep)
    return reports, sched


def test_the_pose_of_a_frame_and_its_constant_velocity_extrapolation(dense_map, camera,
                                                                     sequence):
    table = MarkerTable(dense_map)
    truth = [_pose(D, r, j / RATE) for j, (_, D, r) in enumerate(sequence[:3])]
    # the camera pose from the true corners of the markers in view is the true pose
    ids, corners = zip(*markers_fully_in_view(dense_map, camera, sequence[0][1], sequence[0][2],
                                              min_edge_px=12.0).items())
    got = camera_pose(camera, table, 0.0, list(ids), np.array(corners))
    assert np.allclose(got.R_CG, truth[0].R_CG, atol=1e-6)
    assert np.allclose(got.t_C, truth[0].t_C, atol=1e-6)
    # from frames 0 and 1 the prediction for frame 2 is close (the pass is nearly uniform);
    # from frame 1 alone it is that pose
    pred, moving = predict_pose((truth[1], truth[0]), truth[2].t)
    assert moving and np.abs(pred.t_C - truth[2].t_C).max() < 2e-3
    still, moving = predict_pose((truth[1],), truth[2].t)
    assert not moving and np.array_equal(still.t_C, truth[1].t_C)
    # a pure constant-velocity motion is extrapolated exactly, at any stamp gap
    a, b = truth[0], CameraPose(0.1, truth[0].R_CG, truth[0].t_C + np.array([0.01, 0.0, 0.0]))
    c, _ = predict_pose((b, a), 0.25)
    assert np.allclose(c.t_C, a.t_C + np.array([0.025, 0.0, 0.0]), atol=1e-12)
    # the corners predicted from the true pose are the true corners of the markers in view
    exact = predict_quads(camera, table, (truth[2],), truth[2].t, 8, 12.0, 75.0, 0.1)
    want = markers_fully_in_view(dense_map, camera, sequence[2][1], sequence[2][2],
                                 min_edge_px=12.0, margin_px=2.0)
    assert set(exact.ids.tolist()) == set(want)
    assert max(np.abs(q - want[int(i)]).max() for i, q in zip(exact.ids, exact.quads)) < 1e-6
    assert np.isnan(exact.uncertainty).all()            # one pose: no velocity, unknown
    # extrapolated from frames 0 and 1: within a pixel, and known to within a code cell
    p = predict_quads(camera, table, (truth[1], truth[0]), truth[2].t, 8, 12.0, 75.0, 0.1)
    common = [(i, q) for i, q in zip(p.ids.tolist(), p.quads) if i in want]
    assert len(common) >= len(want) - 2
    assert max(np.abs(q - want[i]).max() for i, q in common) < 1.0
    assert np.all(p.uncertainty < 0.7 * p.cell_px) and np.all(p.uncertainty >= 0.5)


def test_tracked_frames_find_what_full_frames_find_with_the_same_corners(dense_map, camera,
                                                                       sequence):
    full = MarkerMeasurer(dense_map, camera)
    reports, sched = _run_chain(MarkerMeasurer(dense_map, camera, TRACKING), sequence)
    assert sched.counts["tracked"] >= 28, sched.counts      # of 40: 4 keyframes, 4 after them
    err_t: list = []
    err_f: list = []
    for j, ((image, D, r), rep) in enumerate(zip(sequence, reports)):
        truth = markers_fully_in_view(dense_map, camera, D, r, min_edge_px=20.0)
        got = {m.marker_id: m.corners for m in rep.results}
        assert set(truth) <= set(got), (j, rep.track.mode)
        for mid, c in got.items():                         # no id where that marker is not
            assert mid in truth or mid in markers_fully_in_view(dense_map, camera, D, r,
                                                                min_edge_px=5.0, margin_px=0.0)
        if rep.track.mode == "tracked":
            _, ref = full.process(j / RATE, image)
            want = {m.marker_id: m.corners for m in ref.results}
            common = set(got) & set(want)
            assert len(common) >= len(truth)
            # the same edges fitted from another start: within a fraction of a pixel, and as
            # close to the true corners
            assert max(np.abs(got[i] - want[i]).max() for i in common) < 0.3
            err_t.extend(np.linalg.norm(got[i] - truth[i], axis=1) for i in truth)
            err_f.extend(np.linalg.norm(want[i] - truth[i], axis=1) for i in truth)
            assert all(m.status == "ok" for m in rep.results if m.marker_id in truth)
    assert np.median(err_t) <= 1.1 * np.median(err_f) + 0.005, (np.median(err_t),
                                                                np.median(err_f))


def test_a_wrong_prediction_never_gives_a_wrong_id(dense_map, camera, sequence):
    """The prior moved by exactly one marker spacing (0.5 m): every predicted quad lies on a
    real marker, of another id. The code check rejects all of them, and the frame falls back
    to the full-frame detection (the same result as without tracking)."""
    measurer = MarkerMeasurer(dense_map, camera, TRACKING)
    image, D, r = sequence[5]
    shifted = [_pose(D, r + np.array([0.5, 0.0, 0.0]), k) for k in (5 / RATE, 4 / RATE)]
    pred = measurer._predict(6 / RATE, shifted)
    assert pred.ids.size > 5
    _, ok = measurer.detector.track_many([(image, pred.ids, pred.quads)], 0.7)[0]
    assert not ok.any()
    _, rep = measurer.process(6 / RATE, image, TrackPrior(tuple(shifted)))
    _, ref = MarkerMeasurer(dense_map, camera).process(6 / RATE, image)
    assert rep.track.mode == "fallback"
    assert [m.marker_id for m in rep.results] == [m.marker_id for m in ref.results]
    assert all(np.array_equal(a.corners, b.corners) for a, b in zip(rep.results, ref.results))


def test_a_fast_motion_falls_back_to_a_full_frame(dense_map, camera, sequence):
    """A 12 cm jump between two frames (far more than constant velocity predicts): too
    uncertain or not verified, the frame is detected in full."""
    measurer = MarkerMeasurer(dense_map, camera, TRACKING)
    image, D, r = sequence[10]
    p1 = _pose(D, r - np.array([0.12, 0.0, 0.0]), 9 / RATE)
    p2 = _pose(D, r - np.array([0.16, 0.0, 0.0]), 8 / RATE)
    _, rep = measurer.process(10 / RATE, image, TrackPrior((p1, p2)))
    _, ref = MarkerMeasurer(dense_map, camera).process(10 / RATE, image)
    assert rep.track.mode == "fallback"
    assert [m.marker_id for m in rep.results] == [m.marker_id for m in ref.results]
    # a motion predicted exactly but so fast (6 m/s) that a constant velocity is not trusted
    # to within the fine search window: the uncertainty alone sends it to the full frame
    q1 = _pose(D, r - np.array([0.2, 0.0, 0.0]), 9 / RATE)
    q2 = _pose(D, r - np.array([0.4, 0.0, 0.0]), 8 / RATE)
    pred = measurer._predict(10 / RATE, (q1, q2))
    assert (pred.required & (pred.uncertainty > 0.7 * pred.cell_px)).any()
    _, rep = measurer.process(10 / RATE, image, TrackPrior((q1, q2)))
    assert rep.track.mode == "fallback"


def test_the_frame_after_a_keyframe_is_found_by_searching_not_a_full_frame(dense_map, camera,
                                                                           sequence):
    """Without a velocity (one pose in the prior) the constant-position prediction is a frame's
    motion off, 1.3 code cells at this speed, beyond the refinement's window: the search
    (TrackingConfig.search_cells) finds the markers first. Every frame but the keyframes is
    tracked, the frames after a keyframe with the full frame's markers within a fraction of a
    pixel; without the search those frames fall back as before."""
    full = MarkerMeasurer(dense_map, camera)
    reports, sched = _run_chain(MarkerMeasurer(dense_map, camera, TRACKING), sequence)
    assert sched.counts == {"keyframe": 4, "tracked": 36, "fallback": 0}, sched.counts
    for j in (1, 11, 21, 31):
        image, D, r = sequence[j]
        truth = markers_fully_in_view(dense_map, camera, D, r, min_edge_px=20.0)
        got = {m.marker_id: m.corners for m in reports[j].results}
        _, ref = full.process(j / RATE, image)
        want = {m.marker_id: m.corners for m in ref.results}
        assert set(truth) <= set(got) <= set(want), j
        assert max(np.abs(got[i] - want[i]).max() for i in got) < 0.3
        assert max(np.abs(got[i] - truth[i]).max() for i in truth) < 0.5
    no_search = MeasurementConfig(tracking=TrackingConfig(enabled=True, keyframe_interval=10,
                                                          search_cells=0.0))
    prior = TrackPrior((reports[0].track.pose,))
    _, rep = MarkerMeasurer(dense_map, camera, no_search).process(1 / RATE, sequence[1][0], prior)
    assert rep.track.mode == "fallback"
    # with a velocity there is no search: the same numbers with and without it
    prior = TrackPrior((reports[2].track.pose, reports[1].track.pose))
    a = pack_frame(*MarkerMeasurer(dense_map, camera, TRACKING).process(3 / RATE,
                                                                        sequence[3][0], prior))
    b = pack_frame(*MarkerMeasurer(dense_map, camera, no_search).process(3 / RATE,
                                                                         sequence[3][0], prior))
    assert a.track.mode == b.track.mode == "tracked"
    assert a.ids == b.ids and np.array_equal(a.sol, b.sol, equal_nan=True)


def test_the_search_finds_a_marker_shifted_from_its_prediction(dense_map, camera, sequence):
    """MarkerDetector.search_shift: the true quads moved by a few pixels are found back to a
    fraction of a pixel, with a clear correlation; a region leaving the image is not searched;
    from a pose one marker spacing off the frame falls back (whatever the search matched, no
    refined quad passes the code check) and reports the full frame's ids: never a wrong id."""
    measurer = MarkerMeasurer(dense_map, camera, TRACKING)
    image, D, r = sequence[4]
    exact = measurer._predict(4 / RATE, (_pose(D, r, 4 / RATE),))
    inside = np.flatnonzero(exact.required)
    assert inside.size >= 5
    for shift in (np.array([4.0, -2.5]), np.array([-7.0, 6.0])):
        n_found = 0
        for k in inside:
            found = measurer.detector.search_shift(image, int(exact.ids[k]),
                                                   exact.quads[k] - shift, 3.0)
            if found is None:
                # the searched region (the quiet zone and 3 cells) leaves the image
                margin = 4.0 * exact.cell_px[k]
                lo, hi = exact.quads[k].min(0) - shift, exact.quads[k].max(0) - shift
                assert (lo < margin + 3).any() or (hi > np.array([640, 480]) - margin - 3).any()
                continue
            n_found += 1
            assert np.abs(found[0] - shift).max() < 0.5, (k, found, shift)
            assert found[1] > 0.6
        assert n_found >= inside.size - 3 and n_found >= 3
    edge = np.array([[-3.0, 10.0], [30.0, 10.0], [30.0, 43.0], [-3.0, 43.0]])
    assert measurer.detector.search_shift(image, int(exact.ids[0]), edge, 3.0) is None
    image, D, r = sequence[5]
    wrong = TrackPrior((_pose(D, r + np.array([0.5, 0.0, 0.0]), 5 / RATE),))
    _, rep = measurer.process(6 / RATE, image, wrong)
    _, ref = MarkerMeasurer(dense_map, camera).process(6 / RATE, image)
    assert rep.track.mode == "fallback"
    assert [m.marker_id for m in rep.results] == [m.marker_id for m in ref.results]


def test_a_marker_leaving_the_view_is_dropped_without_a_fall_back(dense_map, camera):
    """A pass along x: markers leave at one side of the image. Tracked frames keep tracking
    (a marker near the edge is no longer required) and never report one out of view."""
    poses = moving_downward_poses(20, RATE, height=0.9, speed=1.0, yaw_rate=0.0)
    renderer = FloorRenderer(dense_map, camera, seed=3)
    frames = [(renderer.render(D, r, frame=j), D, r) for j, (D, r) in enumerate(poses)]
    reports, sched = _run_chain(MarkerMeasurer(dense_map, camera, TRACKING), frames, interval=20)
    seen = [set(m.marker_id for m in rep.results) for rep in reports]
    left = set().union(*seen[:5]) - set().union(*seen[-5:])
    assert left, "no marker left the view"
    assert sched.counts["tracked"] >= 17, sched.counts      # only frame 1 falls back
    for (_, D, r), ids in zip(frames, seen):
        assert ids <= set(markers_fully_in_view(dense_map, camera, D, r, min_edge_px=5.0,
                                                margin_px=0.0))


def test_tracking_off_is_the_full_frame_detection_and_batches_do_not_change_results(
        dense_map, camera, sequence):
    plain = MarkerMeasurer(dense_map, camera)
    off = MarkerMeasurer(dense_map, camera, MeasurementConfig())
    image = sequence[3][0]
    a = pack_frame(*plain.process(0.1, image))
    b = pack_frame(*off.process(0.1, image, None))
    assert a.ids == b.ids and np.array_equal(a.sol, b.sol, equal_nan=True) and b.track is None
    # a batch of keyframes, tracked frames and a fall-back equals each frame alone
    measurer = MarkerMeasurer(dense_map, camera, TRACKING)
    reports, _ = _run_chain(measurer, sequence[:6])
    priors = [TrackPrior(())] + [TrackPrior((r.track.pose,) if k == 0 else
                                            (r.track.pose, reports[k - 1].track.pose))
                                 for k, r in enumerate(reports[:5])]
    items = [(j / RATE, f[0]) for j, f in enumerate(sequence[:6])]
    batch = [pack_frame(*fr) for fr in measurer.process_many(items, priors)]
    for (t, image), prior, p in zip(items, priors, batch):
        one = pack_frame(*measurer.process(t, image, prior))
        assert one.ids == p.ids and one.status == p.status
        assert np.array_equal(one.sol, p.sol, equal_nan=True)
        assert one.track.mode == p.track.mode
    assert {p.track.mode for p in batch} >= {"keyframe", "tracked"}


def test_the_keyframe_schedule_and_forced_keyframes():
    sched = TrackScheduler(TrackingConfig(enabled=True, keyframe_interval=4))
    pose = CameraPose(0.0, np.eye(3), np.array([0.0, 0.0, 1.0]))
    assert [sched.depends_on(i) for i in range(6)] == [None, 0, 1, 2, None, 4]
    for i in range(3):
        assert sched.next_frame() == i
    assert sched.prior(0) == TrackPrior(())
    assert not sched.ready(1)
    sched.record(0, TrackInfo(pose, (7,), "keyframe"))
    assert sched.ready(1) and sched.prior(1) == TrackPrior((pose,), (7,))
    sched.sent(1)
    sched.record(1, None)                       # an error: the next frame starts afresh
    assert sched.prior(2) == TrackPrior(())
    sched.record(2, TrackInfo(None, (), "fallback"))
    assert sched.prior(3) == TrackPrior(())     # no pose: forced keyframe
    # results recorded out of order (chains in parallel) are kept until used, then dropped
    for i in range(3, 12):
        sched.next_frame()
    for i in (9, 8, 5, 4, 6):
        sched.record(i, TrackInfo(pose, (), "tracked"))
    assert sched.ready(9) and sched.ready(10) and sched.ready(5) and sched.ready(6)
    assert len(sched.prior(6).poses) == 2 and len(sched.prior(10).poses) == 2
    # a keyframe sent while the chain before it still runs leaves that chain's results
    sched.sent(8)
    assert sched.ready(7) and sched.ready(9) and len(sched.prior(10).poses) == 2
    for i in (2, 3, 5, 6, 7, 9, 10, 11):
        sched.sent(i)
    assert not sched._info                      # nothing left behind
    two = TrackScheduler(TrackingConfig(enabled=True, keyframe_interval=2))
    two.record(0, TrackInfo(pose, (), "keyframe"))
    two.sent(0)
    assert two.ready(1)
    two.sent(1)
    assert not two._info
    off = TrackScheduler(TrackingConfig(enabled=False))
    assert off.prior(5) is None and off.depends_on(5) is None and off.ready(5)


def test_predicted_quads_are_every_marker_in_view_facing_the_camera(dense_map, camera, sequence):
    """predict_quads' screening (every mapped marker's centre per coordinate row, the facing
    test through the map's normals) keeps exactly the markers a direct per-marker check of
    their projected corners keeps: all in front, all 2 px inside the image, the shortest edge
    at least min_edge_px, the normal within max_view_angle_deg of the line of sight."""
    table = MarkerTable(dense_map)
    w, h = camera.width, camera.height
    cos_max = np.cos(np.radians(75.0))
    for j, (_, D, r) in enumerate(sequence[::5]):
        for tilt in (0.0, 0.6):                   # straight down, and oblique views
            c, s = np.cos(tilt), np.sin(tilt)
            D_t = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ D
            pose = _pose(D_t, r, 0.1 * j)
            pred = predict_quads(camera, table, (pose,), 0.1 * j, 8, 12.0, 75.0, 0.1)
            want, quads = [], []
            for k, i in enumerate(table.ids):
                p = table.corners_G[k] @ pose.R_CG.T + pose.t_C
                if (p[:, 2] <= 1e-3).any():
                    continue
                uv = camera.project(p)
                edges = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1)
                centre = table.centres_G[k] @ pose.R_CG.T + pose.t_C
                facing = -(pose.R_CG @ table.normals_G[k]) @ centre >= \
                    cos_max * np.linalg.norm(centre)
                if (facing and edges.min() >= 12.0 and (uv >= 1.5).all()
                        and (uv[:, 0] <= w - 2.5).all() and (uv[:, 1] <= h - 2.5).all()):
                    want.append(int(i))
                    quads.append(uv)
            assert pred.ids.tolist() == want
            assert len(want) > 0
            np.testing.assert_allclose(pred.quads, np.array(quads).reshape(-1, 4, 2),
                                       atol=1e-9)
