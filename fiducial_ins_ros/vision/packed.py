"""One image's measurement as a few arrays and lists: what a detection worker sends back, and
what :class:`~.measurement.MarkerMeasurer` fills in directly.

:class:`PackedFrame` holds one array of rows for all of an image's detections; the measurer
writes its solutions straight into those rows (``MarkerMeasurer.process_many_packed``), the
worker pickles it as it is (a small pickle: no dataclass and arrays per marker), and
:func:`unpack_frame` makes the :class:`~..core.measurements.MarkerFrame` and
:class:`FrameReport` of it where they are used, with the same numbers. :func:`pack_frame`
goes the other way, for objects made elsewhere. No rclpy, no cv2.
"""
from __future__ import annotations

import math
import operator
from collections import deque
from dataclasses import dataclass, fields
from itertools import repeat
from typing import Any, NamedTuple

import numpy as np

from ..core.measurements import MarkerFrame, MarkerObservation

__all__ = ["MarkerResult", "FrameReport", "PackedFrame", "pack_frame", "unpack_frame",
           "corner_blocks", "SOL", "SOL_COLUMNS", "ACCEPTED_ONLY"]


@dataclass(frozen=True)
class MarkerResult:
    """One detection and what became of it: status ``"ok"`` or a rejection reason."""

    marker_id: int
    corners: np.ndarray                 # (4, 2) px, OpenCV order
    status: str
    r_C_iC: np.ndarray | None = None    # (3,) [m]
    R_C: np.ndarray | None = None       # (3, 3) [m^2], for the corner sigma ``sigma_px``
    resid2_px2: float = math.nan        # the pose fit's sum of squared residuals [px^2]
    sigma_px: float = math.nan          # the corner sigma R_C was computed with [px]
    refined: bool = True                # the corners are edge-refined (else raw contour ones)


@dataclass(frozen=True)
class FrameReport:
    """What happened to one image: per-detection results, rejections counted by reason, timing."""

    t: float
    results: tuple[MarkerResult, ...]
    rejections: dict[str, int]
    unmapped_ids: tuple[int, ...] = ()
    error: str = ""                     # why the image was unusable (then rejections bad_image)
    detect_ms: float = 0.0
    measure_ms: float = 0.0
    track: Any = None                   # with tracking on: a .tracking.TrackInfo

    @property
    def n_accepted(self) -> int:
        return sum(r.status == "ok" for r in self.results)



#: Column ranges of a PackedFrame's ``sol`` rows.
SOL = {"r_C": slice(0, 3), "R_C": slice(3, 12), "r_G": slice(12, 15), "resid2": 15,
        "sigma": 16, "refined": 17, "R_CM": slice(18, 27), "R_GM": slice(27, 36),
        "pose_cov": slice(36, 72), "corners_n": slice(72, 80), "corners_cov": slice(80, 96),
        "size": 96}
SOL_COLUMNS = 97
#: The columns filled only for accepted detections (status ok); the others for every one with
#: a solution.
ACCEPTED_ONLY = ("r_G", "R_CM", "R_GM", "pose_cov", "corners_n", "corners_cov", "size")
_NO_CORNERS = np.zeros((0, 4, 2))
_BLOCK_ROWS, _BLOCK_COLS = (np.repeat(np.arange(8).reshape(4, 2), 2, axis=1).reshape(4, 2, 2),
                            np.tile(np.arange(8).reshape(4, 1, 2), (1, 2, 1)))


class PackedFrame(NamedTuple):
    """One image's :class:`MarkerFrame` and :class:`FrameReport` as a few arrays and lists.

    ids, status: per detection; corners (n, 4, 2) [px]; sol (n, SOL_COLUMNS): r_C_iC (3), R_C
    (9, row-major), r_G_iG (3), the fit's squared residual [px^2], the corner sigma R_C was
    computed with [px], 1.0 / 0.0 for edge-refined / raw corners, the marker's attitude R_CM (9),
    its mapped attitude R_GM (9), the pose covariance over [dphi, dt] (36), the corners as
    undistorted normalised coordinates (8), their 2 x 2 covariances (16) and the mapped edge
    size [m]; the first five for each detection with a solution (``has``), the rest
    (:data:`ACCEPTED_ONLY`) for the accepted ones, NaN otherwise (:data:`SOL` names the column ranges). The residuals travel
    back with the frame so that the corner noise is estimated where the frames are applied, in
    their order (:class:`~..vision.corner_noise.CornerNoiseEstimator`), whatever process
    measured them."""

    t: float
    ids: list
    status: list
    corners: np.ndarray
    sol: np.ndarray
    has: list
    rejections: dict
    unmapped_ids: tuple
    error: str = ""
    detect_ms: float = 0.0
    measure_ms: float = 0.0
    track: Any = None           # with tracking on: the frame's TrackInfo (vision.tracking)


def pack_frame(frame: MarkerFrame, report: FrameReport) -> PackedFrame:
    """``frame`` and ``report`` (as :class:`~..vision.measurement.MarkerMeasurer` gives them:
    one observation per result with status ok, in the results' order) as a PackedFrame."""
    results = report.results
    n = len(results)
    sol = np.full((n, SOL_COLUMNS), np.nan)
    has = [r.r_C_iC is not None for r in results]
    corners = np.array([r.corners for r in results], float) if n else _NO_CORNERS
    solved = [r for r in results if r.r_C_iC is not None]
    if solved:
        rows = [k for k in range(n) if has[k]]
        sol[rows, SOL["r_C"]] = np.array([r.r_C_iC for r in solved])
        sol[rows, SOL["R_C"]] = np.array([r.R_C for r in solved]).reshape(-1, 9)
        sol[rows, SOL["resid2"]] = [r.resid2_px2 for r in solved]
        sol[rows, SOL["sigma"]] = [r.sigma_px for r in solved]
        sol[rows, SOL["refined"]] = [1.0 if r.refined else 0.0 for r in solved]
    obs = frame.observations
    if obs:
        rows = [k for k, r in enumerate(results) if r.status == "ok"]
        sol[rows, SOL["r_G"]] = np.array([o.r_G_iG for o in obs])
        sol[rows, SOL["R_CM"]] = np.array([o.R_CM for o in obs]).reshape(-1, 9)
        sol[rows, SOL["R_GM"]] = np.array([o.R_GM for o in obs]).reshape(-1, 9)
        sol[rows, SOL["pose_cov"]] = np.array([o.pose_cov for o in obs]).reshape(-1, 36)
        sol[rows, SOL["corners_n"]] = np.array([o.corners_n for o in obs]).reshape(-1, 8)
        sol[rows, SOL["corners_cov"]] = np.array(
            [o.corners_cov for o in obs])[:, _BLOCK_ROWS, _BLOCK_COLS].reshape(-1, 16)
        sol[rows, SOL["size"]] = [o.size for o in obs]
    return PackedFrame(frame.t, [r.marker_id for r in results], [r.status for r in results],
                       corners, sol, has, report.rejections, report.unmapped_ids, report.error,
                       report.detect_ms, report.measure_ms, report.track)


def unpack_frame(p: PackedFrame) -> tuple[MarkerFrame, FrameReport]:
    """The :class:`MarkerFrame` and :class:`FrameReport` of a :class:`PackedFrame` (each
    result's arrays are views of the packed rows; the accepted ones' (8, 8) corner covariances
    are views of one array made for the frame). The columns are sliced and reshaped once for
    all rows and the scalars converted with ``tolist`` (per marker only the indexing and the
    objects: this ran at 10 us a marker, a sixth of a tracked frame at ~50 markers)."""
    corners, sol, has = p.corners, p.sol, p.has
    ids, status = p.ids, p.status
    n = len(ids)
    t = p.t
    if n == 0:
        return (MarkerFrame(t, ()), FrameReport(t, (), p.rejections, p.unmapped_ids, p.error,
                                                p.detect_ms, p.measure_ms, p.track))
    # each row's views made by iterating over the reshaped columns (list(a): the views a[k]
    # for every k in one call, cheaper than indexing per marker)
    r_C = list(sol[:, SOL["r_C"]])
    R_C = list(sol[:, SOL["R_C"]].reshape(n, 3, 3))
    corner_rows = list(corners)
    resid2 = sol[:, SOL["resid2"]].tolist()
    sigma = sol[:, SOL["sigma"]].tolist()
    refined = (sol[:, SOL["refined"]] > 0.5).tolist()
    ok = [k for k, st in enumerate(status) if st == "ok" and has[k]]
    obs: list[MarkerObservation] = []
    if ok:
        m = len(ok)
        cov = sol[:, SOL["corners_cov"]] if m == n else sol[ok, SOL["corners_cov"]]
        blocks = np.zeros((m, 8, 8))
        blocks[:, _BLOCK_ROWS, _BLOCK_COLS] = cov.reshape(m, 4, 2, 2)
        # views of sol's rows (as a row's slices are)
        r_G, R_CM = list(sol[:, SOL["r_G"]]), list(sol[:, SOL["R_CM"]].reshape(n, 3, 3))
        R_GM = list(sol[:, SOL["R_GM"]].reshape(n, 3, 3))
        pose_cov = list(sol[:, SOL["pose_cov"]].reshape(n, 6, 6))
        corners_n = list(sol[:, SOL["corners_n"]].reshape(n, 4, 2))
        size = sol[:, SOL["size"]].tolist()
        columns = (ids, r_C, R_C, r_G, R_CM, R_GM, pose_cov, corners_n, size)
        if m < n:
            columns = tuple([c[k] for k in ok] for c in columns)
        obs = _build(MarkerObservation, m, columns[:8] + (list(blocks), columns[8]))
    if not all(has):                   # MarkerResult's defaults where there is no solution
        r_C = [x if h else None for x, h in zip(r_C, has)]
        R_C = [x if h else None for x, h in zip(R_C, has)]
        resid2 = [x if h else math.nan for x, h in zip(resid2, has)]
        sigma = [x if h else math.nan for x, h in zip(sigma, has)]
        refined = [x if h else True for x, h in zip(refined, has)]
    results = tuple(_build(MarkerResult, n, (ids, corner_rows, status, r_C, R_C, resid2, sigma,
                                             refined)))
    return (MarkerFrame(t, tuple(obs)),
            FrameReport(t, results, p.rejections, p.unmapped_ids, p.error, p.detect_ms,
                        p.measure_ms, p.track))


def _build(cls, n: int, columns: tuple) -> list:
    """n instances of the frozen dataclass ``cls`` (no ``__post_init__``) from one list per
    field (all fields, in order): the objects ``cls(*row)`` makes, filled a field at a time
    (a slot through its descriptor, else the instance dict). The generated ``__init__`` of a
    frozen dataclass costs 1.6-2 us an object in per-field ``object.__setattr__`` calls: 0.19
    ms of a tracked frame at ~50 markers for MarkerResult and MarkerObservation together,
    about a third of that this way."""
    objs = [object.__new__(cls) for _ in range(n)]
    slots = _SLOTS.get(cls)
    if slots is not None:
        for put, values in zip(slots, columns):
            deque(map(put, objs, values), maxlen=0)
    else:
        dicts = [o.__dict__ for o in objs]
        for name, values in zip(_FIELDS[cls], columns):
            deque(map(operator.setitem, dicts, repeat(name, n), values), maxlen=0)
    return objs


_FIELDS = {c: tuple(f.name for f in fields(c)) for c in (MarkerResult, MarkerObservation)}
if any(hasattr(c, "__post_init__") for c in _FIELDS):      # _build would skip it
    raise TypeError("packed._build fills MarkerResult / MarkerObservation without __init__: "
                    "a __post_init__ needs the constructor")
# per slotted class: each field's slot descriptor's __set__
_SLOTS = {c: tuple(c.__dict__[name].__set__ for name in _FIELDS[c])
          for c in _FIELDS if "__slots__" in c.__dict__}


def corner_blocks(c: np.ndarray) -> np.ndarray:
    """The (8, 8) block-diagonal covariance of four corners from their 2 x 2 blocks (4, 2, 2)."""
    out = np.zeros((8, 8))
    b = c.reshape(4, 2, 2)
    for k in range(4):
        out[2 * k:2 * k + 2, 2 * k:2 * k + 2] = b[k]
    return out
