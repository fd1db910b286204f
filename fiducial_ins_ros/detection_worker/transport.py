"""What a detection worker sends back: one image's measurement as a few arrays and lists.

A :class:`~..vision.measurement.MarkerFrame` and its
:class:`~..vision.measurement.FrameReport` hold a dataclass and several arrays per marker;
pickled, at 9 markers they cost 0.13 ms in the worker and 60 us to unpickle here.
:func:`pack_frame` puts them into a :class:`PackedFrame` (one array of rows for all markers;
0.04 ms and 30 us with the unpacking) and :func:`unpack_frame` makes the two objects of it
again, with the same numbers. Nothing here depends on how the worker runs
(:mod:`.process`).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ..core.measurements import MarkerFrame, MarkerObservation
from ..vision.measurement import FrameReport, MarkerResult, corner_blocks

__all__ = ["PackedFrame", "pack_frame", "unpack_frame", "SOL_COLUMNS"]

#: Column ranges of a PackedFrame's ``sol`` rows.
_SOL = {"r_C": slice(0, 3), "R_C": slice(3, 12), "r_G": slice(12, 15), "resid2": 15,
        "sigma": 16, "refined": 17, "R_CM": slice(18, 27), "R_GM": slice(27, 36),
        "pose_cov": slice(36, 72), "corners_n": slice(72, 80), "corners_cov": slice(80, 96),
        "size": 96}
SOL_COLUMNS = 97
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
    size [m]; the first five for each detection with a solution (``has``), the rest for the
    accepted ones, NaN otherwise (:data:`_SOL` names the column ranges). The residuals travel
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
        sol[rows, _SOL["r_C"]] = np.array([r.r_C_iC for r in solved])
        sol[rows, _SOL["R_C"]] = np.array([r.R_C for r in solved]).reshape(-1, 9)
        sol[rows, _SOL["resid2"]] = [r.resid2_px2 for r in solved]
        sol[rows, _SOL["sigma"]] = [r.sigma_px for r in solved]
        sol[rows, _SOL["refined"]] = [1.0 if r.refined else 0.0 for r in solved]
    obs = frame.observations
    if obs:
        rows = [k for k, r in enumerate(results) if r.status == "ok"]
        sol[rows, _SOL["r_G"]] = np.array([o.r_G_iG for o in obs])
        sol[rows, _SOL["R_CM"]] = np.array([o.R_CM for o in obs]).reshape(-1, 9)
        sol[rows, _SOL["R_GM"]] = np.array([o.R_GM for o in obs]).reshape(-1, 9)
        sol[rows, _SOL["pose_cov"]] = np.array([o.pose_cov for o in obs]).reshape(-1, 36)
        sol[rows, _SOL["corners_n"]] = np.array([o.corners_n for o in obs]).reshape(-1, 8)
        sol[rows, _SOL["corners_cov"]] = np.array(
            [o.corners_cov for o in obs])[:, _BLOCK_ROWS, _BLOCK_COLS].reshape(-1, 16)
        sol[rows, _SOL["size"]] = [o.size for o in obs]
    return PackedFrame(frame.t, [r.marker_id for r in results], [r.status for r in results],
                       corners, sol, has, report.rejections, report.unmapped_ids, report.error,
                       report.detect_ms, report.measure_ms, report.track)


def unpack_frame(p: PackedFrame) -> tuple[MarkerFrame, FrameReport]:
    """The :class:`MarkerFrame` and :class:`FrameReport` of a :class:`PackedFrame` (each
    result's arrays are views of the packed rows)."""
    results: list[MarkerResult] = []
    obs: list[MarkerObservation] = []
    corners, sol, has = p.corners, p.sol, p.has
    for k, (mid, st) in enumerate(zip(p.ids, p.status)):
        if not has[k]:
            results.append(MarkerResult(mid, corners[k], st))
            continue
        row = sol[k]
        results.append(MarkerResult(mid, corners[k], st, row[_SOL["r_C"]],
                                    row[_SOL["R_C"]].reshape(3, 3), float(row[_SOL["resid2"]]),
                                    float(row[_SOL["sigma"]]), bool(row[_SOL["refined"]] > 0.5)))
        if st == "ok":
            obs.append(MarkerObservation(mid, row[_SOL["r_C"]], row[_SOL["R_C"]].reshape(3, 3),
                                         row[_SOL["r_G"]], row[_SOL["R_CM"]].reshape(3, 3),
                                         row[_SOL["R_GM"]].reshape(3, 3),
                                         row[_SOL["pose_cov"]].reshape(6, 6),
                                         row[_SOL["corners_n"]].reshape(4, 2),
                                         corner_blocks(row[_SOL["corners_cov"]]),
                                         float(row[_SOL["size"]])))
    t = p.t
    return (MarkerFrame(t, tuple(obs)),
            FrameReport(t, tuple(results), p.rejections, p.unmapped_ids, p.error, p.detect_ms,
                        p.measure_ms, p.track))
