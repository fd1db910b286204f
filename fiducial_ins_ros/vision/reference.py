"""Another detector's detections as a reference: AprilTag 3's text output, and matching.

AprilTag 3 (``apriltag_detector``, pupil-apriltags) gives corners in its own order and at
pixel-corner coordinates; :data:`APRILTAG_TO_OPENCV` and the 0.5 px shift turn them into
OpenCV's ArUco order (TL, TR, BR, BL of the printed marker) and pixel-centre convention, which
the detector uses. On cv2-generated tags AprilTag 3's corner 0 is cv2's corner 1 (a mirror
order, checked on real photographs in test/vision/test_real_data.py). numpy only.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

__all__ = ["APRILTAG_TO_OPENCV", "apriltag_corners_to_opencv", "read_apriltag_reference",
           "match_reference"]

APRILTAG_TO_OPENCV = [1, 0, 3, 2]
"""OpenCV corner k is AprilTag 3's corner APRILTAG_TO_OPENCV[k]."""


def apriltag_corners_to_opencv(corners: np.ndarray) -> np.ndarray:
    """AprilTag 3 corners (..., 4, 2) [px, its order, pixel-corner convention] in OpenCV's
    order and pixel-centre convention."""
    return np.asarray(corners, float)[..., APRILTAG_TO_OPENCV, :] - 0.5


def read_apriltag_reference(path: Path) -> list[tuple[int, np.ndarray]]:
    """AprilTag 3's detections in a text file, one tag a line ``id, (x0 y0), ..., (x3 y3)``
    (the layout of AprilRobotics/apriltag's test data): (id, corners (4, 2)) in OpenCV's order
    and convention. Lines that are not 9 numbers are skipped."""
    out = []
    for line in Path(path).read_text().splitlines():
        nums = [float(x) for x in re.findall(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?", line)]
        if len(nums) == 9:
            out.append((int(nums[0]), apriltag_corners_to_opencv(np.reshape(nums[1:], (4, 2)))))
    return out


def match_reference(ids, corners: np.ndarray, reference: list[tuple[int, np.ndarray]]
                    ) -> list[tuple[int, int]]:
    """Pairs (reference index, detection index): same id and centres within a quarter of the
    reference tag's mean edge, the nearest detection first, each detection used once (ids can
    repeat within an image)."""
    ids = np.asarray(ids).ravel()
    corners = np.asarray(corners, float).reshape(-1, 4, 2)
    centres = corners.mean(axis=1)
    pairs, used = [], set()
    for k, (rid, rc) in enumerate(reference):
        edge = np.linalg.norm(rc - np.roll(rc, 1, axis=0), axis=1).mean()
        d = np.linalg.norm(centres - rc.mean(axis=0), axis=1)
        cand = [j for j in np.nonzero(ids == rid)[0] if j not in used and d[j] < 0.25 * edge]
        if cand:
            j = int(min(cand, key=lambda i: d[i]))
            used.add(j)
            pairs.append((k, j))
    return pairs
