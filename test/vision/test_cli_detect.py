"""``fiducial_ins detect`` and ``fiducial_ins make-map`` on a rendered image written to disk."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from fiducial_ins_ros.sim.render import FloorRenderer, markers_fully_in_view, true_corners_px
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.cli_detect import load_camera_info, main
from fiducial_ins_ros.vision.markers import MarkerMap

ROOT = Path(__file__).resolve().parents[2]
CAMERA_INFO = ROOT / "config" / "camera_info.yaml"
D_CG = np.diag([1.0, -1.0, -1.0])
R_G_CG = np.array([0.12, -0.08, 1.3])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("detect")
    map_path = tmp / "markers.yaml"
    assert main(["make-map", "--nx", "5", "--ny", "4", "--spacing", "0.5", "--size", "0.2",
                 "--first-id", "10", "--out", str(map_path)]) == 0
    mm = MarkerMap.load(map_path)
    cam = load_camera_info(CAMERA_INFO)
    image = FloorRenderer(mm, cam, seed=1).render(D_CG, R_G_CG)
    image_path = tmp / "frame.png"
    cv2.imwrite(str(image_path), image)
    return tmp, map_path, image_path, mm, cam


def test_default_camera_info_is_the_90_deg_camera():
    cam = load_camera_info(CAMERA_INFO)
    ref = CameraModel.from_fov(640, 480, 90.0)
    assert (cam.width, cam.height, cam.distortion_model) == (640, 480, "plumb_bob")
    np.testing.assert_allclose(cam.K, ref.K)
    assert not cam.is_distorted


def test_make_map_writes_the_grid(scene):
    _, map_path, _, mm, _ = scene
    assert sorted(mm.ids.tolist()) == list(range(10, 30))
    assert mm.dictionary == "DICT_APRILTAG_36h11" and mm.default_size == 0.2
    np.testing.assert_allclose(mm.markers[10].r_G_iG, [-1.0, -0.75, 0.0])
    np.testing.assert_allclose(mm.markers[29].r_G_iG, [1.0, 0.75, 0.0])
    assert MarkerMap.from_dict(yaml.safe_load(map_path.read_text())).markers.keys() == mm.markers.keys()


def test_make_map_rejects_a_grid_the_dictionary_cannot_hold(tmp_path, capsys):
    out = tmp_path / "m.yaml"
    assert main(["make-map", "--nx", "40", "--ny", "40", "--dictionary", "DICT_4X4_50",
                 "--out", str(out)]) == 1
    assert "DICT_4X4_50 has ids 0..49" in capsys.readouterr().err and not out.exists()
    assert main(["make-map", "--nx", "2", "--ny", "2", "--dictionary", "DICT_NOPE",
                 "--out", str(out)]) == 1
    assert "unknown marker dictionary" in capsys.readouterr().err


def test_detect_prints_the_true_ids_corners_and_positions(scene, capsys):
    tmp, map_path, image_path, mm, cam = scene
    out_png = tmp / "annotated.png"
    assert main(["detect", str(image_path), "--camera-info", str(CAMERA_INFO), "--markers",
                 str(map_path), "--annotate", str(out_png)]) == 0
    text = capsys.readouterr().out
    truth = markers_fully_in_view(mm, cam, D_CG, R_G_CG)
    ids, _, r_C = true_corners_px(mm, cam, D_CG, R_G_CG)
    r_true = {int(i): r for i, r in zip(ids, r_C)}
    printed = [int(m) for m in re.findall(r"^id (\d+): ok$", text, re.M)]
    assert len(truth) >= 6
    assert set(truth) <= set(printed) and set(printed) <= set(mm.ids.tolist())
    blocks = re.findall(r"^id (\d+): ok\n  corners \[px\] TL TR BR BL: (.*)\n  r_C \[m\]: (\S+) (\S+) "
                        r"(\S+) .*\n  sigma \[mm\] x y z: (\S+) (\S+) (\S+)", text, re.M)
    assert len(blocks) == len(printed)
    for mid, corners, x, y, z, sx, sy, sz in blocks:
        mid = int(mid)
        np.testing.assert_allclose([float(x), float(y), float(z)], r_true[mid], atol=0.01)
        assert all(0.0 < float(s) < 20.0 for s in (sx, sy, sz))
        if mid in truth:
            uv = np.array([[float(a), float(b)] for a, b in re.findall(r"\(([-\d.]+),([-\d.]+)\)",
                                                                          corners)])
            assert np.abs(uv - truth[mid]).max() < 0.5
    assert "rejections: none" in text
    annotated = cv2.imread(str(out_png))
    assert annotated is not None and annotated.shape == (480, 640, 3)
    assert np.any(annotated[..., 1] != annotated[..., 2])          # coloured overlays drawn


def test_detect_through_the_fiducial_ins_command(scene):
    """The registered subcommand, as a user runs it (a subprocess through cli.main)."""
    _, map_path, image_path, mm, cam = scene
    proc = subprocess.run([sys.executable, "-m", "fiducial_ins_ros.cli", "detect", str(image_path),
                           "--camera-info", str(CAMERA_INFO), "--markers", str(map_path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    printed = {int(m) for m in re.findall(r"^id (\d+): ok$", proc.stdout, re.M)}
    assert set(markers_fully_in_view(mm, cam, D_CG, R_G_CG)) <= printed


def test_detect_counts_unmapped_ids(scene, tmp_path, capsys):
    _, map_path, image_path, mm, _ = scene
    half = MarkerMap(mm.dictionary, mm.default_size,
                     {i: m for i, m in mm.markers.items() if i % 2 == 0})
    half_path = tmp_path / "half.yaml"
    half.save(half_path)
    assert main(["detect", str(image_path), "--camera-info", str(CAMERA_INFO), "--markers",
                 str(half_path)]) == 0
    text = capsys.readouterr().out
    printed = {int(m) for m in re.findall(r"^id (\d+): ok$", text, re.M)}
    assert printed and all(i % 2 == 0 for i in printed)
    n_unmapped = int(re.search(r"rejections: .*unmapped (\d+)", text).group(1))
    unmapped = [int(i) for i in re.search(r"unmapped ids \(ignored\): (.*)", text).group(1).split()]
    assert n_unmapped == len(unmapped) > 0 and all(i % 2 == 1 for i in unmapped)


def test_detect_errors_are_one_line(scene, tmp_path, capsys):
    _, map_path, image_path, _, _ = scene
    bad = tmp_path / "not_an_image.png"
    bad.write_text("hello")
    assert main(["detect", str(bad), "--camera-info", str(CAMERA_INFO), "--markers",
                 str(map_path)]) == 1
    assert "cannot decode image" in capsys.readouterr().err
    small = CameraModel.from_fov(320, 240).to_camera_info_dict()
    cam_path = tmp_path / "small.yaml"
    cam_path.write_text(yaml.safe_dump(small))
    assert main(["detect", str(image_path), "--camera-info", str(cam_path), "--markers",
                 str(map_path)]) == 1
    assert "camera info says 320x240" in capsys.readouterr().err
    assert main(["detect", str(image_path), "--camera-info", str(tmp_path / "missing.yaml"),
                 "--markers", str(map_path)]) == 1
    assert "cannot read camera info" in capsys.readouterr().err
