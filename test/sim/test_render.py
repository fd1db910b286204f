"""The simulator's camera (sim/render.py): perspective, determinism, distortion, blur, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.sim.render import (FloorRenderer, Motion, camera_pose_from_body,
                                         markers_fully_in_view, radial_corner_errors,
                                         random_downward_poses)
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.detector import MarkerDetector
from fiducial_ins_ros.vision.markers import MarkerMap

MAP = MarkerMap.grid(9, 9, 0.5, 0.2)
DOWN = np.diag([1.0, -1.0, -1.0])


def _corner_errors(renderer, camera, poses):
    """Detected (rendered) corners minus the true projected corners, over all poses."""
    detector = MarkerDetector(MAP, camera)
    errs, n_truth, n_found = [], 0, 0
    for D, r in poses:
        truth = markers_fully_in_view(MAP, camera, D, r)
        det = detector.detect(renderer.render(D, r))
        got = {int(i): c for i, c in zip(det.ids, det.corners)}
        n_truth += len(truth)
        for mid, c in truth.items():
            if mid in got:
                n_found += 1
                errs.append(got[mid] - c)
    return np.array(errs).reshape(-1, 2), n_truth, n_found


def test_perspective_corners_match_the_projected_truth_at_oblique_views():
    """Tilted up to ~35 deg: the rendered markers' corners (as detected) sit where the camera
    model projects the true 3-D corners; a wrong homography or half-pixel shift would show."""
    cam = CameraModel.from_fov()
    poses = random_downward_poses(15, seed=4, height=(0.8, 2.0), xy_half_range=1.0,
                                  tilt_sigma_rad=0.35)
    err, n_truth, n_found = _corner_errors(FloorRenderer(MAP, cam, seed=1), cam, poses)
    dist = np.linalg.norm(err, axis=1)
    print(f"render perspective: {n_found}/{n_truth} found, corner error median "
          f"{np.median(dist):.3f} px, p95 {np.percentile(dist, 95):.3f}, mean {err.mean(0)}")
    assert n_truth >= 60 and n_found / n_truth >= 0.97
    assert np.median(dist) < 0.15
    assert np.all(np.abs(err.mean(0)) < 0.03)        # no half-pixel convention slip


def test_marker_pixels_are_where_the_texture_says():
    """Directly below the camera, a marker's centre region is dark border/bits and the quiet
    zone just outside its black square is white; the floor beyond is floor grey."""
    cam = CameraModel.from_fov()
    r = FloorRenderer(MAP, cam, noise_sigma=0.0, blur=False)
    img = r.render(DOWN, np.array([0.0, 0.0, 1.0])).astype(float)
    # marker 40 at the origin: black square 0.2 m = 64 px, centred on (319.5, 239.5)
    cell = 64.0 / 8
    assert img[240, 319 - 32 + 3] < 40                       # inside the black border
    assert img[240, int(319.5 - 32 - cell / 2)] > 220         # quiet zone (one cell, white)
    assert abs(img[240, int(319.5 - 32 - 2 * cell) - 3] - 120) < 2   # floor


def test_deterministic_for_a_seed():
    cam = CameraModel.from_fov()
    D, r = random_downward_poses(1, seed=3)[0]
    a = FloorRenderer(MAP, cam, seed=7).render(D, r, frame=5)
    b = FloorRenderer(MAP, cam, seed=7).render(D, r, frame=5)
    c = FloorRenderer(MAP, cam, seed=8).render(D, r, frame=5)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    # the frame counter: successive calls differ in noise only, and replay the same way
    r1, r2 = FloorRenderer(MAP, cam, seed=7), FloorRenderer(MAP, cam, seed=7)
    seq1 = [r1.render(D, r) for _ in range(3)]
    seq2 = [r2.render(D, r) for _ in range(3)]
    for x, y in zip(seq1, seq2):
        np.testing.assert_array_equal(x, y)
    assert np.any(seq1[0] != seq1[1])
    diff = seq1[0].astype(float) - seq1[1].astype(float)
    assert 2.0 < diff.std() < 4.0                            # two 2 DN noise draws


@pytest.mark.parametrize("cam", [
    CameraModel.from_fov(D=[-0.25, 0.07, 0.001, -0.0005, 0.0]),
    CameraModel.from_fov(D=[0.05, -0.02, 0.003, -0.001], distortion_model="equidistant"),
], ids=["plumb_bob", "equidistant"])
def test_distortion_path(cam):
    """Distorted rendering: corners land on the distorted projections of the true corners,
    and the image differs from the pinhole one away from the centre."""
    poses = random_downward_poses(8, seed=6, height=(1.0, 2.0), xy_half_range=1.0)
    err, n_truth, n_found = _corner_errors(FloorRenderer(MAP, cam, seed=2), cam, poses)
    assert n_truth >= 40 and n_found / n_truth >= 0.97
    assert np.median(np.linalg.norm(err, axis=1)) < 0.2
    D, r = poses[0]
    pin = FloorRenderer(MAP, CameraModel.from_fov(), noise_sigma=0.0).render(D, r)
    dist = FloorRenderer(MAP, cam, noise_sigma=0.0).render(D, r)
    assert np.mean(pin != dist) > 0.05


def test_motion_blur_changes_the_image_and_smears_edges():
    cam = CameraModel.from_fov()
    r = FloorRenderer(MAP, cam, noise_sigma=0.0)
    pose = (DOWN, np.array([0.05, 0.02, 1.2]))
    sharp = r.render(*pose)
    none = r.render(*pose, motion=Motion(np.zeros(3), np.zeros(3), exposure_s=0.01))
    np.testing.assert_array_equal(sharp, none)               # no motion: no blur
    # 2 m/s along camera x for 10 ms at 1.2 m: about 5 px of smear along x
    blurred = r.render(*pose, motion=Motion(np.zeros(3), np.array([2.0, 0.0, 0.0]), 0.01))
    assert np.mean(sharp != blurred) > 0.02
    s, b = sharp.astype(float), blurred.astype(float)
    # gradient energy: a step smeared over w px keeps its total rise but its squared slope
    # falls about as 1 / w
    gx_s, gx_b = (np.diff(s, axis=1) ** 2).sum(), (np.diff(b, axis=1) ** 2).sum()
    gy_s, gy_b = (np.diff(s, axis=0) ** 2).sum(), (np.diff(b, axis=0) ** 2).sum()
    print(f"motion blur: x gradient energy x{gx_b / gx_s:.2f}, y x{gy_b / gy_s:.2f}")
    assert gx_b < 0.5 * gx_s                                  # edges across the motion smear
    assert gy_b > 0.8 * gy_s                                  # edges along it stay sharp
    assert abs(s.mean() - b.mean()) < 1.0                     # blur moves light, adds none
    # rotation about the optical axis blurs too
    spun = r.render(*pose, motion=Motion(np.array([0.0, 0.0, 3.0]), np.zeros(3), 0.01))
    assert np.mean(spun != sharp) > 0.02


def test_camera_pose_from_body_mounting():
    D_BG = np.eye(3)
    D_CG, r_C = camera_pose_from_body(D_BG, np.array([1.0, 2.0, 3.0]), r_B_CB=np.array([0.1, 0, -0.05]))
    np.testing.assert_allclose(D_CG, DOWN)
    np.testing.assert_allclose(r_C, [1.1, 2.0, 2.95])


def test_bad_input_errors():
    cam = CameraModel.from_fov()
    r = FloorRenderer(MAP, cam)
    with pytest.raises(ConfigError):
        r.render(DOWN, np.array([0.0, np.nan, 1.0]))
    with pytest.raises(ConfigError):
        r.render(np.full((3, 3), np.inf), np.zeros(3))
    with pytest.raises(ConfigError):
        FloorRenderer(MAP, cam, noise_sigma=-1.0)
    with pytest.raises(ConfigError):
        FloorRenderer(MAP, cam, quiet_zone_cells=-0.5)
    with pytest.raises(ConfigError):
        FloorRenderer(MarkerMap("DICT_NOT_A_THING", 0.2, MAP.markers), cam)
    with pytest.raises(ValueError):
        r.render(np.eye(2), np.zeros(3))
    # looking up at the sky: nothing in view, just floor-free grey (no crash)
    up = r.render(np.eye(3), np.array([0.0, 0.0, 1.0]))
    assert up.shape == (480, 640) and up.dtype == np.uint8


def test_rendered_marker_size_is_unbiased_at_every_scale():
    """Edges on texel boundaries: the rendered black square is neither larger nor smaller than
    the true one, whichever texture level its size selects. Markers straight below a slightly
    tilted camera at heights giving 20 to 60 px edges; the signed radial corner error (the
    scale of the marker) is averaged per height band. Box-filtered levels of arbitrary size
    (the old renderer) gave -0.09 to +0.10 px depending on the size."""
    cam = CameraModel.from_fov()
    renderer = FloorRenderer(MAP, cam, seed=5, noise_sigma=0.0)
    detector = MarkerDetector(MAP, cam)
    for band, heights in (("20-30 px", (2.2, 3.2)), ("30-45 px", (1.45, 2.1)),
                          ("45-60 px", (1.1, 1.4))):
        rad = []
        for D, r in random_downward_poses(12, seed=9, height=heights, xy_half_range=0.6,
                                          tilt_sigma_rad=0.1):
            truth = markers_fully_in_view(MAP, cam, D, r)
            det = detector.detect(renderer.render(D, r))
            seen = [m for m in truth if m in set(det.ids.tolist())]
            got = {int(i): c for i, c in zip(det.ids, det.corners)}
            rad.extend(radial_corner_errors(np.array([got[m] for m in seen]).reshape(-1, 4, 2),
                                            np.array([truth[m] for m in seen]).reshape(-1, 4, 2)))
        rad = np.array(rad)
        print(f"{band}: radial corner error {rad.mean():+.4f} px over {rad.size} corners")
        assert rad.size >= 100, band
        assert abs(rad.mean()) < 0.015, band


def test_radial_corner_errors_sign_and_size():
    """A square scaled up by 1 % about its centre: every corner 1 % of its centre distance
    outward (positive); a shift moves corners but has zero radial mean."""
    true = np.array([[[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]]])
    big = 20.0 + 1.01 * (true - 20.0)
    np.testing.assert_allclose(radial_corner_errors(big, true), 0.01 * np.sqrt(200.0))
    assert abs(radial_corner_errors(true + [0.3, -0.2], true).mean()) < 1e-12
