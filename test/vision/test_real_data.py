"""Real recordings in ../shared/real (skipped when absent): real corners, real distortion."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import yaml

from fiducial_ins_ros.core.rotations import matrix_from_quat
from fiducial_ins_ros.sim.profiles import RENDER_MEASUREMENT
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.corner_noise import (CornerNoiseConfig, CornerNoiseEstimator,
                                                  robust_chi2_scale)
from fiducial_ins_ros.vision.detector import Detections, MarkerDetector, _inside_any
from fiducial_ins_ros.vision.markers import Marker, MarkerMap
from fiducial_ins_ros.vision.measurement import (MarkerMeasurer, MeasurementConfig,
                                                 solve_marker_positions)
from fiducial_ins_ros.vision.reference import (APRILTAG_TO_OPENCV, match_reference,
                                              read_apriltag_reference)

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "real"
TAGSLAM = REAL / "tagslam_test_16"
ARUCO = REAL / "fiducials_aruco"
SWARMATHON = REAL / "apriltag_swarmathon"
ARUCO_IDS = [100, 103, 106, 107, 110, 111, 112]

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} absent (real recordings)")


def _messages(bag: Path, topic: str):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            yield reader.deserialize(raw, conn.msgtype)


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _transform(tr) -> np.ndarray:
    """geometry_msgs/Transform -> 4x4 (child -> parent)."""
    T = np.eye(4)
    q = tr.rotation
    T[:3, :3] = matrix_from_quat([q.x, q.y, q.z, q.w])
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def _tagslam():
    """The camera model, the reference (stamp -> T_map_cam), the tag poses in map (id -> 4x4)
    and the detections (stamp, ids, corners in OpenCV order) of tagslam_test_16."""
    cam_cfg = yaml.safe_load((TAGSLAM / "cameras.yaml").read_text())["cam0"]
    fx, fy, cx, cy = cam_cfg["intrinsics"]
    cam = CameraModel(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), *cam_cfg["resolution"],
                      D=np.array(cam_cfg["distortion_coeffs"]), distortion_model="plumb_bob")
    static: dict[tuple[str, str], np.ndarray] = {}
    rig: dict[int, np.ndarray] = {}
    for msg in _messages(TAGSLAM / "reference.bag", "/tf"):
        for tr in msg.transforms:
            key = (tr.header.frame_id, tr.child_frame_id)
            if key == ("map", "cam_rig"):
                rig[_stamp(tr.header)] = _transform(tr.transform)
            else:
                static[key] = _transform(tr.transform)
    T_map_lab = static[("map", "lab")]
    T_rig_cam = static[("cam_rig", "cam0")]
    tag_poses = {int(c[4:]): T_map_lab @ T for (p, c), T in static.items()
                 if p == "lab" and c.startswith("tag_")}
    cams = {t: T @ T_rig_cam for t, T in rig.items()}
    dets = []
    for msg in _messages(TAGSLAM / "tag_detections.bag", "/detector/tags"):
        seen = [a for a in msg.apriltags if int(a.id) in tag_poses]
        if seen:
            # tag frame corners (-s,-s), (s,-s), (s,s), (-s,s) -> OpenCV order TL, TR, BR, BL
            corners = np.array([[[p.x, p.y] for p in a.corners] for a in seen])[:, [3, 2, 1, 0]]
            dets.append((_stamp(msg.header), np.array([int(a.id) for a in seen]), corners))
    return cam, cams, tag_poses, dets


def _tagslam_measured(orientation: bool = False):
    """tagslam_test_16 through the measurement with the self-estimated corner noise, as the
    pipeline runs it: ``(cam, tag_poses, measurer, estimator, frames)``, frames yielding
    ``(T_map_cam, frame, frame with R scaled by the estimate)`` for the frames with a reference
    pose. ``orientation``: the map has the tags' orientations (else the default, facing up)."""
    cam, cams, tag_poses, dets = _tagslam()
    mm = MarkerMap("DICT_APRILTAG_36h11", 0.16,
                   {i: Marker(i, T[:3, 3], 0.16, T[:3, :3] if orientation else np.eye(3))
                    for i, T in tag_poses.items()})
    measurer = MarkerMeasurer(mm, cam)
    auto = CornerNoiseEstimator(CornerNoiseConfig(prior_px=measurer.config.sigma_px))

    def frames():
        for t, ids, corners in dets:
            if t in cams:
                frame, report = measurer.measure(t * 1e-9,
                                                 Detections(ids, corners, np.ones(len(ids), bool)))
                yield cams[t], frame, auto.apply(frame, report)
    return cam, tag_poses, measurer, auto, frames()


def test_tagslam_r_C_nees_with_the_self_estimated_corner_noise():
    """Issue 12 part 1 on real corners: the corner noise measured from the four-corner fits'
    residuals (CornerNoiseEstimator, as the pipeline runs it, frame after frame) makes the R of
    (7) honest: the r_C NEES against the reference (tag map and camera trajectory, itself an
    optimised estimate) is within [1, 6] (3 ideal) with the package's defaults, and nearer 3
    than the fixed default corner noise gives (0.5 px, the prior: too cautious on this camera)."""
    _, tag_poses, measurer, auto, frames = _tagslam_measured()
    nees_auto, nees_fixed = [], []
    for T_map_cam, frame, scaled in frames:
        T_cam_map = np.linalg.inv(T_map_cam)
        for o, o_auto in zip(frame.observations, scaled.observations):
            e = o.r_C_iC - (T_cam_map[:3, :3] @ tag_poses[o.marker_id][:3, 3] + T_cam_map[:3, 3])
            nees_fixed.append(float(e @ np.linalg.solve(o.R_C, e)))
            if auto.active:
                nees_auto.append(float(e @ np.linalg.solve(o_auto.R_C, e)))
    nees_auto, nees_fixed = np.array(nees_auto), np.array(nees_fixed)
    print(f"tagslam: corner sigma estimated {auto.sigma_px:.3f} px (x{auto.scale:.2f} the "
          f"configured model) from {auto.n_markers} markers; r_C NEES mean "
          f"{nees_auto.mean():.2f} (median {np.median(nees_auto):.2f}) over {nees_auto.size} "
          f"markers; with the fixed {measurer.config.sigma_px} px: mean {nees_fixed.mean():.2f} "
          f"(median {np.median(nees_fixed):.2f})")
    assert nees_auto.size >= 1000
    assert 1.0 <= nees_auto.mean() <= 6.0
    assert abs(np.log(nees_auto.mean() / 3.0)) < abs(np.log(nees_fixed.mean() / 3.0))


def test_tagslam_corners_predicted_from_the_reference_match_the_real_ones():
    """The corners measurement (``update.measurement: corners``, core/corners.py) on real
    corners through a real lens: each tag's four corners predicted from the reference camera
    pose and the tag's mapped pose and size (the filter's h, the camera taken as the body) equal
    the detected corners, undistorted, within their covariance: the 8-dof NEES with the
    self-estimated corner noise is within [8/3, 16] (8 ideal: the same band as the r_C NEES'
    [1, 6] for 3 dof; the reference is itself an estimate). A wrong corner order, marker
    orientation or lens convention would give thousands."""
    from fiducial_ins_ros.core.corners import linearize_corners
    from fiducial_ins_ros.core.rotations import D_to_euler

    cam, _, _, auto, frames = _tagslam_measured(orientation=True)
    nees, resid_px = [], []
    for T_map_cam, _, frame in frames:
        if not auto.active or not frame.observations:
            continue
        x = np.zeros(15)
        x[0:3] = T_map_cam[:3, 3]
        x[6:9] = D_to_euler(T_map_cam[:3, :3].T)        # D(alpha): map -> camera coordinates
        obs = frame.observations
        h, _, _ = linearize_corners(x, np.array([o.r_G_iG for o in obs]),
                                    np.array([o.R_GM for o in obs]),
                                    np.array([o.size for o in obs]), np.eye(3), np.zeros(3))
        for o, hk in zip(obs, h):
            e = o.corners_n.ravel() - hk
            nees.append(float(e @ np.linalg.solve(o.corners_cov, e)))
            resid_px.append(float(np.sqrt(np.mean(e ** 2))) * cam.fx)
    nees = np.array(nees)
    print(f"tagslam corners: 8-dof NEES against the reference mean {nees.mean():.2f} (median "
          f"{np.median(nees):.2f}) over {nees.size} markers; corner residual RMS median "
          f"{np.median(resid_px):.2f} px (times fx)")
    assert nees.size >= 1000
    assert 8.0 / 3.0 <= nees.mean() <= 16.0


def test_tagslam_real_corners_reproduce_reference_camera_positions():
    """Per-tag IPPE poses (radtan distortion) composed with the tag map give the camera
    position. Three estimates: (a) from the tag positions alone (Kabsch on >= 3 tags:
    orientation and position from the measured r_C of the frame); (b) per tag r_C with the
    reference camera orientation, averaged over the tags of the frame; (c) the full single-tag
    pose (IPPE rotation and translation) composed with that tag's map pose, median over the
    tags of the frame: the camera position from the measurement alone, what the issue asks."""
    cam, cams, tag_poses, dets = _tagslam()
    err_a, err_b, err_c = [], [], []
    for t, ids, corners in dets:
        if t not in cams:
            continue
        T_map_cam = cams[t]
        r_C, _, R_CM, ok, *_ = solve_marker_positions(cam, corners, np.full(len(ids), 0.16), 0.5)
        T_tags = np.array([tag_poses[i] for i in ids.tolist()])[ok]
        p_G = T_tags[:, :3, 3]
        r_C, R_CM = r_C[ok], R_CM[ok]
        c_true = T_map_cam[:3, 3]
        # (c) camera = T_map_tag inv(T_cam_tag): p_tag - R_map_tag R_CM^T r_C, per tag
        c_c = p_G - np.einsum("kij,kjl,kl->ki", T_tags[:, :3, :3],
                              np.swapaxes(R_CM, 1, 2), r_C)
        err_c.append(np.linalg.norm(np.median(c_c, axis=0) - c_true))
        c_b = (p_G - r_C @ T_map_cam[:3, :3].T).mean(axis=0)
        err_b.append(np.linalg.norm(c_b - c_true))
        if len(r_C) >= 3:
            R, c = _kabsch(r_C, p_G)
            err_a.append(np.linalg.norm(c - c_true))
    err_a, err_b, err_c = np.array(err_a), np.array(err_b), np.array(err_c)
    print(f"tagslam: (a) tags only, Kabsch: median {np.median(err_a) * 100:.2f} cm, p90 "
          f"{np.percentile(err_a, 90) * 100:.2f} cm over {err_a.size} frames; (b) reference "
          f"orientation: median {np.median(err_b) * 100:.2f} cm, p90 "
          f"{np.percentile(err_b, 90) * 100:.2f} cm over {err_b.size} frames; (c) single-tag "
          f"poses with the tag map: median {np.median(err_c) * 100:.2f} cm, p90 "
          f"{np.percentile(err_c, 90) * 100:.2f} cm over {err_c.size} frames")
    assert err_b.size >= 250 and err_c.size == err_b.size
    assert np.median(err_b) <= 0.03
    assert np.median(err_c) <= 0.03
    # (a) is reported only: 3-5 nearly coplanar, clustered tags leave the orientation from
    # positions alone ill-conditioned (measured median 36 cm); the filter gets it from the IMU
    assert err_a.size >= 100


def _kabsch(r_C: np.ndarray, p_G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, c minimising sum |p_G - (R r_C + c)|^2 (rotation C -> G, camera position c)."""
    mc, mg = r_C.mean(0), p_G.mean(0)
    U, _, Vt = np.linalg.svd((r_C - mc).T @ (p_G - mg))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ S @ U.T
    return R, mg - R @ mc


def _aruco_frame():
    """The fiducials_aruco camera, grey image, reference positions r_C (id -> (3,)) and the map
    of its marker ids."""
    info = next(_messages(ARUCO / "aruco_images.bag", "/raspicam_node/camera_info"))
    cam = CameraModel.from_camera_info_dict({"K": info.K, "D": info.D, "width": info.width,
                                             "height": info.height,
                                             "distortion_model": info.distortion_model})
    img_msg = next(_messages(ARUCO / "aruco_images.bag", "/raspicam_node/image/compressed"))
    image = cv2.imdecode(np.frombuffer(bytes(img_msg.data), np.uint8), cv2.IMREAD_GRAYSCALE)
    ref_msg = next(_messages(ARUCO / "aruco_transforms.bag", "/fiducial_transforms"))
    assert _stamp(ref_msg.header) == _stamp(img_msg.header)
    ref = {int(f.fiducial_id): np.array([f.transform.translation.x, f.transform.translation.y,
                                         f.transform.translation.z]) for f in ref_msg.transforms}
    mm = MarkerMap("DICT_5X5_1000", 0.14, {i: Marker(i, np.zeros(3), 0.14) for i in ARUCO_IDS})
    return cam, image, ref, mm


def test_fiducials_aruco_jpeg_all_markers_within_1cm_at_1m():
    """All 7 markers of the real JPEG detected and refined; positions within 1 cm of the
    reference at about 1 m (ranges 1.0-1.31 m: ids 106, 107, 110, 111, 112); the error at every
    range is printed. Ids 106 and 107 were once 125-143 mm off: their cells (17 px) are wider
    than the adaptive-threshold window, the dark border thresholds as a ring and ArucoDetector
    returns the ring's inner boundary, about 0.5 cell inside the true edge, which the fine
    refinement window could not reach; the coarse outward search fixes it."""
    cam, image, ref, mm = _aruco_frame()
    ids = ARUCO_IDS
    frame, report = MarkerMeasurer(mm, cam).process(0.0, image)
    got = {o.marker_id: o.r_C_iC for o in frame.observations}
    assert sorted(got) == ids, report.rejections
    assert sorted(ref) == ids
    assert all(r.status == "ok" for r in report.results)
    assert MarkerDetector(mm, cam).detect(image).refined.all()
    near = []
    for mid in sorted(ref, key=lambda i: np.linalg.norm(ref[i])):
        e = np.linalg.norm(got[mid] - ref[mid])
        rng = np.linalg.norm(ref[mid])
        print(f"fiducials_aruco id {mid}: range {rng:.2f} m, error {e * 1000:.1f} mm")
        if rng < 1.4:
            near.append(mid)
            assert e <= 0.01, (mid, rng, e)
        else:                       # 2.8-3.4 m: reported; bounded loosely (about 1 % of range)
            assert e <= 0.015 * rng, (mid, rng, e)
    assert len(near) == 5


def test_fiducials_aruco_tracked_from_its_own_pose_finds_all_7_markers():
    """Tracking on a real JPEG (vision/tracking.py): the map made of the reference's marker
    poses in the camera frame, the keyframe's camera pose as the next frame's prior. All 7
    markers are tracked (refined where predicted, every code read with 0 cells wrong), within
    a millimetre of the full-frame measurement."""
    from fiducial_ins_ros.vision.tracking import TrackingConfig, TrackPrior

    cam, image, ref, _ = _aruco_frame()
    ref_msg = next(_messages(ARUCO / "aruco_transforms.bag", "/fiducial_transforms"))
    mm = MarkerMap("DICT_5X5_1000", 0.14, {
        int(f.fiducial_id): Marker(int(f.fiducial_id), ref[int(f.fiducial_id)], 0.14,
                                   matrix_from_quat([f.transform.rotation.x, f.transform.rotation.y,
                                                     f.transform.rotation.z,
                                                     f.transform.rotation.w]))
        for f in ref_msg.transforms})
    m = MarkerMeasurer(mm, cam, MeasurementConfig(tracking=TrackingConfig(enabled=True)))
    f0, r0 = m.process(0.0, image, TrackPrior(()))
    assert r0.track.mode == "keyframe" and r0.track.pose is not None and not r0.track.unseen
    f1, r1 = m.process(0.1, image, TrackPrior((r0.track.pose,), r0.track.unseen))
    assert r1.track.mode == "tracked"
    full = {o.marker_id: o.r_C_iC for o in f0.observations}
    tracked = {o.marker_id: o.r_C_iC for o in f1.observations}
    assert sorted(tracked) == sorted(full) == ARUCO_IDS
    assert max(np.linalg.norm(tracked[i] - full[i]) for i in full) < 1e-3
    pred = m._predict(0.1, (r0.track.pose,))
    quads, ok = m.detector.track_many([(image, pred.ids, pred.quads)], 0.7)[0]
    assert ok.all() and not m.detector._code_errors(image, pred.ids, quads).any()


def test_fiducials_aruco_self_estimated_corner_noise_makes_the_nees_honest():
    """One real JPEG, 7 markers: the corner sigma from their own fit residuals (the estimator
    told to trust 7 markers, no prior weight) gives chi-square-like r_C NEES against the
    reference poses, from a prior that was the rendered images' 0.045 px (NEES in the hundreds).
    The package's default prior, 0.5 px, is itself about right for this camera."""
    cam, image, ref, mm = _aruco_frame()
    measurer = MarkerMeasurer(mm, cam, RENDER_MEASUREMENT)
    frame, report = measurer.process(0.0, image)
    assert len(frame.observations) == 7
    est = CornerNoiseEstimator(CornerNoiseConfig(prior_px=measurer.config.sigma_px,
                                                 min_markers=7, prior_markers=0))
    scaled = est.apply(frame, report)
    assert est.active and est.n_markers == 7
    nees_fixed, nees_auto = [], []
    for o, oa in zip(frame.observations, scaled.observations):
        e = o.r_C_iC - ref[o.marker_id]
        nees_fixed.append(float(e @ np.linalg.solve(o.R_C, e)))
        nees_auto.append(float(e @ np.linalg.solve(oa.R_C, e)))
    nees_fixed, nees_auto = np.array(nees_fixed), np.array(nees_auto)
    print(f"fiducials_aruco: corner sigma estimated {est.sigma_px:.3f} px (x{est.scale:.1f} the "
          f"configured model) from 7 markers; r_C NEES per marker {np.round(nees_auto, 1)}, "
          f"mean {nees_auto.mean():.2f} (fixed {measurer.config.sigma_px} px: mean "
          f"{nees_fixed.mean():.0f}, {np.round(nees_fixed, 0)})")
    assert 0.1 <= est.sigma_px <= 1.5             # a real photograph: 0.1-1 px
    # 7 markers x 3 dof: chi-square 21 / 7 has a standard deviation of 0.93 around 3
    assert 0.75 <= nees_auto.mean() <= 6.0
    assert nees_auto.max() < 16.3                  # chi-square 3 dof at 0.999
    assert nees_fixed.mean() > 10 * nees_auto.mean()


def _residual_sigma(cam: CameraModel, corners: np.ndarray) -> float:
    """The corner noise floor [px] the fit residuals of ``corners`` (n, 4, 2) imply, with the
    corner model's shape calibrated on the renders (floor and size term) and the estimator's
    residual factor."""
    cfg, est = RENDER_MEASUREMENT, CornerNoiseConfig()
    sides = corners - corners[:, [1, 2, 3, 0]]
    sigma = cfg.corner_sigma(np.sqrt((sides ** 2).sum(-1)).mean(1))
    sol = solve_marker_positions(cam, corners, np.full(len(corners), 0.1), sigma)
    z = sol.resid2[sol.ok] / (est.residual_factor * sigma[sol.ok]) ** 2
    return float(np.sqrt(robust_chi2_scale(z))) * cfg.sigma_px


def test_swarmathon_residual_sigma_is_consistent_with_the_disagreement_of_two_detectors():
    """Three real photographs without calibration (a pinhole of 60 deg is assumed, so the
    residual holds the calibration error too): the corner sigma from the fit residuals of our
    corners and of AprilTag 3's is reported; if each detector's corners carry independent errors
    of those sizes, the RMS difference between the two per coordinate is their root sum square.
    Checked within a factor of 2.5 (the two detectors' errors are not independent: the same
    blur and the same pixels)."""
    jpgs = sorted(SWARMATHON.glob("*.jpg"))
    assert len(jpgs) == 3
    for jpg in jpgs:
        image = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        ref = read_apriltag_reference(jpg.with_suffix(".txt"))
        ids = sorted({i for i, _ in ref})
        mm = MarkerMap("DICT_APRILTAG_36h11", 0.1, {i: Marker(i, np.zeros(3), 0.1) for i in ids})
        cam = CameraModel.from_fov(image.shape[1], image.shape[0], 60.0)
        det = MarkerDetector(mm, cam).detect(image)
        ours = np.asarray(det.corners)[np.asarray(det.refined, bool)]
        theirs, diffs = [], []
        for c in ours:          # the AprilTag 3 detection at the same place, corners matched
            _, best = min(ref, key=lambda r: np.linalg.norm(r[1].mean(0) - c.mean(0)))
            if np.linalg.norm(best.mean(0) - c.mean(0)) > 3.0:
                continue
            orders = [np.roll(b, k, 0) for b in (best, best[::-1]) for k in range(4)]
            b = min(orders, key=lambda x: np.abs(x - c).sum())
            theirs.append(b)
            diffs.append(b - c)
        # ours holds tags the reference missed too (oblique cube faces, see the recall test)
        assert len(theirs) >= 0.9 * len(ref) and len(theirs) >= 5
        s_ours = _residual_sigma(cam, ours)
        s_theirs = _residual_sigma(cam, np.array(theirs))
        rms = float(np.sqrt(np.mean(np.square(diffs))))
        print(f"swarmathon {jpg.name}: corner sigma from the fit residuals: ours {s_ours:.3f} px "
              f"({len(ours)} tags), AprilTag 3's {s_theirs:.3f} px; RMS difference of the two "
              f"per coordinate {rms:.3f} px (root sum square of the two sigmas "
              f"{np.hypot(s_ours, s_theirs):.3f})")
        assert 0.03 <= s_ours <= 1.5 and 0.03 <= s_theirs <= 1.5
        assert 1 / 2.5 <= rms / np.hypot(s_ours, s_theirs) <= 2.5


@pytest.mark.skipif(not SWARMATHON.is_dir(), reason=f"{SWARMATHON} absent")
def test_swarmathon_photographs_tags_found_against_apriltag3():
    """AprilTag 3's three sunlit test photographs (47 tags, 10-45 px edges, all of id 0):
    tags found by id and place, corner agreement after the convention shift, no wrong id.

    Asserted, and why:
    - All 47 reference tags (issue 13: >= 98 %, i.e. 47 of 47). Measured 47 (12/12, 25/25,
      10/10; 46 with the small-quad finder off, 44 without the second pass over undecoded
      contours, the former settings 28). Two of the three small tags ArucoDetector could not
      decode (10-13 px edges, 1.3-1.6 px cells) are read through their refined corners, one
      with 6 cells off and a margin of 2 to the next code (at the second pass's limits,
      DetectorConfig.redecode_*); the third (ref 14 of the second photo, a 10 x 16 px side
      face) gives no four-corner contour in ArucoDetector's mean threshold (its black border
      touches the floor, which is darker than the mean next to a white line, diagonally at
      its top-left corner); the min/max threshold's contour finds it
      (DetectorConfig.small_quad_*).
    - No wrong id: every id decoded is 0 (decoding against all 587 codes: a misread pattern
      would nearly always give another id), and each detection that matches no reference tag
      is a separate tag: its centre lies inside no reference tag and no other detection (not
      a second decoding). Those (16 measured) are cube faces AprilTag 3 missed, seen
      obliquely (side and top faces, 11-45 px edges); each was checked by eye on its
      rectified patch, and the renders' wrong-id counts (test_detector.py) are 0.
    - Corners: median <= 0.4 px from AprilTag 3's and >= 65 % within 0.5 px (measured
      0.335 px and 69 %). The issue's "within 0.5 px" cannot be asserted for every corner:
      AprilTag 3 without its edge refinement (the reference's setting) is itself not that
      close to the truth. On rendered far 10-16 px tags its corners are a median 0.30 px
      from the true ones, ours 0.16 px, and ours to its 0.28 px: the distance between the
      two detectors is mostly its error, not ours
      (test_detector.py::test_far_small_tags_corners_nearer_the_truth_than_apriltag3s; on
      20-40 px realistic renders 0.22 and 0.10 px).
    - The corner order, on the data: AprilTag 3's corner 0 is OpenCV's corner 1, i.e. the
      mirror order [1, 0, 3, 2] fits every tag best."""
    mm = MarkerMap("DICT_APRILTAG_36h11", 0.1, {i: Marker(i, np.zeros(3), 0.1)
                                                for i in range(587)})
    n_ref = n_found = n_extra = 0
    errors, per_photo = [], []
    for jpg in sorted(SWARMATHON.glob("*.jpg")):
        image = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        ref = read_apriltag_reference(jpg.with_suffix(".txt"))
        det = MarkerDetector(mm, CameraModel.from_fov(image.shape[1], image.shape[0],
                                                      60.0)).detect(image)
        assert set(det.ids.tolist()) <= {i for i, _ in ref}, "an id not in the photograph"
        pairs = match_reference(det.ids, det.corners, ref)
        for k, j in pairs:
            errors.append(np.linalg.norm(det.corners[j] - ref[k][1], axis=1))
            # the mirror order fits best among the 8 orderings of a square's corners
            raw = ref[k][1][np.argsort(APRILTAG_TO_OPENCV)]      # back to AprilTag 3's order
            fits = {}
            for flip in (False, True):
                base = raw[::-1] if flip else raw
                for shift in range(4):
                    order = np.roll(base, shift, axis=0)
                    fits[(flip, shift)] = np.linalg.norm(det.corners[j] - order, axis=1).max()
            best = min(fits, key=fits.get)
            assert np.allclose(np.roll(raw[::-1] if best[0] else raw, best[1], axis=0),
                               ref[k][1])
        refq = np.array([c for _, c in ref])
        for j in sorted(set(range(len(det))) - {j for _, j in pairs}):
            others = np.concatenate((refq, np.delete(det.corners, j, axis=0)))
            assert not _inside_any(det.corners[j].mean(0)[None], others)[0], \
                f"{jpg.name}: detection {j} is a second decoding of a tag"
            n_extra += 1
        n_ref += len(ref)
        n_found += len(pairs)
        per_photo.append(f"{len(pairs)}/{len(ref)}")
    e = np.concatenate(errors)
    print(f"swarmathon: {n_found} of {n_ref} tags ({' '.join(per_photo)}); corners vs AprilTag 3 "
          f"median {np.median(e):.3f} px, {np.mean(e <= 0.5) * 100:.0f} % within 0.5 px; "
          f"{n_extra} separate tags the reference does not list")
    assert n_ref == 47
    assert n_found == 47
    assert np.median(e) <= 0.4
    assert np.mean(e <= 0.5) >= 0.65


@pytest.mark.skipif(not SWARMATHON.is_dir(), reason=f"{SWARMATHON} absent")
def test_swarmathon_small_quad_finder_closes_the_tag_the_mean_threshold_leaves_open():
    """The 47th tag (ref 14 of the second photo, a 10 x 16 px side face): none of
    ArucoDetector's contours (decoded or rejected, any window) lies on it, because in its mean
    threshold the black border joins the floor at a corner; the small-quad finder's min/max
    threshold gives its four-corner contour, within 1.5 px of AprilTag 3's corners."""
    jpg = sorted(SWARMATHON.glob("*.jpg"))[1]
    image = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
    ref = read_apriltag_reference(jpg.with_suffix(".txt"))[14][1]
    mm = MarkerMap("DICT_APRILTAG_36h11", 0.1, {0: Marker(0, np.zeros(3), 0.1)})
    det = MarkerDetector(mm, CameraModel.from_fov(image.shape[1], image.shape[0], 60.0))
    _, decoded, rejected = det._aruco_pass(image)
    near = lambda q: np.linalg.norm(q.mean(1) - ref.mean(0), axis=1) < 3.0   # noqa: E731
    assert not near(np.concatenate((decoded, rejected))).any()
    small = det._small_quads(image, decoded)
    hits = small[near(small)]
    assert len(hits) == 1
    gap = min(np.abs(np.roll(hits[0], k, axis=0) - ref).max() for k in range(4))
    assert gap < 1.5


def test_reference_reading_and_matching(tmp_path):
    """The AprilTag 3 text layout, its convention shift and mirror order, and matching by id
    and place with repeated ids (no real data needed)."""
    txt = tmp_path / "ref.txt"
    txt.write_text("0, (10.5 20.5), (0.5 20.5), (0.5 30.5), (10.5 30.5)\n"
                   "0, (50.5 20.5), (40.5 20.5), (40.5 30.5), (50.5 30.5)\nnot a tag\n")
    ref = read_apriltag_reference(txt)
    assert [i for i, _ in ref] == [0, 0]
    np.testing.assert_allclose(ref[0][1], [[0, 20], [10, 20], [10, 30], [0, 30]])
    dets = np.array([ref[1][1] + 0.3, ref[0][1] - 0.2, ref[0][1] + 40.0])
    assert match_reference([0, 0, 0], dets, ref) == [(0, 1), (1, 0)]
    assert match_reference([5, 0, 0], dets, ref) == [(0, 1)]
    assert match_reference([], np.zeros((0, 4, 2)), ref) == []
