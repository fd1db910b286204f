"""The simulator's camera (sim/render.py): perspective, determinism, distortion, blur, bad input."""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.sim.render import (CameraRealism, CameraSettings, FloorRenderer, Motion,
                                         camera_pose_from_body, drop_frame,
                                         markers_fully_in_view, radial_corner_errors,
                                         random_downward_poses, realistic_frames)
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


# ---- camera realism ------------------------------------------------------------------------
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "real"
SWARMATHON = REAL / "apriltag_swarmathon"


def test_ideal_realism_renders_todays_images_bit_for_bit():
    """``CameraRealism.ideal()`` (and the legacy keyword arguments) is the renderer as it was:
    the same pixels, with and without motion blur and distortion, and its draw takes nothing
    from the generator."""
    poses = random_downward_poses(3, seed=2)
    mot = Motion(np.array([0.5, 0.2, 0.1]), np.array([1.0, 0.0, 0.0]), 0.01)
    for cam in (CameraModel.from_fov(), CameraModel.from_fov(D=[-0.25, 0.07, 0.001, 0, 0])):
        for kw, ideal in (({}, CameraRealism.ideal()),
                          ({"noise_sigma": 0.0, "blur": False}, CameraRealism.ideal(0.0, 0.0)),
                          ({"noise_sigma": 3.0, "floor": 100.0},
                           CameraRealism.ideal(3.0, floor=100.0))):
            a, b = FloorRenderer(MAP, cam, seed=4, **kw), FloorRenderer(MAP, cam, seed=4,
                                                                       realism=ideal)
            assert b.camera is cam and not b.is_dropped(0)
            for D, r in poses:
                np.testing.assert_array_equal(a.render(D, r, frame=1), b.render(D, r, frame=1))
                np.testing.assert_array_equal(a.render(D, r, motion=mot, frame=2),
                                              b.render(D, r, motion=mot, frame=2))
    rng = np.random.default_rng(3)
    before = rng.bit_generator.state
    CameraRealism.ideal().draw(rng)
    assert rng.bit_generator.state == before


def test_realistic_draw_is_seeded_and_within_its_ranges():
    real = CameraRealism.realistic()
    draws = [real.draw(np.random.default_rng(s)) for s in range(200)]
    assert real.draw(np.random.default_rng(7)) == draws[7]
    for f in ("noise_sigma", "shot_noise", "blur_sigma_px", "exposure_s", "floor", "black",
              "white", "gain_drift", "vignetting", "gradient"):
        lo, hi = getattr(real, f)
        vals = np.array([getattr(d, f) for d in draws])
        assert np.all((vals >= lo) & (vals <= hi)), f
        assert vals.std() > 0.2 * (hi - lo) / np.sqrt(12.0) or hi == lo, f
    models = [d.distortion_model for d in draws]
    assert 60 < models.count("plumb_bob") < 140 and models.count("equidistant") > 60
    shadows = np.mean([d.shadow_depth > 0 for d in draws])
    assert 0.5 < shadows < 0.7
    assert all(d.jpeg_quality is not None and 80 <= d.jpeg_quality <= 95 for d in draws)
    assert all(d.black < d.white and not d.check() for d in draws)
    # the renderer draws from its seed and takes pictures with the drawn lens
    cam = CameraModel.from_fov()
    r = FloorRenderer(MAP, cam, seed=5, realism=real)
    assert r.settings == FloorRenderer(MAP, cam, seed=5, realism=real).settings
    assert r.settings != FloorRenderer(MAP, cam, seed=6, realism=real).settings
    assert r.camera.is_distorted and r.camera.distortion_model == r.settings.distortion_model
    for lens in ("plumb_bob", "equidistant"):
        c = replace(r.settings, distortion_model=lens, D=(0.0, 0.0, 0.0, 0.0)).camera(cam)
        np.testing.assert_array_equal(c.K[:2, 2], cam.K[:2, 2])
        # the image's side edge stays at the pinhole's 45 deg (theta = r / f for equidistant)
        edge = c.project(np.array([[1.0, 0.0, 1.0]]))[0, 0] - c.cx
        assert abs(edge - 320.0) < 1e-6 if lens == "equidistant" else abs(edge - 320.0) < 1e-9
    assert r.motion(np.zeros(3), np.ones(3)).exposure_s == r.settings.exposure_s


def test_realism_bad_input_errors():
    cam = CameraModel.from_fov()
    real = CameraRealism.realistic()
    with pytest.raises(ConfigError, match="already has lens distortion"):
        FloorRenderer(MAP, CameraModel.from_fov(D=[-0.1, 0, 0, 0, 0]), realism=real)
    # without drawn distortion a distorted camera is fine
    nodist = replace(real, distortion_models=())
    assert FloorRenderer(MAP, CameraModel.from_fov(D=[-0.1, 0, 0, 0, 0]),
                         realism=nodist).camera.is_distorted
    with pytest.raises(ConfigError, match="not both"):
        FloorRenderer(MAP, cam, noise_sigma=3.0, realism=real)
    with pytest.raises(ConfigError, match="upper bound"):
        replace(real, noise_sigma=(3.0, 1.0)).draw(np.random.default_rng(0))
    with pytest.raises(ConfigError, match="drop_probability"):
        FloorRenderer(MAP, cam, realism=CameraSettings(drop_probability=1.5))
    with pytest.raises(ConfigError, match="jpeg_quality"):
        FloorRenderer(MAP, cam, realism=CameraSettings(jpeg_quality=0))
    with pytest.raises(ConfigError, match=r"\[0, 1\)"):
        FloorRenderer(MAP, cam, realism=CameraSettings(vignetting=1.2))


def test_dropped_frames_follow_one_seeded_rule():
    """The per-frame rule: a Bernoulli draw of drop_probability; none without it (and then no
    draw at all); the renderer's answer for a frame depends on (seed, frame) only."""
    rng = np.random.default_rng(1)
    state = rng.bit_generator.state
    assert not any(drop_frame(rng, 0.0) for _ in range(100))
    assert rng.bit_generator.state == state
    n, p = 20000, 0.01
    drops = sum(drop_frame(rng, p) for _ in range(n))
    assert abs(drops - n * p) < 4.0 * np.sqrt(n * p * (1 - p))
    cam = CameraModel.from_fov()
    settings = CameraSettings(drop_probability=0.05)
    r = FloorRenderer(MAP, cam, seed=3, realism=settings)
    forward = [r.is_dropped(k) for k in range(4000)]
    backward = [r.is_dropped(k) for k in reversed(range(4000))][::-1]
    assert forward == backward
    assert abs(sum(forward) - 200) < 4.0 * np.sqrt(4000 * 0.05 * 0.95)
    assert forward != [FloorRenderer(MAP, cam, seed=4, realism=settings).is_dropped(k)
                       for k in range(4000)]


def test_brightness_drift_vignetting_and_shadow():
    """On a bare floor (camera looking up: nothing in view): the frame mean follows the
    auto-exposure gain, the corners lose ``vignetting`` of the light, a shadow darkens one side
    by its depth."""
    cam = CameraModel.from_fov()
    up = (np.eye(3), np.array([0.0, 0.0, 1.0]))
    drift = CameraSettings(noise_sigma=0.0, blur_sigma_px=0.0, gain_drift=0.1,
                           gain_period_frames=100.0, gain_jitter=0.01, offset_jitter=1.0)
    r = FloorRenderer(MAP, cam, seed=1, realism=drift)
    means = np.array([r.render(*up, frame=k).mean() for k in range(0, 100, 5)])
    expected = 120.0 * (1 + 0.1 * np.sin(2 * np.pi * np.arange(0, 100, 5) / 100.0))
    assert np.all(np.abs(means - expected) < 120.0 * 0.04 + 4.0)
    assert means.max() - means.min() > 20.0
    np.testing.assert_array_equal(r.render(*up, frame=7), r.render(*up, frame=7))
    vig = FloorRenderer(MAP, cam, realism=CameraSettings(noise_sigma=0.0, blur_sigma_px=0.0,
                                                         vignetting=0.3)).render(*up)
    assert abs(float(vig[240, 320]) - 120.0) <= 1.0
    assert abs(float(vig[0, 0]) - 120.0 * 0.7) <= 1.5
    shadow = CameraSettings(noise_sigma=0.0, blur_sigma_px=0.0, shadow_depth=0.5,
                            shadow_angle=0.0, shadow_offset=0.0, shadow_soft_px=4.0)
    img = FloorRenderer(MAP, cam, realism=shadow).render(*up).astype(float)
    assert abs(img[:, :250].mean() - 120.0) < 1.0          # lit side (left of the line)
    assert abs(img[:, 390:].mean() - 60.0) < 1.0           # shadowed side


def _noise_dn(image: np.ndarray) -> float:
    """Immerkaer's noise estimate [DN] (a 3x3 Laplacian difference, robust to the scene)."""
    M = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], float)
    H, W = image.shape
    s = np.abs(cv2.filter2D(image.astype(float), -1, M))[1:-1, 1:-1].sum()
    return s * np.sqrt(np.pi / 2.0) / (6.0 * (W - 2) * (H - 2))


def _edge_spread_px(image: np.ndarray, quads: np.ndarray) -> float:
    """Median spread [px] (second moment of the positive gradient) of profiles across the
    tags' outer edges, between 30 and 70 % of each edge: the blur a corner detector sees
    (optics, motion, pixel integration, JPEG)."""
    f = image.astype(np.float32)
    s = np.linspace(-3.0, 3.0, 61)
    mid = 0.5 * (s[1:] + s[:-1])
    out = []
    for q in np.asarray(quads, float).reshape(-1, 4, 2):
        c = q.mean(0)
        for k in range(4):
            a, b = q[k], q[(k + 1) % 4]
            e = (b - a) / np.linalg.norm(b - a)
            n = np.array([e[1], -e[0]])
            n = n if np.dot(0.5 * (a + b) - c, n) > 0 else -n
            for t in np.linspace(0.3, 0.7, 5):
                pts = ((a + t * (b - a))[None] + s[:, None] * n[None]).astype(np.float32)
                prof = cv2.remap(f, pts[:, None, 0].copy(), pts[:, None, 1].copy(),
                                 cv2.INTER_LINEAR)[:, 0]
                g = np.maximum(np.diff(prof), 0.0)
                if g.sum() < 20:
                    continue
                m = (g * mid).sum() / g.sum()
                out.append(np.sqrt((g * (mid - m) ** 2).sum() / g.sum()))
    return float(np.median(out))


def _realistic_frames(n_runs: int = 6, per_run: int = 5):
    mm = MarkerMap.grid(21, 21, 0.5, 0.2)
    return mm, realistic_frames(mm, CameraModel.from_fov(), n_runs, per_run)


def test_realistic_corner_noise_after_detection():
    """Corner error of the detector against the true corners on realistic frames (noise,
    blur, motion over 5-20 ms, light, lens, JPEG). Measured: median 0.09 px, rms 0.14 px,
    p95 0.25 px (AprilTag 3 on the same frames: median 0.22 px). The image effects at the
    levels measured on real photographs (test below) give less than the 0.3-1 px corner noise
    real systems show; the rest comes from outside the image model (print and flatness of
    the tags, calibration residuals), see the docstring of ``CameraRealism.realistic``."""
    mm, frames = _realistic_frames()
    errs, n_truth = [], 0
    for r, image, D, p in frames:
        truth = markers_fully_in_view(mm, r.camera, D, p, min_edge_px=20.0)
        det = MarkerDetector(mm, r.camera).detect(image)
        got = {int(i): c for i, c in zip(det.ids, det.corners)}
        n_truth += len(truth)
        errs += [np.linalg.norm(got[m] - c, axis=1) for m, c in truth.items() if m in got]
    e = np.concatenate(errs)
    print(f"realistic corner error: median {np.median(e):.3f} px, rms "
          f"{np.sqrt((e ** 2).mean()):.3f} px, p95 {np.percentile(e, 95):.3f} px over "
          f"{len(errs)} markers of {n_truth}")
    assert n_truth >= 600
    assert 0.05 <= np.median(e) <= 0.2
    assert np.percentile(e, 95) < 0.5


@pytest.mark.skipif(not SWARMATHON.is_dir(), reason=f"{SWARMATHON} absent (real photographs)")
def test_realistic_images_look_like_the_real_photographs():
    """Noise (Immerkaer) and tag edge spread measured the same way on AprilTag 3's three
    real photographs (tags from its reference detections) and on realistic renders.
    Measured: photographs 2.3-2.8 DN and 0.73-0.77 px; renders (6 runs, each its own draw:
    JPEG quality takes away much of the noise, motion blur adds spread) 0.7-3.3 DN (median
    1.4) and 0.71-1.16 px (median 0.79); their
    medians must be within 1 DN and 0.1 px of the photographs' range."""
    real_noise, real_spread = [], []
    for jpg in sorted(SWARMATHON.glob("*.jpg")):
        image = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        quads = [np.array([float(x) for x in re.findall(r"[-\d.]+", line)[1:]]).reshape(4, 2)
                 - 0.5 for line in jpg.with_suffix(".txt").read_text().splitlines()]
        real_noise.append(_noise_dn(image))
        real_spread.append(_edge_spread_px(image, np.array(quads)))
    mm, frames = _realistic_frames(n_runs=6, per_run=1)
    noise, spread = [], []
    for r, image, D, p in frames:
        truth = markers_fully_in_view(mm, r.camera, D, p, min_edge_px=20.0)
        noise.append(_noise_dn(image))
        spread.append(_edge_spread_px(image, np.array(list(truth.values()))))
    print(f"photographs: noise {np.round(real_noise, 2)} DN, edge spread "
          f"{np.round(real_spread, 2)} px; realistic renders: noise {np.round(noise, 2)} DN, "
          f"edge spread {np.round(spread, 2)} px")
    assert all(2.0 <= v <= 3.0 for v in real_noise) and all(0.65 <= v <= 0.85
                                                          for v in real_spread)
    assert all(0.3 <= v <= 5.0 for v in noise) and all(0.5 <= v <= 1.3 for v in spread)
    assert min(real_noise) - 1.0 <= np.median(noise) <= max(real_noise) + 1.0
    assert min(real_spread) - 0.1 <= np.median(spread) <= max(real_spread) + 0.1


def test_realistic_frames_edge_px_gives_tags_of_that_size():
    """``realistic_frames(edge_px=(lo, hi))`` renders the map's tags with edges of about lo-hi
    px in the image centre (the heights f * size / edge), and refuses an empty range."""
    mm = MarkerMap.grid(21, 21, 0.5, 0.2)
    cam = CameraModel.from_fov()
    frames = realistic_frames(mm, cam, n_runs=2, per_run=2, edge_px=(10.0, 16.0))
    assert len(frames) == 4
    edges = []
    for renderer, image, D, r in frames:
        assert image.shape == (cam.height, cam.width) and image.dtype == np.uint8
        assert cam.fx * 0.2 / 16.0 <= r[2] <= cam.fx * 0.2 / 10.0
        truth = markers_fully_in_view(mm, renderer.camera, D, r, min_edge_px=1.0)
        edges += [float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).mean())
                  for c in truth.values()]
    print(f"edge_px=(10, 16): tag edges median {np.median(edges):.1f} px, "
          f"5-95 % {np.percentile(edges, 5):.1f}-{np.percentile(edges, 95):.1f} px")
    assert 10.0 <= np.median(edges) <= 16.0
    for bad in ((0.0, 10.0), (16.0, 10.0)):
        with pytest.raises(ConfigError):
            realistic_frames(mm, cam, n_runs=1, per_run=1, edge_px=bad)
