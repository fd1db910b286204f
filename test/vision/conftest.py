"""Shared fixtures for the vision tests: a dense floor map, the default camera, rendered frames."""
from __future__ import annotations

from pathlib import Path

import pytest

from fiducial_ins_ros.sim.render import FloorRenderer, random_downward_poses
from fiducial_ins_ros.vision.camera import CameraModel
from fiducial_ins_ros.vision.markers import MarkerMap

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "real"


@pytest.fixture(scope="session")
def dense_map() -> MarkerMap:
    """21 x 21 AprilTag 36h11 markers of 0.2 m, 0.5 m apart: 5 to 60 in view from 0.5-4 m."""
    return MarkerMap.grid(21, 21, 0.5, 0.2)


@pytest.fixture(scope="session")
def camera() -> CameraModel:
    return CameraModel.from_fov(640, 480, 90.0)


@pytest.fixture(scope="session")
def rendered_frames(dense_map, camera):
    """60 rendered frames: list of (image, D_CG, r_G_CG)."""
    renderer = FloorRenderer(dense_map, camera, seed=11)
    return [(renderer.render(D, r), D, r) for D, r in random_downward_poses(60, seed=5)]
