"""Tracking: measure the mapped markers where the previous frames say they are, without a
full-frame detection (issue 13, part 2).

Why not the filter's prediction
-------------------------------
Detection runs in worker processes, several frames at once in ``fiducial_ins run``, and the node
and the run must give identical odometry for the same bag. If the prior of frame k were the
filter's state after fusing frame k-1, detection would become serial with fusion: no parallel
workers in the run, and the node would have to hold frame k until k-1 is fused, or the prior
(and so the result) would depend on how late the fusion thread was. Instead the prior of frame k
is a deterministic function of the detection *results* of the frames before it in its chain:

* **keyframes** on a fixed schedule: frame i (the i-th image handed to detection, counted from
  0) is a keyframe when ``i % keyframe_interval == 0``, and also when the frame before it gave
  no camera pose (no marker, an error, a rejected image). A keyframe is a full-frame detection
  (ArucoDetector over the whole image, today's path, unchanged);
* between keyframes, frame k's prior is the camera pose solved from frame k-1's measured markers
  and the map (:func:`camera_pose`; the worker solves it and sends it back with the result),
  extrapolated at constant velocity from frame k-2's pose when frame k-2 is in the same chain
  (:func:`predict_pose`). The parent (:class:`TrackScheduler`) only forwards those poses with
  the job. Frames of one chain are therefore serial, chains run in parallel, and nothing depends
  on timing: the same images give the same priors whichever worker measured them and when.

Each mapped marker's corners are projected from the predicted pose (:func:`predict_quads`); the
quads that lie in the image are refined by the edge-line fit with a search window symmetric
about the prediction (:meth:`~.detector.MarkerDetector.track`), and each one is **verified**: the
code read in the refined quad must match the id's code within ``maxCorrectionBits`` of the
dictionary (5 cells for 36h11, at most the full-frame check's ``max_code_errors``), below half
the Hamming distance between any two codes, so a quad landing on another marker cannot pass as
the predicted id. The same frame (in the same job, so still deterministic) falls back to a
full-frame detection when

* a prediction's corner uncertainty exceeds ``max_uncertainty_cells`` code cells (the
  uncertainty is ``motion_fraction`` of the marker's predicted image motion since frame k-1
  plus half a pixel: constant velocity is assumed good to that fraction of one frame's motion;
  with only one previous pose in the chain the prediction is that pose, and the verification
  alone decides), or
* with only one previous pose (the frame after a keyframe: no velocity yet), the search finds
  nothing. A constant-position prediction is off by a frame's motion, at 1 m/s and 30 Hz
  over the 0.2 m tags 1.3 code cells at any height, beyond the refinement's symmetric
  window (0.7 cell; it cannot be wider than the one-cell black border), so such a frame
  used to fall back every time. Now required markers, the largest and then the farthest
  apart, are first searched for (until ``search_markers`` (3) are found, of at most twice as
  many tried) within ``search_cells`` (3)
  code cells by normalised cross-correlation with their own pattern drawn at the predicted
  quad (:meth:`~.detector.MarkerDetector.search_shift`, on the region only, reduced to cells
  of 2.5-5 px; 0.02-0.2 ms a marker), their shifted quads refined and verified, and the
  camera pose of those verified (:func:`camera_pose`) predicts every marker again, which is
  then tracked as any frame without a velocity (bench_tracking: the 5 fall-backs of 100
  frames at each height tracked, every required marker found and the corner errors
  against the truth those of the full frames'), or
* a marker predicted in view (all corners a code cell inside the image, facing the camera,
  edges above ``vision.min_edge_px``) is not verified, unless frame k-1 also predicted it in
  view and did not find it (an occluded or damaged marker does not force every frame to a full
  detection).

With ``vision.tracking: false`` no prior is sent and every frame is a full-frame detection, the
results equal to those before tracking existed. No rclpy here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from ..errors import ConfigError
from .camera import CameraModel
from .detector import _NEXT, _all, _max, _min, _sum
from .markers import MarkerMap

__all__ = ["TrackingConfig", "CameraPose", "TrackPrior", "TrackInfo", "TrackScheduler",
           "MarkerTable", "camera_pose", "predict_pose", "predict_quads"]


@dataclass(frozen=True)
class TrackingConfig:
    """``enabled``: track between keyframes (module docstring); ``keyframe_interval``: a
    full-frame detection every this many frames (1: every frame, as with tracking off; 20 by
    measurement: detection CPU per image on the default bag 3.1 / 2.7 / 2.4 ms at 10 / 20 / 30
    against 6.3 ms without tracking, and the run reads ahead three intervals per worker);
    ``motion_fraction``: how far off [fraction of one frame's predicted corner motion] a
    constant-velocity prediction is assumed to be; ``max_uncertainty_cells``: fall back to a
    full-frame detection when a predicted corner's uncertainty exceeds this many code cells;
    ``search_cells``, ``search_markers``: without a velocity (the frame after a keyframe) the
    prediction is first corrected by searching this many code cells either way until this
    many markers are found (of at most twice as many tried; module docstring; 0: no search,
    the constant-position prediction as it is)."""

    enabled: bool = False
    keyframe_interval: int = 20
    motion_fraction: float = 0.1
    max_uncertainty_cells: float = 0.7
    search_cells: float = 3.0
    search_markers: int = 3

    def __post_init__(self) -> None:
        if int(self.keyframe_interval) < 1 or not (self.motion_fraction >= 0) \
                or not (self.max_uncertainty_cells > 0) or not (self.search_cells >= 0) \
                or int(self.search_markers) < 1:
            raise ConfigError(f"tracking config: need keyframe_interval >= 1, motion_fraction "
                              f">= 0, max_uncertainty_cells > 0, search_cells >= 0 and "
                              f"search_markers >= 1; got {self}")


class CameraPose(NamedTuple):
    """The camera pose of one frame: ``x_C = R_CG x_G + t_C`` (R_CG (3, 3), t_C (3,) [m]) at
    stamp t [s]."""

    t: float
    R_CG: np.ndarray
    t_C: np.ndarray


class TrackPrior(NamedTuple):
    """What a job carries with tracking on: ``poses`` (frame k-1's and, if in the same chain,
    k-2's :class:`CameraPose`, newest first; empty for a keyframe) and ``excused`` (ids frame
    k-1 predicted in view and did not find: not finding them again forces no fallback)."""

    poses: tuple
    excused: tuple = ()


class TrackInfo(NamedTuple):
    """What the worker sends back with a tracked or keyframe result: the frame's camera pose
    (None: fewer than one verified marker or a bad fit), ``unseen`` (ids predicted in view and
    not found) and ``mode``: ``"keyframe"``, ``"tracked"`` or ``"fallback"`` (tracking was tried
    and the frame was detected in full)."""

    pose: CameraPose | None
    unseen: tuple
    mode: str


class MarkerTable:
    """The mapped markers as arrays: ids (M,), corners in G (M, 4, 3) in OpenCV order, unit
    normals, centres (M, 3) and the centre-to-corner distance (M,) [m]."""

    def __init__(self, marker_map: MarkerMap) -> None:
        ids = sorted(int(i) for i in marker_map.markers)
        self.ids = np.array(ids, int)
        self.corners_G = np.array([marker_map.markers[i].corners_G() for i in ids],
                                  float).reshape(-1, 4, 3)
        self.normals_G = np.array([np.asarray(marker_map.markers[i].R_GM, float)[:, 2]
                                   for i in ids]).reshape(-1, 3)
        self.centres_G = self.corners_G.mean(1)
        self.radius = np.sqrt(((self.corners_G - self.centres_G[:, None]) ** 2).sum(-1)).max(1)
        self.row = {i: k for k, i in enumerate(ids)}
        # for predict_quads' first screening of every marker: the centres as rows (3, M)
        # (contiguous per coordinate) and each normal's offset n . c (M,)
        self.centres_GT = np.ascontiguousarray(self.centres_G.T)
        self.normal_offsets = (self.normals_G * self.centres_G).sum(1)


_MAX_POSE_RMS_PX = 3.0      # a frame pose fitting its corners worse than this is no prior
_EYE3 = np.eye(3)


def camera_pose(camera: CameraModel, table: MarkerTable, t: float, ids: Sequence[int],
                corners: np.ndarray, xn: np.ndarray | None = None) -> CameraPose | None:
    """The camera pose that best reprojects the measured ``corners`` (n, 4, 2) [px] of the
    mapped markers ``ids`` (cv2 SQPnP on the undistorted normalised corners, all markers
    together), or None when there are none or the fit's RMS reprojection error exceeds 3 px (a
    misplaced map entry, a wrong corner). ``xn``: the corners' normalised coordinates when the
    caller has them (a measured frame's ``corners_n``, the same numbers)."""
    rows = [table.row[i] for i in ids if i in table.row]
    if not rows or len(rows) != len(ids):
        return None
    if xn is None:
        from .measurement import normalized_points
        xn = normalized_points(camera, np.asarray(corners, float).reshape(-1, 4, 2))
    xn = np.ascontiguousarray(xn, float).reshape(-1, 2)
    X = table.corners_G[rows].reshape(-1, 3)
    try:
        ok, rvec, tvec = cv2.solvePnP(X, xn, _EYE3, None, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok or not all(map(math.isfinite, rvec.ravel().tolist() + tvec.ravel().tolist())):
        return None
    R_CG = cv2.Rodrigues(rvec)[0]
    t_C = tvec.reshape(3)
    p = X @ R_CG.T + t_C
    if np.logical_or.reduce(p[:, 2] <= 1e-6, None):
        return None
    err = (p[:, :2] / p[:, 2:] - xn) * camera._focal                  # (fx, fy)
    if math.sqrt(float(np.dot(err.ravel(), err.ravel())) / p.shape[0]) > _MAX_POSE_RMS_PX:
        return None
    return CameraPose(float(t), R_CG, t_C)


def predict_pose(poses: Sequence[CameraPose], t: float) -> tuple[CameraPose, bool]:
    """The camera pose at ``t`` from the chain's last poses (newest first): constant velocity
    in SE(3) from the last two (the relative motion scaled by the ratio of the stamp gaps), or
    the last pose when there is one. Returns (pose, whether a velocity was used)."""
    p1 = poses[0]
    if len(poses) < 2 or not poses[1].t < p1.t < t:
        return CameraPose(float(t), p1.R_CG, p1.t_C), False
    p2 = poses[1]
    s = (t - p1.t) / (p1.t - p2.t)
    R_d = p1.R_CG @ p2.R_CG.T
    t_d = p1.t_C - R_d @ p2.t_C
    R_s = cv2.Rodrigues(cv2.Rodrigues(R_d)[0] * s)[0]
    return CameraPose(float(t), R_s @ p1.R_CG, R_s @ p1.t_C + s * t_d), True


class Prediction(NamedTuple):
    """:func:`predict_quads`: per candidate marker its id, predicted corners (n, 4, 2) [px],
    corner uncertainty (n,) [px] (NaN, unknown, without a velocity), one code cell (n,) [px]
    and whether it
    must be found (``required``: well inside the image and not excused)."""

    ids: np.ndarray
    quads: np.ndarray
    uncertainty: np.ndarray
    cell_px: np.ndarray
    required: np.ndarray


def predict_quads(camera: CameraModel, table: MarkerTable, poses: Sequence[CameraPose], t: float,
                  cells: int, min_edge_px: float, max_view_angle_deg: float,
                  motion_fraction: float, excused: Sequence[int] = ()) -> Prediction:
    """Every mapped marker's corners projected from the pose predicted for ``t``
    (:func:`predict_pose`); kept: in front of the camera, facing it within
    ``max_view_angle_deg``, all corners 2 px inside the image, shortest edge at least
    ``min_edge_px``. ``cells``: code cells across the black square (bits + 2)."""
    pose, moving = predict_pose(poses, t)
    R, tc = pose.R_CG, pose.t_C
    # markers whose centre is in front, facing the camera and within a marker's reach of the
    # image; then their corners. The screening of every mapped marker is per coordinate row
    # (3, M) (the range's sum over the rows adds x x, y y and z z in that order), and the
    # facing test n_C . c_C = n_G . (c_G - camera_G) is one product with the map's normals
    # (comparisons with NaN give False without a warning)
    cT = R @ table.centres_GT + tc[:, None]                                # (3, M)
    z = cT[2]
    facing = np.matmul(table.normals_G, R.T @ tc) + table.normal_offsets <= \
        -math.cos(math.radians(max_view_angle_deg)) * np.sqrt(_sum(cT * cT, 0))
    near = (facing & (z > 1e-3)).nonzero()[0]
    zn = z[near]
    c_uv = camera.project_columns(cT[:, near], in_front=True)
    reach = table.radius[near] / zn * max(camera.fx, camera.fy)
    size = np.array([camera.width, camera.height], float)
    k = near[_all((c_uv > -reach) & (c_uv < size[:, None] + reach), 0)]
    X = table.corners_G[k].reshape(-1, 3)                                  # (4n, 3)
    p = X @ R.T + tc
    if moving:          # the corners from frame k-1's pose too, in the same projection
        p1 = poses[0]
        uv_both = camera.project(np.concatenate((p, X @ p1.R_CG.T + p1.t_C)))
        uv_k, uv_last = uv_both[:p.shape[0]].reshape(-1, 4, 2), uv_both[p.shape[0]:]
    else:
        uv_k = camera.project(p).reshape(-1, 4, 2)
    d = uv_k - uv_k.take(_NEXT, axis=1)
    edges = np.sqrt(_sum(d * d, -1))                                       # (n, 4)
    lo, hi = _min(uv_k, 1), _max(uv_k, 1)                                  # (n, 2)
    cell = _sum(edges, 1) / 4 / cells                # (np.mean's numbers, without its call)
    if moving:
        d = uv_k - uv_last.reshape(-1, 4, 2)
        unc = 0.5 + motion_fraction * _max(np.sqrt(_sum(d * d, -1)), 1)
    else:
        unc = np.full(k.size, np.nan)
    margin = (cell + 2.0)[:, None]          # a code cell (and 2 px) inside the image
    deep = _all(lo >= margin - 0.5, 1) & _all(hi <= (size - 0.5) - margin, 1)
    # kept: every corner in front and 2 px inside the image, the shortest edge long enough
    keep = (_all(p[:, 2].reshape(-1, 4) > 1e-3, 1) & (_min(edges, 1) >= min_edge_px)
            & _all(lo >= 1.5, 1) & _all(hi <= size - 2.5, 1))
    if not _all(keep, None):
        k, uv_k, unc, cell, deep = k[keep], uv_k[keep], unc[keep], cell[keep], deep[keep]
    ids = table.ids[k]
    required = deep & ~np.isin(ids, np.asarray(list(excused), int)) if len(excused) else deep
    return Prediction(ids, uv_k, unc, cell, required)


class TrackScheduler:
    """The parent's side of tracking (module docstring): numbers the frames handed to
    detection, decides which are keyframes and builds each tracked frame's
    :class:`TrackPrior` from the results of the frames before it.

    ``next_frame()`` -> index i of the next frame; ``depends_on(i)`` -> the frame whose result
    i's prior needs (None: i is a keyframe or tracking is off); ``prior(i)`` -> the job's
    ``track`` argument (None with tracking off; call it only once ``depends_on(i)``'s result
    was recorded, i.e. ``ready(i)``), then ``sent(i)`` once the job is out; ``record(i,
    info)`` with the :class:`TrackInfo` of frame i's result (None: no result, an error or a
    rejected image). Frames are recorded in any order (chains run in
    parallel); a result is kept until the priors that need it were built.
    ``counts``: frames by mode (keyframe, tracked, fallback)."""

    def __init__(self, config: TrackingConfig) -> None:
        self.config = config
        self._next = 0
        self._info: dict[int, TrackInfo | None] = {}
        self.counts = {"keyframe": 0, "tracked": 0, "fallback": 0}

    @property
    def enabled(self) -> bool:
        return bool(self.config.enabled) and int(self.config.keyframe_interval) > 1

    @property
    def upcoming(self) -> int:
        """The index :meth:`next_frame` gives next."""
        return self._next

    def next_frame(self) -> int:
        i = self._next
        self._next += 1
        return i

    def depends_on(self, i: int) -> int | None:
        if not self.enabled or i % int(self.config.keyframe_interval) == 0:
            return None
        return i - 1

    def ready(self, i: int) -> bool:
        """Frame i's prior can be built now."""
        d = self.depends_on(i)
        return d is None or d in self._info

    def prior(self, i: int) -> TrackPrior | None:
        if not self.enabled:
            return None
        d = self.depends_on(i)
        if d is None:
            return TrackPrior(())
        last = self._info.get(d)
        before = self._info.get(d - 1) if self.depends_on(d) is not None else None
        if last is None or last.pose is None:
            return TrackPrior(())                   # forced keyframe
        poses = (last.pose,)
        if before is not None and before.pose is not None:
            poses = (last.pose, before.pose)
        return TrackPrior(poses, tuple(last.unseen))

    def sent(self, i: int) -> None:
        """Frame i was handed to detection with :meth:`prior`'s answer: what no later prior of
        its chain needs is dropped (frame i - 2; and i - 1 when frame i + 1 is a keyframe).
        Only within i's chain: a keyframe sent while the chain before it still runs (the
        run's chains are in parallel) leaves that chain's results alone."""
        if self.depends_on(i) is None:
            return                                  # a keyframe used nothing
        if self.depends_on(i - 1) is not None:      # i - 2 is in i's chain
            self._info.pop(i - 2, None)
        if self.depends_on(i + 1) is None:
            self._info.pop(i - 1, None)

    def record(self, i: int, info: TrackInfo | None) -> None:
        if not self.enabled:
            return
        if info is not None:
            self.counts[info.mode] = self.counts.get(info.mode, 0) + 1
        if self.depends_on(i + 1) is not None:      # the last frame of a chain: not needed
            self._info[i] = info
