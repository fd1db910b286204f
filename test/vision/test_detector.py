"""Detection on rendered frames against the true corners: recall, corner error, bias, bad input."""
from __future__ import annotations

import contextlib

import numpy as np
import pytest

from fiducial_ins_ros.errors import InputRejected
from fiducial_ins_ros.sim.render import (FloorRenderer, markers_fully_in_view, radial_corner_errors,
                                         random_downward_poses, realistic_frames,
                                         true_corners_px)
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.detector import Detections, MarkerDetector
from fiducial_ins_ros.vision.markers import MarkerMap


def _score(detector, frames, marker_map, camera):
    n_truth = n_found = 0
    errors = []
    for image, D_CG, r in frames:
        truth = markers_fully_in_view(marker_map, camera, D_CG, r, min_edge_px=20.0)
        det = detector.detect(image)
        got = {int(i): c for i, c in zip(det.ids, det.corners)}
        n_truth += len(truth)
        for mid, corners in truth.items():
            if mid in got:
                n_found += 1
                errors.append(got[mid] - corners)
    return n_truth, n_found, np.array(errors).reshape(-1, 2)


def test_recall_and_corner_error(dense_map, camera, rendered_frames):
    n_truth, n_found, err = _score(MarkerDetector(dense_map, camera), rendered_frames,
                                   dense_map, camera)
    assert n_truth > 1000
    recall = n_found / n_truth
    dist = np.linalg.norm(err, axis=1)
    print(f"recall {recall:.4f} of {n_truth}; corner error median {np.median(dist):.3f} px, "
          f"p95 {np.percentile(dist, 95):.3f} px, mean {err.mean(0)} px")
    assert recall >= 0.99
    assert np.median(dist) <= 0.3
    assert np.all(np.abs(err.mean(0)) < 0.02)      # no systematic corner bias


def _radial_errors(detector, frames, marker_map, camera):
    """Signed radial corner errors (positive = detected marker larger) over the frames."""
    found, true = [], []
    for image, D_CG, r in frames:
        truth = markers_fully_in_view(marker_map, camera, D_CG, r, min_edge_px=20.0)
        det = detector.detect(image)
        got = {int(i): c for i, c in zip(det.ids, det.corners)}
        found += [got[m] for m in truth if m in got]
        true += [c for m, c in truth.items() if m in got]
    return radial_corner_errors(np.array(found), np.array(true))


def test_no_radial_corner_bias(dense_map, camera, rendered_frames):
    """Corners must not sit systematically outward or inward: that is a scale error of every
    marker (0.024 px outward on a 64 px marker was 0.14 % of the range, 1.4 mm at 1 m). The
    mean over the corners would hide it (it cancels between opposite corners); the signed
    radial component does not. Standard error here about 0.0008 px; the renderer's old
    box-filtered texture levels gave +0.021 px."""
    rad = _radial_errors(MarkerDetector(dense_map, camera), rendered_frames, dense_map, camera)
    se = rad.std() / np.sqrt(rad.size)
    print(f"radial corner error mean {rad.mean():+.4f} px (se {se:.4f}) over {rad.size} corners")
    assert rad.size > 4000
    assert abs(rad.mean()) < 0.006


def test_distorted_camera_detection():
    """plumb_bob and equidistant: lines are fitted in undistorted pixels, corners distorted back."""
    mm = MarkerMap.grid(11, 11, 0.5, 0.2)
    for cam in (CameraModel.from_fov(D=[-0.25, 0.07, 0.001, -0.0005, 0.0]),
                CameraModel.from_fov(D=[0.05, -0.02, 0.003, -0.001], distortion_model="equidistant")):
        renderer = FloorRenderer(mm, cam, seed=2)
        frames = [(renderer.render(D, r), D, r) for D, r in
                  random_downward_poses(12, seed=3, height=(0.8, 2.5), xy_half_range=1.0)]
        n_truth, n_found, err = _score(MarkerDetector(mm, cam), frames, mm, cam)
        assert n_truth > 50
        assert n_found / n_truth >= 0.98, cam.distortion_model
        assert np.median(np.linalg.norm(err, axis=1)) <= 0.3, cam.distortion_model


def test_unmapped_ids_are_ignored_and_counted(dense_map, camera, rendered_frames):
    half = MarkerMap(dense_map.dictionary, dense_map.default_size,
                     {i: m for i, m in dense_map.markers.items() if i % 2 == 0})
    image = rendered_frames[0][0]
    full = MarkerDetector(dense_map, camera).detect(image)
    det = MarkerDetector(half, camera).detect(image)
    assert set(det.ids.tolist()) == {i for i in full.ids.tolist() if i % 2 == 0}
    assert sorted(det.unmapped_ids) == sorted(i for i in full.ids.tolist() if i % 2 == 1)
    assert len(det.unmapped_ids) > 0


def test_duplicate_ids_reported():
    d = Detections(np.array([3, 5, 3]), np.zeros((3, 4, 2)), np.ones(3, bool))
    assert d.duplicate_ids == (3,)


@pytest.mark.parametrize("image", [np.zeros((480, 640), np.float32), np.zeros((480, 640, 3), np.uint8),
                                   np.zeros((0, 0), np.uint8), "not an image", np.zeros(5, np.uint8)])
def test_bad_images_are_rejected_clearly(dense_map, camera, image):
    with pytest.raises(InputRejected):
        MarkerDetector(dense_map, camera).detect(image)


def test_blank_image_has_no_detections(dense_map, camera):
    det = MarkerDetector(dense_map, camera).detect(np.full((480, 640), 128, np.uint8))
    assert len(det) == 0 and det.corners.shape == (0, 4, 2)


def test_close_up_markers_refined_when_the_contour_is_inside_the_edge():
    """Close up, a code cell (16-25 px) is wider than the 15 px adaptive-threshold window: the
    black border thresholds as a ring and ArucoDetector may return the ring's inner boundary,
    up to about half a cell inside the true edge. The coarse outward search must still find the
    edge (before it, 11 of these 50 markers kept 12 px corner errors, unrefined)."""
    mm = MarkerMap.grid(5, 5, 0.5, 0.2)
    cam = CameraModel.from_fov()
    renderer = FloorRenderer(mm, cam, seed=4)
    detector = MarkerDetector(mm, cam)
    worst, n = [], 0
    for D, r in random_downward_poses(30, seed=7, height=(0.3, 0.6), xy_half_range=0.6,
                                      tilt_sigma_rad=0.15):
        truth = markers_fully_in_view(mm, cam, D, r)
        det = detector.detect(renderer.render(D, r))
        got = {int(i): (c, ok) for i, c, ok in zip(det.ids, det.corners, det.refined)}
        for mid, corners in truth.items():
            n += 1
            assert mid in got
            c, ok = got[mid]
            assert ok, mid
            worst.append(np.linalg.norm(c - corners, axis=1).max())
    print(f"close-up: {n} markers, worst-corner error median {np.median(worst):.3f} px, "
          f"max {np.max(worst):.3f} px")
    assert n >= 40
    assert np.max(worst) < 0.5


def _wrong_ids(marker_map, camera, det, D_CG, r_G_CG) -> int:
    """Detections whose id is not the marker at their place: corners over 3 px from that id's
    true projected corners (markers partly out of view included)."""
    ids, uv, _ = true_corners_px(marker_map, camera, D_CG, r_G_CG, det.ids)
    err = np.linalg.norm(det.corners - uv, axis=2).max(axis=1)
    return int(np.sum(~(err < 3.0)))


def test_realistic_frames_small_markers_recall():
    """CameraRealism.realistic() frames with 20-40 px markers (blur, motion over 5-20 ms,
    uneven light and shadows, lens distortion, JPEG), detected with each run's distorted
    camera: >= 98 % of the markers fully in view found, no wrong id. The former settings
    (one 15 px threshold window, min_perimeter_rate 0.08, error correction 0.6) found 95.2 %
    here (see the commit that changed them)."""
    mm = MarkerMap.grid(21, 21, 0.5, 0.2)
    frames = realistic_frames(mm, CameraModel.from_fov(), n_runs=8, per_run=6)
    n_truth = n_found = wrong = 0
    for renderer, image, D, r in frames:
        truth = markers_fully_in_view(mm, renderer.camera, D, r, min_edge_px=20.0)
        det = MarkerDetector(mm, renderer.camera).detect(image)
        n_truth += len(truth)
        n_found += len(set(truth) & set(det.ids.tolist()))
        wrong += _wrong_ids(mm, renderer.camera, det, D, r)
    print(f"realistic frames: recall {n_found / n_truth:.4f} ({n_found} of {n_truth}), "
          f"{wrong} wrong ids")
    assert n_truth >= 1000
    assert n_found / n_truth >= 0.98
    assert wrong == 0


@pytest.fixture(scope="module")
def far_frames():
    """CameraRealism.realistic() frames of far, small tags: 10-16 px edges in the image centre
    (1.25-2 px code cells; the real photographs' missed tags had 10-13 px), 8 runs of 3."""
    mm = MarkerMap.grid(21, 21, 0.5, 0.2)
    return mm, realistic_frames(mm, CameraModel.from_fov(), n_runs=8, per_run=3,
                                edge_px=(10.0, 16.0))


def _far_scores(mm, frames, apriltag=None):
    """Over the markers fully in view with >= 12 px edges: (truth, found, wrong ids, and when
    ``apriltag`` (a pupil_apriltags.Detector) is given: AprilTag 3's, ours among them)."""
    n_truth = n_found = wrong = n_at = n_both = 0
    for renderer, image, D, r in frames:
        truth = set(markers_fully_in_view(mm, renderer.camera, D, r, min_edge_px=12.0))
        det = MarkerDetector(mm, renderer.camera).detect(image)
        got = set(det.ids.tolist())
        n_truth += len(truth)
        n_found += len(truth & got)
        wrong += _wrong_ids(mm, renderer.camera, det, D, r)
        if apriltag is not None:
            theirs = {int(d.tag_id) for d in apriltag.detect(image)} & truth
            n_at += len(theirs)
            n_both += len(theirs & got)
    return n_truth, n_found, wrong, n_at, n_both


@contextlib.contextmanager
def _apriltag3():
    """pupil-apriltags at the reference's settings (quad_decimate 1, no edge refinement; the
    test skips without it). It frees its families before the detector at collection (a
    segfault at exit now and then): they are detached first, as bench_vision does."""
    pupil = pytest.importorskip("pupil_apriltags")
    at = pupil.Detector(families="tag36h11", nthreads=1, quad_decimate=1.0, refine_edges=False)
    try:
        yield at
    finally:
        at.libc.apriltag_detector_clear_families(at.tag_detector_ptr)


def test_far_small_tags_recall(far_frames):
    """Issue 13's misses on rendered data: the realistic camera (blur, motion, uneven light,
    lens, JPEG) at 4-6.4 m, where ArucoDetector finds the contour of a small tag but cannot
    decode its 1.3-2 px cells from the contour's integer corners. The second pass
    (DetectorConfig.redecode_*: those contours edge-refined and their cells read through the
    refined corners), with the small-quad finder's contours (DetectorConfig.small_quad_*:
    a min/max threshold closes the black square where ArucoDetector's mean threshold does
    not) must find >= 71 % of the markers with >= 12 px edges, with no wrong id.
    Measured: 71.9 % (1674 of 2327), 0 wrong; without the finder 69.8 % (1625), without the
    second pass 48.6 % (1131)."""
    mm, frames = far_frames
    n_truth, n_found, wrong, _, _ = _far_scores(mm, frames)
    print(f"far small tags: recall {n_found / n_truth:.4f} ({n_found} of {n_truth}), "
          f"{wrong} wrong ids")
    assert n_truth >= 2000
    assert n_found / n_truth >= 0.71
    assert wrong == 0


def test_far_small_tags_found_against_apriltag3(far_frames):
    """The real photographs' measure on the same renders: of the tags AprilTag 3 finds
    (pupil-apriltags at the reference's settings: quad_decimate 1, no edge refinement), ours
    must find >= 96.5 %. Measured: 97.1 % (1014 of 1044); without the small-quad finder
    96.3 % (1005), without the second pass 78.6 % (821), which is how the photographs' 3
    misses in 47 show on renders."""
    mm, frames = far_frames
    with _apriltag3() as at:
        _, _, wrong, n_at, n_both = _far_scores(mm, frames, at)
    print(f"far small tags: ours found {n_both} of AprilTag 3's {n_at} "
          f"({n_both / n_at:.4f}), {wrong} wrong ids")
    assert n_at >= 800
    assert n_both / n_at >= 0.965
    assert wrong == 0


def test_far_small_tags_corners_nearer_the_truth_than_apriltag3s(far_frames):
    """Whose is the 0.33 px median between our corners and AprilTag 3's on the real
    photographs (test_real_data.py)? On the far renders, where the truth is known, for the
    tags both find: ours are a median <= 0.2 px from the true corners, AprilTag 3's (at the
    reference's settings, without its edge refinement) over 1.5x as far, and the distance
    between the two is mostly AprilTag 3's own error (within 25 % of it). Measured over 1157
    tags: ours 0.158 px, AprilTag 3 0.301 px, ours to AprilTag 3 0.280 px (a first run with
    fewer tags: 99 %, 85 % and 86 % of the corners within 0.5 px; 69 % between the two on
    the photographs)."""
    from fiducial_ins_ros.vision.reference import apriltag_corners_to_opencv

    mm, frames = far_frames
    e_ours, e_at, e_between = [], [], []
    with _apriltag3() as at:
        for renderer, image, D, r in frames:
            truth = markers_fully_in_view(mm, renderer.camera, D, r, min_edge_px=10.0)
            det = MarkerDetector(mm, renderer.camera).detect(image)
            ours = {int(i): c for i, c in zip(det.ids, det.corners)}
            theirs = {int(d.tag_id): apriltag_corners_to_opencv(d.corners)
                      for d in at.detect(image)}
            for mid in set(ours) & set(theirs) & set(truth):
                e_ours.append(np.linalg.norm(ours[mid] - truth[mid], axis=1))
                e_at.append(np.linalg.norm(theirs[mid] - truth[mid], axis=1))
                e_between.append(np.linalg.norm(ours[mid] - theirs[mid], axis=1))
    m_ours, m_at, m_between = (float(np.median(np.concatenate(e)))
                               for e in (e_ours, e_at, e_between))
    print(f"far small tags, {len(e_ours)} found by both: corners to the truth: ours median "
          f"{m_ours:.3f} px, AprilTag 3 {m_at:.3f} px; ours to AprilTag 3 {m_between:.3f} px")
    assert len(e_ours) >= 500
    assert m_ours <= 0.2
    assert m_at >= 1.5 * m_ours
    assert abs(m_between - m_at) <= 0.25 * m_at


def test_unique_quads_matches_the_pairwise_rule():
    """_unique_quads (close pairs from a k-d tree) keeps exactly the quads the all-pairs rule
    keeps: a quad is dropped when its centre is within the distance of an earlier kept one's
    and all its corners are, in some rolled order. Clusters of near copies (rolled, shifted
    by less and by more than the distance) among scattered quads."""
    from fiducial_ins_ros.vision.detector import _ROLLS, _unique_quads

    def pairwise(quads, r):
        keep = np.ones(len(quads), bool)
        for a in range(len(quads)):
            if not keep[a]:
                continue
            for b in range(a + 1, len(quads)):
                if np.sum((quads[a].mean(0) - quads[b].mean(0)) ** 2) < r * r and \
                        np.abs(quads[b][_ROLLS] - quads[a]).max((1, 2)).min() < r:
                    keep[b] = False
        return quads[keep]

    rng = np.random.default_rng(3)
    square = np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 12.0], [0.0, 12.0]])
    quads = []
    for c in rng.uniform(0, 200, (40, 2)):
        for _ in range(rng.integers(1, 5)):
            q = np.roll(square + c, rng.integers(0, 4), axis=0)
            quads.append(q + rng.normal(0.0, 0.8, (4, 2)))
    quads = np.array(quads)[rng.permutation(len(quads))]
    kept = _unique_quads(quads, 1.5)
    expected = pairwise(quads, 1.5)
    assert 40 <= len(kept) < len(quads)
    np.testing.assert_array_equal(kept, expected)


def test_inside_any_matches_every_pair_tested():
    """_inside_any (only the pairs whose point is in the quad's bounding box tested) gives what
    testing each point against every quad gives: points inside, on an edge, on a corner and
    outside of quads of both windings, near and far."""
    from fiducial_ins_ros.vision.detector import _NEXT, _inside_any

    def every_pair(points, quads):
        out = np.zeros(len(points), bool)
        for k, p in enumerate(points):
            for q in quads:
                d = q[_NEXT] - q
                cross = d[:, 0] * (p[1] - q[:, 1]) - d[:, 1] * (p[0] - q[:, 0])
                out[k] |= bool((cross >= 0).all() or (cross <= 0).all())
        return out

    rng = np.random.default_rng(5)
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    quads = np.array([square[::1 - 2 * int(rng.integers(0, 2))] + c
                      + rng.normal(0.0, 1.0, (4, 2)) for c in rng.uniform(0, 200, (30, 2))])
    points = np.concatenate((rng.uniform(-10, 210, (400, 2)), quads[:, 0],
                             0.5 * (quads[:, 0] + quads[:, 1]), quads.mean(1)))
    got = _inside_any(points, quads)
    expected = every_pair(points, quads)
    assert 60 < expected.sum() < len(points)
    np.testing.assert_array_equal(got, expected)
    assert not _inside_any(points, np.zeros((0, 4, 2))).any()
    assert _inside_any(np.zeros((0, 2)), quads).shape == (0,)


def test_merge_coincident_matches_the_per_id_rule():
    """_merge_coincident (all same-id pairs at once) keeps what the rule applied id by id keeps:
    copies in priority order (refined first, then as given), each kept copy dropping the later
    ones close to it (centres within a quarter of the edge, or all corners within
    max_corner_px), a dropped copy dropping none."""
    from fiducial_ins_ros.vision.detector import _merge_coincident

    def per_id(ids, quads, refined, max_corner_px):
        order = np.argsort(~refined, kind="stable")
        ids, quads, refined = ids[order], quads[order], refined[order]
        keep = np.ones(ids.size, bool)
        for a in range(ids.size):
            if not keep[a]:
                continue
            for b in range(a + 1, ids.size):
                if ids[b] != ids[a]:
                    continue
                if max_corner_px is None:
                    edge = [np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1).mean()
                            for q in (quads[a], quads[b])]
                    close = (np.linalg.norm(quads[a].mean(0) - quads[b].mean(0))
                             < 0.25 * min(edge))
                else:
                    close = np.linalg.norm(quads[a] - quads[b], axis=1).max() < max_corner_px
                if close:
                    keep[b] = False
        return ids[keep], quads[keep], refined[keep]

    rng = np.random.default_rng(8)
    square = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]])
    ids, quads = [], []
    for i, c in enumerate(rng.uniform(0, 300, (25, 2))):
        for _ in range(rng.integers(1, 6)):          # near and far copies, some ids twice
            ids.append(i % 18)
            sigma = rng.choice((0.3, 1.0, 3.0))
            quads.append(square * rng.uniform(0.95, 1.05) + c + rng.normal(0.0, sigma, (4, 2)))
    ids, quads = np.array(ids), np.array(quads)
    refined = rng.random(ids.size) < 0.6
    for max_corner_px in (None, 1.5, 4.0):
        got = _merge_coincident(ids, quads, refined, max_corner_px)
        expected = per_id(ids, quads, refined, max_corner_px)
        assert len(set(ids.tolist())) <= got[0].size < ids.size
        for g, e in zip(got, expected):
            np.testing.assert_array_equal(g, e)


def test_small_quad_finder_runs_only_in_a_frame_with_something_small(dense_map, camera,
                                                                     monkeypatch):
    """The second pass's candidates: the finder's quads (up to redecode_max_edge_px) join the
    small undecoded contours outside the decoded markers when the frame has such a contour
    or a decoded marker that small; with only large decoded markers and no small contour the
    finder is not run."""
    from fiducial_ins_ros.vision.detector import _unique_quads

    det = MarkerDetector(dense_map, camera)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    large = np.array([square * 60.0 + (100.0, 100.0), square * 50.0 + (300.0, 200.0)])
    small_decoded = square[None] * 14.0 + (400.0, 50.0)
    found = np.array([square * 12.0 + (20.0, 30.0), square * 40.0 + (200.0, 400.0),
                      square * 12.0 + (20.4, 30.3)])                # a 40 px one, a repeat
    calls = []

    def finder(image, decoded):
        calls.append(decoded.shape[0])
        return found

    monkeypatch.setattr(det, "_small_quads", finder)
    image = np.zeros((480, 640), np.uint8)
    inside = square[None] * 10.0 + (120.0, 120.0)                   # a cell of a decoded one
    outside = square[None] * 16.0 + (500.0, 300.0)
    big_rejected = square[None] * 45.0 + (500.0, 50.0)
    for rejected, decoded, runs in ((np.concatenate((inside, big_rejected)), large, False),
                                    (np.zeros((0, 4, 2)), large, False),
                                    (np.concatenate((inside, outside)), large, True),
                                    (inside, np.concatenate((large, small_decoded)), True)):
        calls.clear()
        got = det._undecoded(rejected, decoded, image)
        rej = outside if rejected.shape[0] == 2 and runs else np.zeros((0, 4, 2))
        expected = _unique_quads(np.concatenate((rej, found[[0, 2]])), 1.5) if runs else rej
        assert calls == ([decoded.shape[0]] if runs else [])
        np.testing.assert_array_equal(got, expected)
    assert det._undecoded(outside, large).shape == (1, 4, 2)         # no image: no finder



def _cells_by_8x8_solve(det, image, quads):
    """The code check's cells as read before the closed-form homography: the homography of
    the canonical square (0..cells) onto each quad by an 8 x 8 linear solve (scaled to the
    unit square), then the same sampling and threshold."""
    cells, n = det.cells, quads.shape[0]
    src = np.array([[0.0, 0.0], [cells, 0.0], [cells, cells], [0.0, cells]])
    A, b = np.zeros((n, 8, 8)), np.zeros((n, 8))
    for k, (x, y) in enumerate(src):
        u, v = quads[:, k, 0], quads[:, k, 1]
        A[:, 2 * k, 0:3] = (x, y, 1.0)
        A[:, 2 * k + 1, 3:6] = (x, y, 1.0)
        A[:, 2 * k, 6], A[:, 2 * k, 7] = -u * x, -u * y
        A[:, 2 * k + 1, 6], A[:, 2 * k + 1, 7] = -v * x, -v * y
        b[:, 2 * k], b[:, 2 * k + 1] = u, v
    h = np.linalg.solve(A, b[..., None])[..., 0]
    Hm = np.concatenate((h, np.ones((n, 1))), axis=1).reshape(n, 3, 3)
    return det._cells_through(image, Hm @ np.diag([cells, cells, 1.0]))


def test_code_check_cells_are_read_through_the_quads_homography(dense_map, camera,
                                                                rendered_frames):
    """The code check's closed-form homography (Heckbert's square-to-quad) reads the same
    cells as the 8 x 8 solve it replaced, on the detected markers of rendered frames and on
    quads moved off them by a few pixels; each marker's own code within the tracked check's
    limit; a degenerate quad is not ok."""
    det = MarkerDetector(dense_map, camera)
    rng = np.random.default_rng(4)
    n = 0
    for image, _, _ in rendered_frames[:10]:
        d = det.detect(image)
        if not len(d):
            continue
        quads = np.concatenate((d.corners, d.corners + rng.normal(0.0, 3.0, d.corners.shape)))
        bits, ok = det._read_cells(image, quads)
        assert ok.all()
        assert np.array_equal(bits, _cells_by_8x8_solve(det, image, quads))
        assert (det._code_errors(image, d.ids, d.corners) <= det.tracked_max_code_errors).all()
        n += len(d)
    assert n >= 50
    flat = np.array([[[10.0, 10.0], [20.0, 10.0], [30.0, 10.0], [40.0, 10.0]]])
    assert not det._read_cells(rendered_frames[0][0], flat)[1].any()


def test_a_map_id_outside_its_dictionary_is_a_clear_error():
    """36h11 has 587 codes: a map entry 1000 cannot be detected, and used to raise IndexError
    deep in the code check; now the detector refuses the map, naming the ids."""
    from fiducial_ins_ros.errors import ConfigError
    from fiducial_ins_ros.vision.markers import Marker

    grid = MarkerMap.grid(2, 1)
    markers = dict(grid.markers)
    markers[1000] = Marker(1000, np.array([5.0, 0.0, 0.0]), grid.default_size)
    bad = MarkerMap(grid.dictionary, grid.default_size, markers)
    with pytest.raises(ConfigError, match=r"ids \[1000\] are not in dictionary .*0-586"):
        MarkerDetector(bad, CameraModel.from_fov())
    MarkerDetector(grid, CameraModel.from_fov())            # the grid itself is fine


def test_close_pairs_are_those_of_the_full_distance_matrix():
    """The second pass's duplicate check pairs candidates by a sweep along x (no k-d tree, no
    n x n matrix in the detector): the same pairs, in (i, j) order, as all n x n distances."""
    from fiducial_ins_ros.vision.detector import _close_pairs

    rng = np.random.default_rng(3)
    for n, r in ((2, 5.0), (40, 3.0), (300, 12.0), (300, 0.5)):
        c = rng.uniform(0.0, 200.0, (n, 2))
        c[1::2, 0] = c[::2, 0][: n // 2]                 # pairs of points with equal x: ties
        d2 = ((c[:, None] - c[None]) ** 2).sum(-1)
        want_i, want_j = np.nonzero(np.triu(d2 < r * r, 1))
        i, j = _close_pairs(c, r)
        np.testing.assert_array_equal(i, want_i)
        np.testing.assert_array_equal(j, want_j)
