"""Measurement (7): PnP accuracy, the covariance's consistency (NEES) and the rejections."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.sim.profiles import RENDER_MEASUREMENT
from fiducial_ins_ros.sim.render import true_corners_px
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.detector import Detections
from fiducial_ins_ros.vision.markers import MarkerMap
from fiducial_ins_ros.vision.measurement import (MarkerMeasurer, MeasurementConfig,
                                                 solve_marker_positions)

DOWN = np.diag([1.0, -1.0, -1.0])


def test_nees_on_rendered_frames(dense_map, camera, rendered_frames):
    """Normalised squared error of r_C_iC against the truth: chi-square with 3 dof, mean 3, with
    the settings calibrated on these renders (the defaults are for real cameras)."""
    measurer = MarkerMeasurer(dense_map, camera, RENDER_MEASUREMENT)
    nees = []
    for image, D_CG, r in rendered_frames:
        ids, _, r_C_true = true_corners_px(dense_map, camera, D_CG, r)
        index = {int(i): k for k, i in enumerate(ids)}
        frame, report = measurer.process(0.0, image)
        assert report.n_accepted == len(frame.observations)
        for obs in frame.observations:
            e = obs.r_C_iC - r_C_true[index[obs.marker_id]]
            nees.append(float(e @ np.linalg.solve(obs.R_C, e)))
    nees = np.array(nees)
    print(f"NEES mean {nees.mean():.3f} median {np.median(nees):.3f} over {nees.size}; "
          f"> 7.81 (chi2 95%): {np.mean(nees > 7.81):.3f}")
    assert nees.size >= 500
    assert 2.5 <= nees.mean() <= 3.5


@pytest.mark.parametrize("cam", [
    CameraModel.from_fov(),
    CameraModel.from_fov(D=[-0.25, 0.07, 0.001, -0.0005, 0.0]),
    CameraModel.from_fov(D=[0.05, -0.02, 0.003, -0.001], distortion_model="equidistant"),
], ids=["pinhole", "plumb_bob", "equidistant"])
def test_exact_corners_give_exact_position_and_covariance_matches_monte_carlo(cam):
    mm = MarkerMap.grid(3, 3, 0.5, 0.2)
    D_CG = np.array([[0.99, 0.1, 0.0], [0.1, -0.99, 0.0], [0.0, 0.0, -1.0]])
    D_CG, _ = np.linalg.qr(D_CG)
    D_CG *= np.sign(np.diag(D_CG))[None, :] * np.array([1, -1, -1])  # keep it looking down
    D_CG = D_CG if np.linalg.det(D_CG) > 0 else D_CG @ np.diag([1, 1, -1])
    r = np.array([0.1, -0.05, 1.6])
    ids, uv, r_C = true_corners_px(mm, cam, D_CG, r)
    sizes = np.full(len(ids), 0.2)
    est, cov, _, ok, *_ = solve_marker_positions(cam, uv, sizes, 0.1)
    assert ok.all()
    np.testing.assert_allclose(est, r_C, atol=1e-6)
    # Monte Carlo of the centre marker with independent corner noise of 0.1 px
    k = int(np.argmin(np.linalg.norm(r_C[:, :2], axis=1)))
    rng = np.random.default_rng(0)
    noisy = uv[k] + rng.normal(0.0, 0.1, (2000, 4, 2))
    samples, _, _, ok_mc, *_ = solve_marker_positions(cam, noisy, np.full(2000, 0.2), 0.1)
    emp = np.cov((samples[ok_mc] - r_C[k]).T)
    # each diagonal within 25 %: the sampling error of a variance is ~3 % here, the rest is the
    # planar pose ambiguity of a nearly fronto-parallel marker (a second, tilted minimum that some
    # samples fall into), which the linearised covariance does not see: measured +18 % on the
    # lateral variance across the marker's x, within 7 % on the others
    np.testing.assert_allclose(np.diag(emp), np.diag(cov[k]), rtol=0.25)


def _measurer(config: MeasurementConfig | None = None) -> tuple[MarkerMeasurer, MarkerMap, CameraModel]:
    mm = MarkerMap.grid(5, 5, 0.5, 0.2)
    cam = CameraModel.from_fov()
    return MarkerMeasurer(mm, cam, config), mm, cam


def _detections(mm, cam, D_CG, r, ids):
    ids = np.asarray(ids)
    _, uv, _ = true_corners_px(mm, cam, D_CG, r, ids=ids)
    return Detections(ids, uv, np.ones(len(ids), bool), unmapped_ids=(999,))


def test_rejections_are_counted_by_reason():
    m, mm, cam = _measurer(MeasurementConfig(max_range_m=2.0))
    # the same id twice: both rejected; an unmapped id counted
    det = _detections(mm, cam, DOWN, np.array([0.0, 0.0, 1.5]), [12, 12, 13])
    frame, rep = m.measure(1.0, det)
    assert [o.marker_id for o in frame.observations] == [13]
    assert rep.rejections == {"duplicate": 2, "unmapped": 1}
    # too far
    frame, rep = m.measure(2.0, _detections(mm, cam, DOWN, np.array([0.0, 0.0, 2.5]), [12]))
    assert frame.observations == () and rep.rejections["too_far"] == 1
    # too small (min edge 12 px): at 8 m a 0.2 m marker spans 8 px
    m2, _, _ = _measurer(MeasurementConfig(max_range_m=50.0))
    frame, rep = m2.measure(0.0, _detections(mm, cam, DOWN, np.array([0.0, 0.0, 8.0]), [12]))
    assert rep.rejections == {"too_small": 1, "unmapped": 1}


def test_oblique_marker_rejected():
    m, mm, cam = _measurer(MeasurementConfig(max_view_angle_deg=60.0))
    # camera 0.5 m up, 1.2 m to the side, tilted to look at marker 12 (at the origin)
    r = np.array([-1.2, 0.0, 0.5])
    z = -r / np.linalg.norm(r)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    D_CG = np.vstack((x, np.cross(z, x), z))
    frame, rep = m.measure(0.0, _detections(mm, cam, D_CG, r, [12]))
    assert rep.rejections.get("too_oblique") == 1 and not frame.observations


def test_frame_output_feeds_the_filter():
    m, mm, cam = _measurer()
    frame, rep = m.measure(3.5, _detections(mm, cam, DOWN, np.array([0.1, 0.0, 1.2]), [12, 7]))
    assert frame.t == 3.5 and len(frame.observations) == 2
    for obs in frame.observations:
        assert obs.r_C_iC.shape == (3,) and obs.R_C.shape == (3, 3)
        assert np.all(np.linalg.eigvalsh(obs.R_C) > 0)
        np.testing.assert_array_equal(obs.r_G_iG, mm.markers[obs.marker_id].r_G_iG)


@pytest.mark.parametrize("image", [np.zeros((480, 640), np.int16), None, np.zeros((3, 3), np.uint8)])
def test_bad_image_is_a_counted_rejection(image):
    m, _, _ = _measurer()
    frame, rep = m.process(0.0, image)
    assert frame.observations == () and rep.rejections == {"bad_image": 1} and rep.error


def test_batched_ippe_matches_opencv_ippe_square():
    """ippe_square (all markers at once) gives cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)'s pose,
    including which of the two planar solutions is kept, on noisy corners of random poses."""
    import cv2

    from fiducial_ins_ros.vision.measurement import ippe_square, marker_object_points

    rng = np.random.default_rng(3)
    K = np.array([[320.0, 0.0, 319.5], [0.0, 320.0, 239.5], [0.0, 0.0, 1.0]])
    n = 300
    sizes = rng.uniform(0.05, 0.4, n)
    corners = np.empty((n, 4, 2))
    for k in range(n):
        rvec = rng.normal(0.0, 0.6, 3) + np.array([np.pi, 0.0, 0.0])
        tvec = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 4.0)])
        uv, _ = cv2.projectPoints(marker_object_points(sizes[k]), rvec, tvec, K, None)
        corners[k] = uv.reshape(4, 2) + rng.normal(0.0, 0.3, (4, 2))
    xn = (corners - K[:2, 2]) / 320.0
    R, t, ok = ippe_square(xn, sizes)
    assert ok.all()
    for k in range(n):
        good, rvec, tvec = cv2.solvePnP(marker_object_points(sizes[k]), corners[k], K, None,
                                        flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert good
        np.testing.assert_allclose(t[k], tvec.ravel(), atol=1e-9)
        np.testing.assert_allclose(R[k], cv2.Rodrigues(rvec)[0], atol=1e-9)
    # degenerate input is reported, not raised
    bad = xn[:3].copy()
    bad[0] = 0.0                      # all four corners on one point
    bad[1, 0, 0] = np.nan
    _, _, ok_bad = ippe_square(bad, sizes[:3])
    assert ok_bad.tolist() == [False, False, True]


def test_pinhole_jacobian_matches_finite_differences():
    """The analytic Jacobian of the undistorted camera equals the finite-difference one that
    every distortion model uses (a camera with a negligible distortion takes that path)."""
    from fiducial_ins_ros.vision import measurement as m

    K = np.array([[320.0, 2.0, 319.5], [0.0, 310.0, 239.5], [0.0, 0.0, 1.0]])
    pinhole = CameraModel(K, 640, 480)
    nearly = CameraModel(K, 640, 480, D=np.array([1e-300, 0.0, 0.0, 0.0, 0.0]))
    assert not pinhole.is_distorted and nearly.is_distorted
    rng = np.random.default_rng(1)
    R = m._exp_so3(rng.normal(0.0, 1.0, (6, 3)))
    t = rng.uniform(-1.0, 1.0, (6, 3)) + np.array([0.0, 0.0, 3.0])
    X = m._object_points(rng.uniform(0.1, 0.4, 6))
    uv_a, J_a = m._project_with_jacobian(pinhole, R, t, X)
    uv_f, J_f = m._project_with_jacobian(nearly, R, t, X)
    np.testing.assert_allclose(uv_a, uv_f, atol=1e-9)
    np.testing.assert_allclose(J_a, J_f, atol=1e-6 * np.abs(J_f).max())


def test_each_result_carries_its_fit_residual_corner_sigma_and_refinement():
    """What the corner noise estimator feeds on: exact corners leave no residual, a corner moved
    by 1 px leaves a 2-dof share of it; ``sigma_px`` is the corner sigma R was computed with (the
    model's, or sigma_unrefined_px for raw corners), and it all survives the worker's
    PackedFrame (vision/packed.py)."""
    from fiducial_ins_ros.vision.packed import pack_frame, unpack_frame

    m, mm, cam = _measurer()
    ids = np.array([12, 7, 13])
    _, uv, _ = true_corners_px(mm, cam, DOWN, np.array([0.1, 0.0, 1.2]), ids=ids)
    uv[1, 2] += [1.0, 0.0]
    det = Detections(ids, uv, np.array([True, True, False]))
    frame, rep = unpack_frame(pack_frame(*m.measure(0.0, det)))
    r = {x.marker_id: x for x in rep.results}
    assert r[12].resid2_px2 < 1e-8 and r[12].refined and not r[13].refined
    assert 0.05 < r[7].resid2_px2 < 1.0          # the fit absorbs most of a lone corner's shift
    sides = uv - uv[:, [1, 2, 3, 0]]
    edge = np.sqrt((sides ** 2).sum(-1)).mean(1)
    assert r[12].sigma_px == pytest.approx(float(m.config.corner_sigma(edge[0])))
    assert r[13].sigma_px == m.config.sigma_unrefined_px
    # r_C and R of the results and observations are the packed rows, residuals beside them
    sol = solve_marker_positions(cam, uv[:1], np.array([0.2]), r[12].sigma_px)
    assert r[12].resid2_px2 == pytest.approx(float(sol.resid2[0]), abs=1e-12)
    assert [o.marker_id for o in frame.observations] == [12, 7, 13]
    # no solution: no residual
    bad = Detections(np.array([12]), np.full((1, 4, 2), np.nan), np.array([True]))
    _, rep_bad = m.measure(0.0, bad)
    assert rep_bad.results[0].status != "ok" and np.isnan(rep_bad.results[0].resid2_px2)


def test_projection_matches_opencv_and_is_nan_behind_the_camera():
    """CameraModel.project (a skew-free pinhole in two operations, else the full model) gives
    cv2.projectPoints' pixels in front of the camera (K applied to x / z with a skewed K,
    whose skew projectPoints ignores) and NaN at or behind it."""
    import cv2
    rng = np.random.default_rng(3)
    p = np.column_stack((rng.uniform(-1, 1, (50, 2)), rng.uniform(0.3, 3.0, 50)))
    p[:3, 2] = [0.0, -1.0, 1e-12]
    for cam in (CameraModel.from_fov(), CameraModel.from_fov(D=[-0.25, 0.07, 0.001, -0.0005, 0.0]),
                CameraModel(np.array([[400.0, 2.0, 320.0], [0.0, 410.0, 240.0], [0, 0, 1]]),
                            640, 480)):
        uv = cam.project(p)
        assert np.isnan(uv[:3]).all() and np.isfinite(uv[3:]).all()
        if cam.K[0, 1]:
            ref = (p[3:] / p[3:, 2:]) @ cam.K.T
        else:
            ref, _ = cv2.projectPoints(p[3:], np.zeros(3), np.zeros(3), cam.K,
                                       cam.D if cam.is_distorted else None)
        np.testing.assert_allclose(uv[3:], ref.reshape(-1, 3 if cam.K[0, 1] else 2)[:, :2],
                                   atol=1e-9)


def test_a_batch_solves_each_marker_as_alone_whatever_else_is_in_it():
    """solve_marker_positions' common case (every marker finite and solvable: no placeholders,
    no index bookkeeping) gives the same numbers, bit for bit, as the general path that a
    marker with NaN corners or without a size in the batch takes for the others."""
    cam = CameraModel.from_fov()
    mm = MarkerMap.grid(3, 3, 0.5, 0.2)
    ids, uv, _ = true_corners_px(mm, cam, DOWN, np.array([0.1, -0.05, 1.6]))
    uv = uv + np.random.default_rng(1).normal(0.0, 0.1, uv.shape)
    n = len(ids)
    sizes, sigma = np.full(n, 0.2), np.linspace(0.1, 0.3, n)
    alone = solve_marker_positions(cam, uv, sizes, sigma)
    assert alone.ok.all()
    for bad_corners, bad_size in ((np.full((1, 4, 2), np.nan), 0.2), (uv[:1], 0.0)):
        mixed = solve_marker_positions(cam, np.concatenate((uv, bad_corners)),
                                       np.append(sizes, bad_size), np.append(sigma, 0.2))
        assert not mixed.ok[-1] and np.isnan(mixed.r_C_iC[-1]).all()
        for a, b in zip(alone, mixed):
            assert np.array_equal(a, b[:n])


def test_a_start_from_the_camera_pose_converges_where_ippe_does_and_only_for_its_rows():
    """A tracked frame's markers start Gauss-Newton from the frame's camera pose composed with
    the map instead of IPPE: the same optimum to far below sigma (a start 1-2 px off), and a
    row without a start (mixed in the batch, NaN corners beside it) is IPPE's, bit for bit."""
    cam = CameraModel.from_fov()
    mm = MarkerMap.grid(3, 3, 0.5, 0.2)
    D, r = DOWN, np.array([0.1, -0.05, 1.6])
    ids, uv, r_true = true_corners_px(mm, cam, D, r)
    uv = uv + np.random.default_rng(2).normal(0.0, 0.3, uv.shape)
    n = len(ids)
    sizes, sigma = np.full(n, 0.2), np.full(n, 0.3)
    ippe = solve_marker_positions(cam, uv, sizes, sigma, iterations=20)
    # the camera pose off by ~1.5 mm and 2 mrad (1-2 px at 1.6 m)
    D_off = np.array([[1.0, -2e-3, 0.0], [2e-3, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ D
    R0 = np.array([D_off @ np.asarray(mm.markers[int(i)].R_GM) for i in ids])
    t0 = (np.array([mm.markers[int(i)].r_G_iG for i in ids]) - (r + 1.5e-3)) @ D_off.T
    has = np.ones(n, bool)
    has[0] = False
    got = solve_marker_positions(cam, uv, sizes, sigma, start=(R0, t0, has))
    assert got.ok.all()
    d = got.r_C_iC - ippe.r_C_iC
    assert (np.einsum("ni,nij,nj->n", d, np.linalg.inv(ippe.R_C), d) < 1e-4).all()
    assert np.allclose(got.R_C, ippe.R_C, rtol=1e-3)
    alone = solve_marker_positions(cam, uv[:1], sizes[:1], sigma[:1])
    mixed = solve_marker_positions(cam, np.concatenate((uv, np.full((1, 4, 2), np.nan))),
                                   np.append(sizes, 0.2), np.append(sigma, 0.3),
                                   start=(np.concatenate((R0, R0[:1])),
                                          np.concatenate((t0, t0[:1])), np.append(has, True)))
    assert not mixed.ok[-1]
    for a, b, c in zip(alone, mixed, got):
        assert np.array_equal(a[0], b[0]) and np.array_equal(c, b[:n])


def test_rows_of_a_frame_do_not_depend_on_its_rejected_detections():
    """The measurement writes straight into the batch's rows when every detection is solved,
    else through the solved ones' rows: an unmapped and a too-small detection in the frame
    leave the others' rows bit-identical."""
    cam = CameraModel.from_fov()
    mm = MarkerMap.grid(3, 3, 0.5, 0.2)
    ids, uv, _ = true_corners_px(mm, cam, DOWN, np.array([0.1, -0.05, 1.6]))
    measurer = MarkerMeasurer(mm, cam)
    tiny = uv[:1].mean(1, keepdims=True) + np.array([[0, 0], [2, 0], [2, 2], [0, 2]])
    more = np.array([9999, int(ids[0])])     # an unmapped id, and a mapped one seen too small
    mixed = measurer.measure_many_packed([0.0], [Detections(
        np.append(ids[1:], more), np.concatenate((uv[1:], uv[:1], tiny)),
        np.ones(len(ids) + 1, bool))])[0]
    assert mixed.status[len(ids) - 1:] == ["unmapped", "too_small"]
    clean = measurer.measure_many_packed([0.0], [Detections(ids[1:], uv[1:],
                                                            np.ones(len(ids) - 1, bool))])[0]
    ids = ids[1:]
    assert mixed.status[:len(ids)] == clean.status == ["ok"] * len(ids)
    assert np.array_equal(mixed.sol[:len(ids)], clean.sol, equal_nan=True)


def test_a_misplaced_map_entry_is_measured_from_its_image_not_from_the_map():
    """A tracked frame starts each marker from the frame's camera pose composed with the map.
    A map entry 8 cm off (the frame's pose fits the other markers) must not start there, where a
    rejected Gauss-Newton step could leave it at the map's claim, which the filter's gate,
    predicting from the same entry, cannot see: it starts from IPPE, and its measurement is the
    one without any pose, bit for bit; the others still start from the pose."""
    from dataclasses import replace as dc_replace

    from fiducial_ins_ros.vision.packed import SOL
    from fiducial_ins_ros.vision.tracking import CameraPose

    cam = CameraModel.from_fov()
    truth = MarkerMap.grid(3, 3, 0.5, 0.2)
    D, r = DOWN, np.array([0.1, -0.05, 1.6])
    ids, uv, _ = true_corners_px(truth, cam, D, r)
    uv = uv + np.random.default_rng(4).normal(0.0, 0.3, uv.shape)
    moved = int(ids[4])
    markers = dict(truth.markers)
    markers[moved] = dc_replace(markers[moved],
                                r_G_iG=np.asarray(markers[moved].r_G_iG) + [0.08, 0.0, 0.0])
    wrong = MarkerMap(truth.dictionary, truth.default_size, markers)
    measurer = MarkerMeasurer(wrong, cam, RENDER_MEASUREMENT)
    det = Detections(np.asarray(ids), uv, np.ones(len(ids), bool))
    pose = CameraPose(0.0, D, -D @ r)                        # x_C = D (x_G - r)
    with_pose = measurer.measure_many_packed([0.0], [det], [pose])[0]
    without = measurer.measure_many_packed([0.0], [det])[0]
    k = list(with_pose.ids).index(moved)
    assert with_pose.status[k] == without.status[k] == "ok"
    assert np.array_equal(with_pose.sol[k], without.sol[k])
    others = [j for j in range(len(ids)) if j != k]
    assert np.abs(with_pose.sol[others, SOL["r_C"]] - without.sol[others, SOL["r_C"]]).max() < 1e-4
    # the same frame after others in one batch (as a worker measures what waits): its rows start
    # at s0 > 0; the starts it keeps were picked by in-frame indices (review finding: an
    # IndexError, or the wrong rows), now bit for bit as alone; also with an unmapped detection
    # (its rows then an index array, not a slice)
    first = Detections(np.asarray(ids[:3]), uv[:3], np.ones(3, bool))
    batch = measurer.measure_many_packed([0.0, 0.0, 0.0], [first, first, det], [pose, None, pose])
    assert batch[2].status == with_pose.status
    assert np.array_equal(batch[2].sol, with_pose.sol, equal_nan=True)
    extra = Detections(np.append(np.asarray(ids), 999), np.concatenate([uv, uv[:1] + 40.0]),
                       np.ones(len(ids) + 1, bool))
    alone = measurer.measure_many_packed([0.0], [extra], [pose])[0]
    batched = measurer.measure_many_packed([0.0, 0.0], [first, extra], [pose, pose])[1]
    assert alone.status[-1] == "unmapped" and batched.status == alone.status
    assert np.array_equal(batched.sol, alone.sol, equal_nan=True)


def test_the_stacked_solve_and_inverse_are_numpys():
    """The Gauss-Newton step's and the covariance's linear algebra calls numpy's own gufuncs
    without np.linalg's wrappers (measurement._solve, _inv): the same numbers bit for bit, and
    the same LinAlgError for a singular matrix, with no warning."""
    import warnings

    from fiducial_ins_ros.vision.measurement import _inv, _solve
    rng = np.random.default_rng(5)
    J = rng.normal(size=(7, 8, 6))
    A = J.transpose(0, 2, 1) @ J
    b = rng.normal(size=(7, 6, 1))
    assert np.array_equal(_solve(A, b), np.linalg.solve(A, b))
    assert np.array_equal(_inv(A), np.linalg.inv(A))
    singular = A.copy()
    singular[3] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(np.linalg.LinAlgError):
            _solve(singular, b)
        with pytest.raises(np.linalg.LinAlgError):
            _inv(singular)
