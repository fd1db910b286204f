"""Marker detection: OpenCV's ArucoDetector (cv2 5.x API) plus edge-line corner refinement.

``cv2.aruco.ArucoDetector`` finds and decodes the candidate quads (no corner refinement of its
own: its contour corners are only good to about a pixel, CORNER_REFINE_SUBPIX is biased at the
blurred corner and CORNER_REFINE_APRILTAG is slow). Each quad's corners are then refined by
fitting straight lines to its four outer edges:

1. along each edge, between 12 % and 88 % of its length (away from the rounded corners), the
   intensity profile across the edge is sampled (bilinear, 11 samples);
2. the edge point on each profile is the centroid of the positive intensity derivative (dark
   inside to bright outside), which for a symmetric blur is the edge position. A coarse pass
   first searches from 0.3 cell inside to 1.1 cells outside the contour: when a code cell is
   wider than the adaptive-threshold window, the black border thresholds as a ring and the
   candidate can be the ring's *inner* boundary, up to about half a cell inside the true edge
   (this cost 12-14 cm at 1.2 m on the real fiducials_aruco image). Only rising steps count,
   and going outward the bits' edges and the quiet zone's outer edge fall, so the wide window
   is safe. Then ``refine_iterations`` fine passes re-centre a window narrower than one code
   cell on the previous estimate, which removes the coarse pass's sampling error;
3. the edge points are undistorted (so that lines are straight even with plumb_bob or
   equidistant distortion), a line is fitted per edge by weighted least squares of the offset
   across the edge on the position along it (the profiles run across the edge, so that is
   where the noise is) with one pass of outlier rejection, and adjacent lines are
   intersected; the corners are distorted back. Everything is vectorised over the quads of a
   frame (or of several frames: :meth:`MarkerDetector.detect_many`): the samples are one
   ``cv2.remap`` call per pass and image, laid out so that the per-profile reductions run
   across contiguous rows.

A second pass reads the small quads ArucoDetector found but could not decode (its rejected
contours, up to ``DetectorConfig.redecode_max_edge_px``): ArucoDetector samples the cells
through the contour's integer corners, which on a 10-13 px tag (1.3-1.6 px cells) are off by
most of a cell; the same cells sampled through the edge-refined corners read right. Such a quad
whose cells are near one code of the dictionary (``redecode_max_errors``,
``redecode_min_margin``) joins the detections as that id, with its refined corners
(:meth:`MarkerDetector._undecoded`, :meth:`MarkerDetector._redecode`). Its candidates include
the small-quad finder's (:meth:`MarkerDetector._small_quads`): a small tag whose 1-2 px black
border ArucoDetector's mean threshold leaves open, or joins to a dark neighbour (the last of
AprilTag 3's 47 photograph tags: its corner touches the floor, darker than the mean beside a
white line), is closed in a min/max threshold (AprilTag 3's: below the mean of the local
minimum and maximum, where they differ enough); the outer four-corner contours of that
threshold, outside the decoded markers, go to the second pass with ArucoDetector's (in a
frame with something small: a small undecoded contour or a small decoded marker).

Corners are in OpenCV's ArUco order (top-left, top-right, bottom-right, bottom-left of the
printed marker) and pixel-centre convention (integer coordinates are pixel centres). No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from ..errors import ConfigError, InputRejected
from .camera import CameraModel
from .markers import MarkerMap

__all__ = ["Detections", "DetectorConfig", "MarkerDetector", "aruco_dictionary",
           "check_mono_image", "undistort_pixels", "unit_square_homography"]


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The cv2.aruco predefined dictionary called ``name`` (e.g. ``DICT_APRILTAG_36h11``)."""
    key = getattr(cv2.aruco, str(name), None)
    if not str(name).startswith("DICT_") or not isinstance(key, int):
        raise ConfigError(f"unknown marker dictionary {name!r}: use a cv2.aruco name such as "
                          "DICT_APRILTAG_36h11 or DICT_5X5_1000")
    return cv2.aruco.getPredefinedDictionary(key)


def check_mono_image(image: object) -> np.ndarray:
    """``image`` as a 2-D uint8 array, or InputRejected saying what is wrong with it."""
    if not isinstance(image, np.ndarray):
        raise InputRejected(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise InputRejected(f"image must be mono (H, W), got shape {image.shape}")
    if image.dtype != np.uint8:
        raise InputRejected(f"image must be uint8 (8-bit mono), got {image.dtype}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise InputRejected(f"image is too small: {image.shape[1]}x{image.shape[0]}")
    return np.ascontiguousarray(image)


def undistort_pixels(camera: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Distorted pixels (n, 2) -> ideal pinhole pixels (n, 2) with the same K."""
    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    if not camera.is_distorted or uv.shape[0] == 0:
        return uv.reshape(-1, 2).copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    if camera.distortion_model == "equidistant":
        out = cv2.fisheye.undistortPoints(uv, camera.K, camera.D, P=camera.K, criteria=crit)
    else:
        out = cv2.undistortPoints(uv, camera.K, camera.D, P=camera.K, criteria=crit)
    return out.reshape(-1, 2)


def _distort_pixels(camera: CameraModel, uv_ideal: np.ndarray) -> np.ndarray:
    """Inverse of :func:`undistort_pixels` through the numpy camera model."""
    uv_ideal = np.asarray(uv_ideal, float).reshape(-1, 2)
    if not camera.is_distorted:
        return uv_ideal.copy()
    y = (uv_ideal[:, 1] - camera.cy) / camera.fy
    x = (uv_ideal[:, 0] - camera.cx - camera.K[0, 1] * y) / camera.fx
    return camera.project(np.column_stack((x, y, np.ones_like(x))))


@dataclass(frozen=True)
class DetectorConfig:
    """Tuning of the detector. Defaults chosen on real photographs (AprilTag 3's own test
    photographs, ../shared/real/apriltag_swarmathon: sunlit, blurred, 13-45 px tags, JPEG) and
    on rendered frames of ``CameraRealism.realistic()`` (test/vision/test_detector.py,
    test_real_data.py); the figures below are from those tests.

    adaptive_win_*: adaptive-threshold window sizes [px] (min, max, step) of ArucoDetector:
    5, 14 and 23 px. The former single 15 px window found 28 of AprilTag 3's 47 tags in the
    photographs and 95.2 % of the rendered realistic markers with 20-40 px edges (all the
    former settings together; these find 44 and 98.8 %); a small window separates the
    2-3 px cells of small blurred tags, a large one holds large cells and shadowed borders.
    The cost: each window is one more threshold, contour and decoding pass over the frame;
    bench_vision measured detection + measurement at 3.3-4x the former settings' time
    (windows 7 and 23 alone: 42 of the 47 tags at about two thirds of that);
    adaptive_thresh_constant: 5 rather than cv2's 7 (7 found 98.9 % instead of 99.1 % of the
    realistic markers, in one comparison);
    min_perimeter_rate: smallest marker perimeter as a fraction of the image's larger side
    (0.03, cv2's default: a 5 px edge at 640 px; the former 0.08, a 13 px edge, dropped the
    photographs' smallest tags before decoding);
    error_correction_rate: 1.0, all the bit errors the dictionary's Hamming distance can
    correct uniquely (5 for 36h11; cv2's 0.6 corrects 3): blur and JPEG flip cells of 2-3 px
    (photographs: 44 tags found with 1.0, 42 with 0.8, 40 with 0.6). A random pattern then
    passes as some 36h11 code more often (about 6.5x as often as with 4 bits): 5 wrong ids
    among the rendered realistic markers, each rejected by the code check
    (``max_code_errors``);
    perspective_px_per_cell: ArucoDetector samples each code cell over this many pixels when
    it removes the perspective (8 rather than cv2's 4: a finer, less aliased sampling of
    blurred small cells);
    min_marker_distance_rate, min_group_distance: ArucoDetector's merging of nearby candidates;
    both 0, because with the default values a marker's black square is merged with the
    slightly larger square of its white quiet zone (a 1-cell zone on a darker floor), the
    larger one is kept, fails to decode and about 4 % of the markers are lost (the windows
    run as separate ArucoDetectors, see :class:`MarkerDetector`);
    polygonal_approx_accuracy_rate: approxPolyDP tolerance as a fraction of the contour's
    perimeter (0.03 rather than OpenCV's 0.03-0.05: ArucoDetector is about 10 % faster, with
    the same recall on pinhole, plumb_bob and equidistant frames; 0.02 starts losing markers);
    refine: edge-line refinement on (off: the raw ArucoDetector contour corners);
    max_code_errors: a decoded marker is dropped (and counted) when more of its cells than
    this, sampled at its refined corners, disagree with its id's code (-1: no check): the
    wrong decodings on the rendered realistic frames were 10-27 cells off, right ones 87 %
    with none and 97 % with at most 3 (the rest partly outside the image);
    redecode_max_edge_px: the second pass (module docstring) over the contours ArucoDetector
    could not decode with a mean edge up to this [px] (0: off). 24 px: 3 px cells, above which
    ArucoDetector's own sampling reads them; on AprilTag 3's photographs it finds 2 of the 3
    tags the first pass missed (46 of 47), on rendered realistic frames of far 10-16 px tags
    69.8 % instead of 48.6 % of the markers (96.3 % instead of 78.6 % of those AprilTag 3
    finds), and costs 0.3-0.5 ms a rendered full frame (choosing the candidates, the extra
    quads in the frame's refinement batch, reading them; BENCHMARKS.md, real photographs);
    redecode_max_errors: the most cells (black border included) a re-read quad may disagree in
    with its nearest code, 6; redecode_min_margin: how many more data cells the next nearest
    code (any id, any rotation) must disagree in, 2. On the far renders, of the quads re-read
    with 6 cells off, 2 of 151 were at a marker of another id, both with a margin of 1, and
    with 7 cells off 9 of 122 (margins 0-2); none with 0-5 cells off. The code check
    (``max_code_errors``) still applies after the refinement. The alternative, ArucoDetector
    again on each undecoded small contour's region upsampled 2-4x, found 45 of the 47 tags at
    best and which ones depended on the factor and interpolation (2x: one of the three; 3x
    cubic: another; 4x: none), at 20-60 ms per photograph;
    small_quad_window: the small-quad finder's min/max window [px] (0: off), 7: closes the
    contours of small tags ArucoDetector's windows do not (module docstring); with it AprilTag
    3's photographs give 47 of 47 instead of 46 and the far renders 71.9 % instead of 69.8 %
    of the markers (97.1 % instead of 96.3 % of AprilTag 3's), 0 wrong ids (9 px: 47 and
    71.7 %); small_quad_min_contrast: the local max - min [DN] below which a pixel is not
    dark (20; 40 halves the contours on the far renders and finds 70.9 %). It costs a
    contour pass over the frame's dark pixels (decoded markers blanked out first), about a
    tenth of ArucoDetector's time on the realistic renders, 5-10 % of detection +
    measurement on the clean benchmark frames; it runs only in a frame with a small
    undecoded contour or a small decoded marker (:meth:`MarkerDetector._undecoded`;
    BENCHMARKS.md, real photographs);
    refine_iterations: re-centred fine passes after the coarse one (one is enough: a second
    changed the median corner error by < 0.001 px on the rendered frames); use_aruco3: ArucoDetector's faster
    pyramid search (misses small markers; off by default).
    """

    adaptive_win_min: int = 5
    adaptive_win_max: int = 23
    adaptive_win_step: int = 9
    adaptive_thresh_constant: float = 5.0
    min_perimeter_rate: float = 0.03
    polygonal_approx_accuracy_rate: float = 0.03
    min_distance_to_border: int = 2
    error_correction_rate: float = 1.0
    perspective_px_per_cell: int = 8
    min_marker_distance_rate: float = 0.0
    min_group_distance: float = 0.0
    refine: bool = True
    refine_iterations: int = 1
    max_code_errors: int = 8
    redecode_max_edge_px: float = 24.0
    redecode_max_errors: int = 6
    redecode_min_margin: int = 2
    small_quad_window: int = 7
    small_quad_min_contrast: float = 20.0
    use_aruco3: bool = False

    @property
    def windows(self) -> tuple[int, ...]:
        """The adaptive-threshold window sizes [px]: min, min + step, ... up to max."""
        lo, hi, step = int(self.adaptive_win_min), int(self.adaptive_win_max), \
            int(self.adaptive_win_step)
        if lo < 3 or hi < lo or step < 1:
            raise ConfigError(f"adaptive-threshold windows {lo}..{hi} step {step}: need "
                              "3 <= min <= max and step >= 1")
        return tuple(range(lo, hi + 1, step))

    def aruco_parameters(self, window: int | None = None) -> cv2.aruco.DetectorParameters:
        """ArucoDetector's parameters, for one adaptive-threshold window ``window`` [px] (the
        detector runs one ArucoDetector per window, see :class:`MarkerDetector`), or for the
        whole range (None)."""
        p = cv2.aruco.DetectorParameters()
        lo, hi = (window, window) if window is not None else (self.adaptive_win_min,
                                                              self.adaptive_win_max)
        p.adaptiveThreshWinSizeMin = int(lo)
        p.adaptiveThreshWinSizeMax = int(hi)
        p.adaptiveThreshWinSizeStep = int(self.adaptive_win_step)
        p.adaptiveThreshConstant = float(self.adaptive_thresh_constant)
        p.minMarkerPerimeterRate = float(self.min_perimeter_rate)
        p.polygonalApproxAccuracyRate = float(self.polygonal_approx_accuracy_rate)
        p.minDistanceToBorder = int(self.min_distance_to_border)
        p.errorCorrectionRate = float(self.error_correction_rate)
        p.perspectiveRemovePixelPerCell = int(self.perspective_px_per_cell)
        p.minMarkerDistanceRate = float(self.min_marker_distance_rate)
        p.minGroupDistance = float(self.min_group_distance)
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        p.useAruco3Detection = bool(self.use_aruco3)
        return p


@dataclass(frozen=True)
class Detections:
    """Markers found in one image.

    ids (n,) and corners (n, 4, 2) [px, OpenCV order] of the *mapped* markers (an id seen twice
    appears twice: :attr:`duplicate_ids` lists those); unmapped_ids: decoded ids that are not in
    the map (ignored); refined (n,) bool: whether the edge-line refinement succeeded;
    code_rejected: decodings dropped because the quad's cells disagree with the decoded id's
    code (:attr:`DetectorConfig.max_code_errors`).
    """

    ids: np.ndarray
    corners: np.ndarray
    refined: np.ndarray
    unmapped_ids: tuple[int, ...] = field(default=())
    code_rejected: int = 0

    @property
    def duplicate_ids(self) -> tuple[int, ...]:
        ids = np.asarray(self.ids).ravel().tolist()
        if len(set(ids)) == len(ids):
            return ()
        vals, counts = np.unique(ids, return_counts=True)
        return tuple(int(v) for v in vals[counts > 1])

    def __len__(self) -> int:
        return int(self.ids.size)


class MarkerDetector:
    """Finds the markers of ``marker_map``'s dictionary in 8-bit mono images of ``camera``.

    One ArucoDetector per adaptive-threshold window, their markers joined (repeated decodings
    of one marker merged, :func:`_merge_coincident`): cv2 5.1's own multi-window pass groups
    the near-identical contours one marker gives in several windows and then loses some
    markers that every single window finds (on a clean rendered frame at 1.3 m, 3 of 20 with
    windows 5..23; with candidate merging at 2 % of the perimeter instead, a close-up marker
    with 20 px cells was lost). The cost is about the same: each window is one threshold,
    contour and decoding pass either way.
    """

    def __init__(self, marker_map: MarkerMap, camera: CameraModel,
                 config: DetectorConfig | None = None) -> None:
        self.marker_map = marker_map
        self.camera = camera
        self.config = config or DetectorConfig()
        self.dictionary = aruco_dictionary(marker_map.dictionary)
        self.cells = int(self.dictionary.markerSize) + 2
        n_codes = int(self.dictionary.bytesList.shape[0])
        beyond = sorted(int(i) for i in marker_map.ids if not 0 <= int(i) < n_codes)
        if beyond:
            raise ConfigError(f"marker map: ids {beyond[:10]} are not in dictionary "
                              f"{marker_map.dictionary} (ids 0-{n_codes - 1})")
        self._detectors = [cv2.aruco.ArucoDetector(self.dictionary,
                                                   self.config.aruco_parameters(w))
                           for w in self.config.windows]
        self._mapped = set(int(i) for i in marker_map.ids)
        self._table: np.ndarray | None = None        # every code's cells (_code_table)

    def detect(self, image: np.ndarray) -> Detections:
        """Detect, decode and refine. Raises InputRejected for an unusable image."""
        det = self.detect_many([image])[0]
        if isinstance(det, InputRejected):
            raise det
        return det

    def detect_many(self, images: Sequence[np.ndarray]) -> list[Detections | InputRejected]:
        """:meth:`detect` for several images: the same results, with the edge refinement of
        all their quads in one batch (its numpy steps cost the same for one quad or a hundred,
        so two images cost little more than one), the second pass's quads included. An
        unusable image gives the InputRejected saying why in its place (not raised)."""
        out: list[Detections | InputRejected | None] = [None] * len(images)
        found = []                          # (index, image, ids, quads, unmapped, undecoded)
        for k, image in enumerate(images):
            try:
                image = check_mono_image(image)
            except InputRejected as e:
                out[k] = e
                continue
            found.append((k, image, *self._candidates(image)))
        counts = [len(f[2]) + f[5].shape[0] for f in found]
        if not found:
            return out  # type: ignore[return-value]
        quads = np.concatenate([np.concatenate((f[3], f[5])) for f in found])
        refined = np.zeros(quads.shape[0], bool)
        if self.config.refine and quads.shape[0]:
            quads, refined = _refine_edges([f[1] for f in found], counts, quads, self.cells,
                                           self.camera, self.config.refine_iterations)
        start = 0
        for (k, image, id_list, _, unmapped, _), c in zip(found, counts):
            q, ok = quads[start:start + c], refined[start:start + c]
            start += c
            out[k] = self._finish(image, np.array(id_list, int), q, ok, unmapped)
        return out  # type: ignore[return-value]

    def _candidates(self, image: np.ndarray
                    ) -> tuple[list[int], np.ndarray, tuple[int, ...], np.ndarray]:
        """ArucoDetector's mapped markers in ``image`` (ids, raw corners (n, 4, 2)), the
        unmapped ids it decoded, and the second pass's undecoded small quads (m, 4, 2)."""
        id_list, quads, rejected = self._aruco_pass(image)
        undecoded = np.zeros((0, 4, 2))
        if self.config.refine and self.config.redecode_max_edge_px > 0:
            undecoded = self._undecoded(rejected, quads, image)
        if len(self._detectors) > 1 and len(id_list) > 1:
            # the same contour found in several windows (corners on the same or adjacent
            # pixels): refine and check it once (copies that differ, e.g. a ring's inner
            # boundary, all go on: the refinement and the code check decide, and
            # _merge_coincident keeps one afterwards)
            ids_u, quads, _ = _merge_coincident(np.array(id_list, int), quads,
                                                np.zeros(len(id_list), bool),
                                                max_corner_px=1.5)
            id_list = ids_u.tolist()
        mapped = [i in self._mapped for i in id_list]
        unmapped: tuple[int, ...] = ()
        if not all(mapped):
            unmapped = tuple(sorted({i for i, m in zip(id_list, mapped) if not m}))
            quads = quads[np.array(mapped, bool)]
            id_list = [i for i, m in zip(id_list, mapped) if m]
        return id_list, quads.reshape(-1, 4, 2), unmapped, undecoded

    def _finish(self, image: np.ndarray, ids: np.ndarray, quads: np.ndarray, ok: np.ndarray,
                unmapped: tuple[int, ...]) -> Detections:
        """One image's Detections from its refined quads (n + m, 4, 2) and ok flags: the n
        decoded ones (``ids``) and after them the second pass's m undecoded ones, read here
        (:meth:`_redecode`); then the code check and the merge of repeated decodings."""
        n = ids.size
        more_ids, more, more_ok = self._redecode(image, quads[n:], ok[n:])
        if more_ids.size:
            mapped = np.isin(more_ids, list(self._mapped))
            if not mapped.all():
                unmapped = tuple(sorted(set(unmapped) | set(more_ids[~mapped].tolist())))
            ids = np.concatenate((ids, more_ids[mapped]))
            quads = np.concatenate((quads[:n], more[mapped]))
            ok = np.concatenate((ok[:n], more_ok[mapped]))
        else:
            quads, ok = quads[:n], ok[:n]
        n_bad = 0
        if self.config.max_code_errors >= 0 and ids.size:
            good = self._code_errors(image, ids, quads) <= self.config.max_code_errors
            n_bad = int(ids.size - good.sum())
            if n_bad:
                ids, quads, ok = ids[good], quads[good], ok[good]
        ids, quads, ok = _merge_coincident(ids, quads, ok)
        return Detections(ids, quads, ok, unmapped, n_bad)

    @property
    def tracked_max_code_errors(self) -> int:
        """The most code cells a tracked quad may get wrong and still count as its predicted
        id: the dictionary's ``maxCorrectionBits`` (under half the Hamming distance between any
        two of its codes, rotations included: 5 for 36h11), at most ``max_code_errors``."""
        n = int(self.dictionary.maxCorrectionBits)
        return n if self.config.max_code_errors < 0 else min(n, int(self.config.max_code_errors))

    def track_many(self, items: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                   coarse_cells: float = 0.7) -> list[tuple[np.ndarray, np.ndarray]]:
        """Refine and verify predicted quads (tracking, :mod:`.tracking`): ``items`` of
        ``(image, ids (n,), quads (n, 4, 2))`` (images checked already) -> per item the refined
        corners (n, 4, 2) and ``verified`` (n,) bool: the edge-line fit converged (searching
        ``coarse_cells`` code cells either side of each predicted edge; 0: only the fine
        passes, for predictions well inside their window) and the cells read in
        the refined quad match the id's code within :attr:`tracked_max_code_errors`. All items'
        quads are refined in one batch."""
        counts = [int(np.asarray(i).size) for _, i, _ in items]
        out: list[tuple[np.ndarray, np.ndarray]] = []
        if not sum(counts):
            return [(np.zeros((0, 4, 2)), np.zeros(0, bool)) for _ in items]
        quads = np.asarray(items[0][2], float).reshape(-1, 4, 2) if len(items) == 1 else \
            np.concatenate([np.asarray(q, float).reshape(-1, 4, 2) for _, _, q in items])
        refined, ok = _refine_edges([im for im, _, _ in items], counts, quads, self.cells,
                                    self.camera, self.config.refine_iterations, coarse_cells)
        limit = self.tracked_max_code_errors
        start = 0
        for (image, ids, _), c in zip(items, counts):
            q, good = refined[start:start + c], ok[start:start + c].copy()
            start += c
            if _all(good, None):            # (the same numbers: each quad is read alone)
                good = self._code_errors(image, np.asarray(ids, int), q) <= limit
            elif _any(good, None):
                k = good.nonzero()[0]
                good[k] = self._code_errors(image, np.asarray(ids, int)[k], q[k]) <= limit
            out.append((q, good))
        return out

    def search_shift(self, image: np.ndarray, marker_id: int, quad: np.ndarray,
                     search_cells: float) -> tuple[np.ndarray, float] | None:
        """Where the marker ``marker_id`` predicted at ``quad`` (4, 2) [px] lies in ``image``
        (checked uint8 mono), searched up to ``search_cells`` code cells of the prediction
        either way (tracking without a velocity, :mod:`.tracking`): the image shift (2,) [px]
        of the best normalised cross-correlation (cv2.matchTemplate TM_CCOEFF_NORMED) of the
        region with the marker's own pattern (its cells, black border included, and a
        one-cell white quiet zone) drawn at the predicted quad, and that correlation. Both are
        first reduced (INTER_AREA) by a whole factor that leaves a code cell 2.5-5 px wide;
        the peak is located to a fraction of a reduced pixel by a parabola through it and its
        neighbours. None when the searched region leaves the image or the quad is degenerate.
        A translation only: the caller refines the quads it shifts (and a wrong peak fails
        their code check)."""
        cells = self.cells
        q = np.asarray(quad, np.float64).reshape(4, 2)
        cell = float(_mean_edge(q[None])[0]) / cells
        if not (cell > 0.5) or not np.isfinite(q).all():
            return None
        f = max(1, int(cell / 2.5))
        # the pattern (cells + 2 with the quiet zone) mapped onto the quad extended by a cell:
        # pattern pixel j's centre is cell coordinate j - 0.5 (the black square is 0..cells)
        c = q.mean(0)
        outer = c + (q - c) * ((cells + 2.0) / cells)                 # the quiet zone's corners
        lo = np.floor(outer.min(0)).astype(int)
        size = np.ceil(outer.max(0)).astype(int) - lo + 1
        size = -(-size // f) * f                                      # whole reduced pixels
        m = max(1, int(np.ceil(search_cells * cell / f)))             # search [reduced px]
        x0, y0 = lo - m * f
        x1, y1 = lo + size + m * f
        h, w = image.shape
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            return None
        pattern = np.full((cells + 2, cells + 2), 255, np.uint8)
        pattern[1:-1, 1:-1] = self._code_table()[int(marker_id)] * np.uint8(255)
        e = cells + 1.5
        src = np.array([[-0.5, -0.5], [e, -0.5], [e, e], [-0.5, e]], np.float32)
        H = cv2.getPerspectiveTransform(src, (outer - lo).astype(np.float32))
        tpl = cv2.warpPerspective(pattern, H, (int(size[0]), int(size[1])),
                                  flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=255)
        roi = image[y0:y1, x0:x1]
        if f > 1:
            tpl = cv2.resize(tpl, (int(size[0]) // f, int(size[1]) // f),
                             interpolation=cv2.INTER_AREA)
            roi = cv2.resize(roi, ((x1 - x0) // f, (y1 - y0) // f), interpolation=cv2.INTER_AREA)
        if float(tpl.std()) < 1.0:
            return None
        r = cv2.matchTemplate(roi, tpl, cv2.TM_CCOEFF_NORMED)         # (2m + 1)^2
        r = np.where(np.isfinite(r), r, -1.0)
        iy, ix = np.unravel_index(int(np.argmax(r)), r.shape)
        sub = []
        for i, n, line in ((ix, r.shape[1], r[iy]), (iy, r.shape[0], r[:, ix])):
            d = 0.0
            if 0 < i < n - 1:
                a, b, cc = float(line[i - 1]), float(line[i]), float(line[i + 1])
                den = a - 2.0 * b + cc
                if den < 0:
                    d = min(0.5, max(-0.5, 0.5 * (a - cc) / den))
            sub.append(i + d - m)
        return np.array(sub) * f, float(r[iy, ix])

    def _code_errors(self, image: np.ndarray, ids: np.ndarray, quads: np.ndarray) -> np.ndarray:
        """Cells (n,) of each quad, sampled at its cell centres through the homography of its
        (refined) corners and thresholded at the quad's own Otsu level, that disagree with the
        code of its decoded id (black border included). A marker decoded right disagrees in
        0-2 cells nearly always; a wrong decoding (a pattern within ArucoDetector's error
        correction of some code on its coarser sampling) in 10-27 on the rendered frames."""
        bits, det_ok = self._read_cells(image, quads)
        expected = self._code_table()[np.asarray(ids, int)]
        return np.where(det_ok, _sum(bits != expected, axis=(1, 2)), self.cells * self.cells)

    def _read_cells(self, image: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cells (n, cells, cells) bool (white True) of quads (n, 4, 2): sampled at their
        centres through the homography of the corners and thresholded at each quad's own Otsu
        level; and ok (n,): the homography exists."""
        n = quads.shape[0]
        pts = quads if not self.camera.is_distorted else \
            undistort_pixels(self.camera, quads.reshape(-1, 2)).reshape(n, 4, 2)
        # the homography of the unit square onto the corners in closed form (8 x 8 solves per
        # quad cost a tenth of a tracked frame), applied to the cell centres in unit-square
        # coordinates
        Hm, det_ok = unit_square_homography(pts)
        det_ok &= _all(np.isfinite(Hm).reshape(n, 9), 1)
        return self._cells_through(image, Hm), det_ok

    def _cells_through(self, image: np.ndarray, Hm: np.ndarray) -> np.ndarray:
        """The cells (n, cells, cells) bool (white True) of the quads onto which the
        homographies ``Hm`` (n, 3, 3) map the unit marker square (in undistorted pixels):
        sampled at the cell centres and thresholded at each quad's own Otsu level."""
        cells = self.cells
        n = Hm.shape[0]
        p = Hm @ self._cell_centres()
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p[:, :2] / p[:, 2:]).transpose(0, 2, 1).reshape(-1, 2)
        if self.camera.is_distorted:
            uv = _distort_pixels(self.camera, uv)
        uv = np.where(np.isfinite(uv), uv, -1.0).astype(np.float32)
        m = cells * cells
        samples = cv2.remap(image, uv.reshape(n, m, 2), None, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE).reshape(n, m).astype(np.float64)
        # Otsu's threshold per quad over its m samples (the split j's class sizes k, m - k and
        # weight w0 (1 - w0), w0 = k / m, once per marker size: _otsu_constants)
        srt = samples.copy()
        srt.sort(axis=1)
        cs = srt.cumsum(axis=1)
        k, rest, w01 = _otsu_constants(m)
        mu0 = cs[:, :-1] / k
        mu1 = (cs[:, -1:] - cs[:, :-1]) / rest
        j = (w01 * (mu0 - mu1) ** 2).argmax(axis=1) + np.arange(0, m * n, m)
        thr = 0.5 * (srt.take(j) + srt.take(j + 1))                    # (row i's j, j + 1)
        return (samples > thr[:, None]).reshape(n, cells, cells)

    def _cell_centres(self) -> np.ndarray:
        """Homogeneous cell-centre coordinates (3, cells^2) of the unit marker square (corner 0
        at (0, 0), corner 2 at (1, 1)), row-major."""
        c = getattr(self, "_centres", None)
        if c is None:
            g = (np.arange(self.cells) + 0.5) / self.cells
            gx, gy = np.meshgrid(g, g)
            c = self._centres = np.stack((gx.ravel(), gy.ravel(), np.ones(gx.size)))
        return c

    def _code_table(self) -> np.ndarray:
        """Cells (N, cells, cells) bool of every code of the dictionary (white True, black border
        included), built once: the code check looks a frame's ids up in one indexing step."""
        table = self._table
        if table is None:
            ms = self.cells - 2
            bits = _code_words(self.marker_map.dictionary)[:, None] >> np.arange(
                ms * ms, dtype=np.uint64) & np.uint64(1)
            table = np.zeros((bits.shape[0], self.cells, self.cells), bool)
            table[:, 1:-1, 1:-1] = bits.reshape(-1, ms, ms) > 0
            self._table = table
        return table

    def aruco_candidates(self, image: np.ndarray) -> tuple[list[int], np.ndarray]:
        """ArucoDetector's decoded markers in ``image`` (checked uint8 mono) over every
        threshold window, before refinement: ids and raw contour corners (n, 4, 2) [px], one
        marker possibly more than once (one per window that found it)."""
        return self._aruco_pass(image)[:2]

    def _aruco_pass(self, image: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
        """:meth:`aruco_candidates` and the quads ArucoDetector found but could not decode
        (its rejected candidates, raw contour corners (m, 4, 2), over every window; none when
        the second pass is off)."""
        id_list: list[int] = []
        parts, rejected = [], []
        for det in self._detectors:
            corners, ids, rej = det.detectMarkers(image)
            if ids is not None and len(ids):
                id_list += ids.ravel().tolist()
                parts.append(np.array(corners, np.float64).reshape(-1, 4, 2))
            if len(rej) and self.config.redecode_max_edge_px > 0:
                rejected.append(np.array(rej, np.float64).reshape(-1, 4, 2))
        quads, rej = (np.concatenate(x) if x else np.zeros((0, 4, 2)) for x in (parts, rejected))
        return id_list, quads, rej

    def _undecoded(self, rejected: np.ndarray, decoded: np.ndarray,
                   image: np.ndarray | None = None) -> np.ndarray:
        """The second pass's candidates (module docstring) among the contours ArucoDetector
        could not decode, ``rejected`` (m, 4, 2): the small ones (mean edge <=
        ``redecode_max_edge_px``) that lie inside no decoded quad (``decoded`` (n, 4, 2): not
        a cell of a found marker), then, when ``image`` is given and the frame has small
        things (such a contour, or a decoded quad that small), the small-quad finder's quads
        in ``image`` (:meth:`_small_quads`, found outside the decoded quads already), each
        contour once (several windows find it, and the finder mostly the same ones again).

        The finder is skipped in a frame with nothing small: it skipped 16 / 35 / 33 of the
        100 clean benchmark frames at ~5 / ~20 / ~50 markers (30-120 px markers) and 1 of the
        72 realistic renders of 10-40 px markers, none of AprilTag 3's photographs; of those
        skipped it changed the detections in one (a marker cut by the image border, 0.5 px
        from its edge, no longer decoded). It saves 1-2.5 % of a benchmark frame's
        detection + measurement time (BENCHMARKS.md, real photographs)."""
        cfg = self.config
        if cfg.redecode_max_edge_px <= 0:
            return np.zeros((0, 4, 2))
        cand = rejected[_mean_edge(rejected) <= cfg.redecode_max_edge_px]
        if cand.shape[0] and decoded.shape[0]:
            cand = cand[~_inside_any(cand.mean(1), decoded)]
        if image is not None and (cand.shape[0] or
                                  (_mean_edge(decoded) <= cfg.redecode_max_edge_px).any()):
            small = self._small_quads(image, decoded)
            cand = np.concatenate((cand, small[_mean_edge(small) <= cfg.redecode_max_edge_px]))
        return _unique_quads(cand, 1.5)

    def _small_quads(self, image: np.ndarray, decoded: np.ndarray) -> np.ndarray:
        """The small tags' quads whose contour ArucoDetector's mean threshold does not close
        (module docstring): convex four-corner contours (m, 4, 2) of the dark pixels of a
        local min/max threshold, up to ``redecode_max_edge_px``, outside the decoded quads
        ``decoded`` (n, 4, 2), in ArucoDetector's corner winding; none when
        ``small_quad_window`` is 0."""
        cfg = self.config
        k = int(cfg.small_quad_window)
        if k <= 0:
            return np.zeros((0, 4, 2))
        dark = _minmax_dark(image, k, cfg.small_quad_min_contrast)
        if decoded.shape[0]:
            # a found marker's own contours need no second look
            # (one call per quad: fillPoly's even-odd rule would reopen where the copies
            # several windows find overlap)
            c = decoded.mean(1, keepdims=True)
            for q in np.rint(c + 1.3 * (decoded - c)).astype(np.int32):
                cv2.fillConvexPoly(dark, q, 0)
        # RETR_CCOMP's top level: outer boundaries, and dark blobs inside a hole (a tag's
        # inner black cells), which the perimeter floor below leaves out
        contours, hierarchy = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return np.zeros((0, 4, 2))
        # perimeter in contour pixels (CHAIN_APPROX_NONE: about 4 (edge - 1)): from edges of
        # about 9 px up to 4 of redecode_max_edge_px with some slack
        lo, hi = 32, int(5 * cfg.redecode_max_edge_px)
        length = np.fromiter(map(len, contours), np.int64, len(contours))
        out = []
        for i in np.flatnonzero((hierarchy[0, :, 3] < 0) & (length >= lo)
                                & (length <= hi)).tolist():
            a = cv2.approxPolyDP(contours[i], _SMALL_QUAD_EPS * int(length[i]), True)
            if len(a) == 4 and cv2.isContourConvex(a):
                out.append(a)
        if not out:
            return np.zeros((0, 4, 2))
        q = np.array(out, np.float64).reshape(-1, 4, 2)
        d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
        flip = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] < 0       # ArucoDetector's winding
        q[flip] = q[flip][:, [0, 3, 2, 1]]
        return q

    def _redecode(self, image: np.ndarray, refined: np.ndarray, ok: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The second pass's reading of its edge-refined quads ``refined`` (m, 4, 2) (``ok``:
        the refinement converged): the cells read through the refined corners
        (:meth:`_read_cells`); a quad within ``redecode_max_errors`` cells of its nearest code
        (black border included) and ``redecode_min_margin`` data cells nearer it than the next
        gives that id. Returns ids (k,), their corners rolled to the marker's corner order
        (k, 4, 2) and ok flags (k,) (all True)."""
        cfg = self.config
        if not ok.any():
            return np.zeros(0, int), np.zeros((0, 4, 2)), np.zeros(0, bool)
        refined = refined[ok]
        bits, det_ok = self._read_cells(image, refined)
        ids, rot, errors, margin = self._identify(bits)
        good = det_ok & (errors <= cfg.redecode_max_errors) & (margin >= cfg.redecode_min_margin)
        # corner j of the marker is corner (j + k) % 4 of the quad
        order = (np.arange(4)[None, :] + rot[good][:, None]) % 4
        return (ids[good].astype(int), np.take_along_axis(refined[good], order[..., None], axis=1),
                np.ones(int(good.sum()), bool))

    def _identify(self, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The dictionary's code nearest to each quad's cells ``bits`` (n, cells, cells) (white
        True), over the four rotations: ids (n,), the rotation k (n,) such that the quad's
        corners rolled by -k are in the marker's corner order, the cells (n,) that disagree
        with that code, black border included (the count :meth:`_code_errors` gives for the
        rolled corners), and the margin (n,): how many more data cells the next nearest code
        (any id and rotation) disagrees in."""
        words = _code_words(self.marker_map.dictionary)                    # (N,) uint64
        n, ms = bits.shape[0], self.cells - 2
        inner = bits[:, 1:-1, 1:-1]
        border = bits.sum((1, 2)) - inner.sum((1, 2))                # white border cells
        weights = np.left_shift(np.uint64(1), np.arange(ms * ms, dtype=np.uint64))
        # the quad's corners rolled by -k read the cells rotated by k quarter turns
        rot = np.stack([np.rot90(inner, k, axes=(1, 2)) for k in range(4)], 1)
        w = (rot.reshape(n, 4, ms * ms).astype(np.uint64) * weights).sum(-1, dtype=np.uint64)
        dist = np.bitwise_count(w[:, :, None] ^ words[None, None, :]).reshape(n, -1)
        two = np.partition(dist, 1, axis=1)[:, :2].astype(int)                  # best, next
        k, ids = np.divmod(dist.argmin(1), words.size)
        return ids, k, two[:, 0] + border, two[:, 1] - two[:, 0]



_OTSU: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _otsu_constants(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For Otsu's threshold over m sorted samples: the lower class sizes k = 1..m-1, the
    upper ones m - k and w0 (1 - w0) with w0 = k / m (the numbers the per-call expressions
    give), made once per m."""
    c = _OTSU.get(m)
    if c is None:
        k = np.arange(1, m)
        w0 = k / m
        c = _OTSU[m] = (k, m - k, w0 * (1.0 - w0))
    return c


_WORDS: dict[str, np.ndarray] = {}
_ROLLS = np.array([np.roll(np.arange(4), s) for s in range(4)])     # corner orders of a quad


def _code_words(name: str) -> np.ndarray:
    """Every code of the cv2.aruco dictionary ``name`` as an integer of its data cells
    (row-major, white 1, cell j is bit j), as :meth:`MarkerDetector._identify` reads them."""
    w = _WORDS.get(name)
    if w is None:
        dictionary = aruco_dictionary(name)
        ms = int(dictionary.markerSize)
        codes = dictionary.bytesList
        n = codes.shape[0]
        bits = np.array([dictionary.getBitsFromByteList(codes[i:i + 1], ms)
                         for i in range(n)]).reshape(n, ms * ms) > 0
        weights = np.left_shift(np.uint64(1), np.arange(ms * ms, dtype=np.uint64))
        w = _WORDS[name] = (bits.astype(np.uint64) * weights).sum(-1, dtype=np.uint64)
    return w


_SMALL_QUAD_EPS = 0.045      # approxPolyDP tolerance of the small-quad contours / perimeter


def _minmax_dark(image: np.ndarray, k: int, min_contrast: float) -> np.ndarray:
    """uint8 mask (255 dark, else 0) of the pixels below the mean of the local min and max
    over a ``k`` x ``k`` window, where that max and min differ by at least ``min_contrast``
    (AprilTag 3's threshold, per pixel rather than per tile)."""
    ker = np.ones((k, k), np.uint8)
    hi, lo = cv2.dilate(image, ker), cv2.erode(image, ker)
    mid = cv2.addWeighted(hi, 0.5, lo, 0.5, 0.0)
    dark = cv2.compare(image, mid, cv2.CMP_LT)
    contrast = cv2.compare(cv2.subtract(hi, lo), float(min_contrast), cv2.CMP_GE)
    return cv2.bitwise_and(dark, contrast, dst=dark)


def _mean_edge(quads: np.ndarray) -> np.ndarray:
    """Mean edge length (n,) [px] of quads (n, 4, 2)."""
    return np.sqrt(((quads - quads.take(_NEXT, axis=1)) ** 2).sum(-1)).mean(1)


def unit_square_homography(pts: np.ndarray, valid: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Heckbert's square-to-quad in closed form for n quads pts (n, 4, 2): the homographies
    Hm (n, 3, 3), ``Hm[2, 2] = 1``, that map the unit square's (s, t, 1) (corner 0 at (0, 0),
    1 at (1, 0), 2 at (1, 1), 3 at (0, 1)) onto the corners, and regular (n,): the quad has
    one (and ``valid``, where given; the others are computed with a placeholder
    denominator). The one implementation for the code check here and IPPE's first step
    (:func:`.measurement.ippe_square`)."""
    c0, c1, c2, c3 = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3]             # (n, 2) each
    d1, d2, d3 = c1 - c2, c3 - c2, c0 - c1 + c2 - c3                          # (dx_i, dy_i)
    dx1, dy1, dx2, dy2, dx3, dy3 = d1[:, 0], d1[:, 1], d2[:, 0], d2[:, 1], d3[:, 0], d3[:, 1]
    a, b = dx1 * dy2, dx2 * dy1
    den = a - b
    regular = np.abs(den) > 1e-12 * (np.abs(a) + np.abs(b) + 1e-300)
    if valid is not None:
        regular &= valid
    den = np.where(regular, den, 1.0)
    g, h = (dx3 * dy2 - dx2 * dy3) / den, (dx1 * dy3 - dx3 * dy1) / den
    Hm = np.empty((pts.shape[0], 3, 3))
    Hm[:, :2, 0] = c1 - c0 + g[:, None] * c1
    Hm[:, :2, 1] = c3 - c0 + h[:, None] * c3
    Hm[:, :2, 2] = c0
    Hm[:, 2, 0], Hm[:, 2, 1], Hm[:, 2, 2] = g, h, 1.0
    return Hm, regular


def _close_pairs(c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """The pairs ``i < j`` of points c (n, 2) closer than ``r``, ordered by i then j: a sweep
    along x (each point against those sorted after it within r in x), so the second pass's
    hundreds of candidates make no n x n matrix (and no k-d tree: scipy.spatial costs each
    detection worker 0.4 s of import)."""
    n = c.shape[0]
    order = np.argsort(c[:, 0], kind="stable")
    xs = c[order, 0]
    ends = np.searchsorted(xs, xs + r, side="right")
    counts = ends - np.arange(n) - 1
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    ks = np.repeat(np.arange(n), counts)
    js = ks + 1 + (np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts))
    a, b = order[ks], order[js]
    i, j = np.minimum(a, b), np.maximum(a, b)
    close = ((c[i] - c[j]) ** 2).sum(-1) < r * r
    i, j = i[close], j[close]
    o = np.lexsort((j, i))
    return i[o], j[o]


def _unique_quads(quads: np.ndarray, max_corner_px: float) -> np.ndarray:
    """``quads`` (n, 4, 2) without repeats: a quad whose corners all lie within
    ``max_corner_px`` of an earlier kept one's (in some rolled order) is dropped. Only
    pairs with centres that close are compared."""
    n = quads.shape[0]
    if n < 2:
        return quads
    c = quads.mean(1)
    i, j = _close_pairs(c, max_corner_px)
    if i.size == 0:
        return quads
    # the largest corner gap of each close pair in its best-matching roll of the corners
    gap = np.abs(quads[j][:, _ROLLS] - quads[i][:, None]).max((2, 3)).min(1)
    keep = np.ones(n, bool)
    for a, b in zip(i[gap < max_corner_px].tolist(), j[gap < max_corner_px].tolist()):
        if keep[a]:                                        # a < b, in order of a
            keep[b] = False
    return quads[keep]


def _inside_any(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(m,) bool: each point (m, 2) lies inside (or on) at least one of the convex quads
    (n, 4, 2), whichever their winding. Only the (point, quad) pairs whose point lies in the
    quad's bounding box are tested (a far frame pairs hundreds of undecoded contours with
    hundreds of decoded ones, nearly all far apart: the m x n x 4 cross products cost
    10-15 ms there)."""
    m = points.shape[0]
    inside = np.zeros(m, bool)
    if m == 0 or quads.shape[0] == 0:
        return inside
    lo, hi = quads.min(1), quads.max(1)                                     # (n, 2)
    px, py = points[:, 0:1], points[:, 1:2]
    pi, qi = np.nonzero((px >= lo[:, 0]) & (px <= hi[:, 0])
                        & (py >= lo[:, 1]) & (py <= hi[:, 1]))              # in a box
    if pi.size == 0:
        return inside
    q = quads[qi]                                                           # (p, 4, 2)
    d = q.take(_NEXT, axis=1) - q
    rel = points[pi][:, None, :] - q
    cross = d[..., 0] * rel[..., 1] - d[..., 1] * rel[..., 0]               # (p, 4)
    hit = (cross >= 0).all(-1) | (cross <= 0).all(-1)
    inside[pi[hit]] = True
    return inside


def _merge_coincident(ids: np.ndarray, quads: np.ndarray, refined: np.ndarray,
                      max_corner_px: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop repeated decodings of one physical marker (same id, centres closer than a quarter
    of the edge: nested contours of one marker, which the disabled candidate grouping lets
    through, and the same marker found in several threshold windows), keeping a refined one
    (its edges were found where the black square's are), else the first. Copies farther
    apart are kept: they are a real duplicate for the measurement. ``max_corner_px``: merge
    only copies whose corners all lie within this distance [px] instead."""
    if ids.size < 2 or len(set(ids.tolist())) == ids.size:
        return ids, quads, refined
    order = np.argsort(~refined, kind="stable")           # refined first
    ids, quads, refined = ids[order], quads[order], refined[order]
    # pairs (a, b), a before b in priority order, of the same id, in order of a then b
    a, b = np.nonzero(np.triu(ids[:, None] == ids[None, :], 1))
    if max_corner_px is None:
        c = quads.mean(axis=1)
        edge = _mean_edge(quads)
        close = np.linalg.norm(c[a] - c[b], axis=1) < 0.25 * np.minimum(edge[a], edge[b])
    else:
        close = np.linalg.norm(quads[a] - quads[b], axis=2).max(axis=1) < max_corner_px
    keep = np.ones(ids.size, bool)
    for i, j in zip(a[close].tolist(), b[close].tolist()):
        if keep[i]:                                       # a kept copy drops its later ones
            keep[j] = False
    return ids[keep], quads[keep], refined[keep]


# ---- edge-line refinement --------------------------------------------------------------------
_N_ALONG = 12          # profile positions per edge in the fine passes
_N_ALONG_COARSE = 6    # and in the coarse pass (it only has to land within the fine window)
_N_ACROSS = 11         # samples across the edge per profile
_T_LO, _T_HI = 0.12, 0.88
_COARSE_IN, _COARSE_OUT = 0.3, 1.1     # coarse search window, in cells inward / outward
_STEPS = np.linspace(-1.0, 1.0, _N_ACROSS, dtype=np.float32)
_MOMENTS_T = np.stack((np.ones(_N_ACROSS - 1), 0.5 * (_STEPS[1:] + _STEPS[:-1]))).astype(np.float32)
_CONTRAST = np.zeros(_N_ACROSS, np.float32)
_CONTRAST[:2], _CONTRAST[-2:] = -1.0, 1.0


_NEXT = np.array([1, 2, 3, 0])         # corner k+1 (the end of edge k)
# the reductions without ndarray.sum's (.all's, .min's, .max's) Python wrappers (the same
# numbers; tracking and measurement use these too)
_sum, _all, _min, _max = np.add.reduce, np.logical_and.reduce, np.minimum.reduce, np.maximum.reduce
_any = np.logical_or.reduce
_PREV = np.array([3, 0, 1, 2])         # edge k-1 (corner k is where edges k-1 and k meet)
_OPP = np.array([2, 3, 0, 1])          # the opposite edge
_RIGHT = np.array([1.0, -1.0])         # e[..., ::-1] * _RIGHT = (e_y, -e_x), the right normal
_CROSS_A = np.array([1, 2, 0])         # a x b = a[_CROSS_A] b[_CROSS_B] - a[_CROSS_B] b[_CROSS_A]
_CROSS_B = np.array([2, 0, 1])
_PASS_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _pass_constants(m_along: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For ``m_along`` profiles per edge at fractions t_j from _T_LO to _T_HI: the sample
    coefficients (S*M, 3) float32, rows ``(1, t_j, s_k)`` (s_k = _STEPS), so that
    ``coef @ basis`` with a (3, 2E) basis (rows: edge start, edge vector, half-window normal,
    each (x, y) of the E edges) is the (S, M, E, 2) sample map in one matmul; t_j (M,) and
    (M, 1) as float64 (the float32 values) and the fit's powers (3, M) (rows 1, t_j, t_j^2)."""
    c = _PASS_CACHE.get(m_along)
    if c is None:
        t32 = np.linspace(_T_LO, _T_HI, m_along).astype(np.float32)
        coef = np.empty((_N_ACROSS, m_along, 3), np.float32)
        coef[..., 0], coef[..., 1], coef[..., 2] = 1.0, t32, _STEPS[:, None]
        t = t32.astype(np.float64)
        c = _PASS_CACHE[m_along] = (coef.reshape(-1, 3), t, t[:, None],
                                    np.stack((np.ones_like(t), t, t * t)))
    return c


def refine_edges(image: np.ndarray, quads: np.ndarray, cells: int, camera: CameraModel,
                 iterations: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Refine quads (n, 4, 2) by edge-line fitting (module docstring) in ``image`` (2-D uint8
    or float32; for uint8 the interpolated samples are whole grey levels, which changed the
    median corner error on the rendered frames by < 0.001 px and saves converting the whole
    image). ``cells``: code cells across the black square (bits + 2); ``iterations``: fine
    passes after the coarse one. Returns (corners (n, 4, 2), ok (n,) bool); a quad whose
    refinement fails or moves implausibly keeps its input corners with ok False."""
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    return _refine_edges([image], [quads.shape[0]], quads, cells, camera, iterations)


def _refine_edges(images: Sequence[np.ndarray], counts: Sequence[int], quads: np.ndarray,
                  cells: int, camera: CameraModel, iterations: int = 1,
                  coarse_cells: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_edges` of the quads of several images at once: ``quads`` (n, 4, 2) holds
    ``counts[k]`` quads of ``images[k]`` after one another; each image is sampled by its own
    remap call, everything else is one batch (the same numbers as one call per image).
    ``coarse_cells``: the coarse pass searches this many code cells (at least 1 px) either side
    of each edge, for quads predicted rather than found as contours (tracking: the error of a
    prediction has either sign); 0: no coarse pass (a prediction well inside the fine pass's
    window); None: the contour's window (mostly outward, module docstring).

    A pass is about a hundred small numpy operations whatever the number of quads (which is
    what it costs at 5-50 markers), so their count is kept down: the 4n edges are one axis E,
    the profiles are laid out (M, E) (one matmul per weighted sum of the line fits),
    permutations are ``take`` (not fancy indexing) and an undistorted camera skips the
    undistortion. One pass: :func:`_pass_window` (where to look), :func:`_sample_profiles`,
    :func:`_edge_offsets` (where the edge is on each profile), :func:`_fit_edge_lines` and
    :func:`_intersect_lines` (the corners)."""
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    n = quads.shape[0]
    cur = quads.copy()
    if n == 0:
        return cur, np.ones(0, bool)
    ok = max_move2 = None                       # (ok: every quad so far, until the first pass)
    for it in range(0 if coarse_cells != 0 else 1, 1 + max(1, iterations)):
        coarse = it == 0
        coef, t, t_col, powers = _pass_constants(_N_ALONG_COARSE if coarse else _N_ALONG)
        win = _pass_window(cur, cells, coarse, coarse_cells)
        if max_move2 is None:       # (the first pass's edges are the input quads')
            max_move2 = np.maximum(2.5, 0.2 * _min(win.L, 1)) ** 2
        # sample positions base + t_j ab + s_k half nrm (float32) for the M profiles x S
        # samples of each edge, laid out (S, M*E): sample k of every profile in one row, so
        # the per-profile reductions run across rows; one interleaved (x, y) map
        # (written into float32 rows: the float32 values np.stack(...).astype gave)
        basis = np.empty((3, n, 4, 2), np.float32)
        basis[0], basis[1], basis[2] = win.base, win.ab, win.half[..., None] * win.nrm
        basis = basis.reshape(3, 8 * n)
        prof = _sample_profiles(images, counts, coef @ basis, t.size)
        s_hat, valid = _edge_offsets(prof, win.half.reshape(4 * n), t.size)
        alpha, beta, line_ok, frames = _fit_edge_lines(camera, cur, win, t, t_col, powers,
                                                       s_hat, valid)
        new, good = _intersect_lines(alpha, beta, *frames, n)
        if camera.is_distorted:
            new = _distort_pixels(camera, new.reshape(-1, 2)).reshape(n, 4, 2)
        moved = _max(_sum((new - quads) ** 2, -1), 1)
        passed = (_all(line_ok.reshape(n, 4), 1) & _all(good, 1)
                  & (moved < max_move2))                                 # NaN fails too
        ok = passed if ok is None else ok & passed
        cur = np.where(ok[:, None, None], new, quads)
    return cur, ok


class _Window(NamedTuple):
    """One pass's search window per edge (n, 4, ...): edge start ``base`` (shifted by ``off``
    along the outward normal ``nrm``), edge vector ``ab``, length ``L``, unit direction ``e``,
    half-width ``half`` [px] and the window centre's offset ``off`` [px] from the edge (0, or
    (4n,) for the contour's coarse pass)."""

    base: np.ndarray
    ab: np.ndarray
    L: np.ndarray
    e: np.ndarray
    nrm: np.ndarray
    half: np.ndarray
    off: np.ndarray | float


def _pass_window(cur: np.ndarray, cells: int, coarse: bool, coarse_cells: float | None
                 ) -> _Window:
    """Where one pass of :func:`_refine_edges` looks for each edge of the quads ``cur``."""
    # edge k from corner k to k+1: vector ab, length L, unit direction e, outward normal
    ab = cur.take(_NEXT, axis=1) - cur                                         # (n, 4, 2)
    L = np.sqrt(_sum(ab * ab, -1))                                             # (n, 4)
    e = ab / np.maximum(L, 1e-9)[..., None]
    nrm = e[..., ::-1] * _RIGHT
    mid = cur + 0.5 * ab
    inward = _sum((mid - 0.25 * _sum(cur, 1, keepdims=True)) * nrm, -1) < 0
    nrm = np.where(inward[..., None], -nrm, nrm)
    # one code cell across this edge [px]: the quad's width normal to the edge over cells
    cell = np.abs(_sum((mid.take(_OPP, axis=1) - mid) * nrm, -1)) / cells       # (n, 4)
    if coarse and coarse_cells is not None:
        # a predicted quad: symmetric about the prediction (its error has either sign).
        # The window's inner end must stay on the one-cell black border (a profile needs
        # dark inside and bright outside to count), so the caller keeps it under a cell
        return _Window(cur, ab, L, e, nrm, np.maximum(coarse_cells * cell, 1.0), 0.0)
    if coarse:
        # coarse: the contour lies on or inside the black square's edge (by up to about
        # half the adaptive-threshold window when the dark border is thresholded as a
        # ring and the ring's inner boundary is the candidate), so search mostly outward;
        # only rising (dark to bright) steps count, the bits' edges and the quiet zone's
        # outer edge fall, so a window over a cell wide is safe
        lo = -np.maximum(_COARSE_IN * cell, np.minimum(1.5, 0.6 * cell))
        hi = np.maximum(_COARSE_OUT * cell, 2.0)
        off = 0.5 * (hi + lo)
        return _Window(cur + off[..., None] * nrm, ab, L, e, nrm, 0.5 * (hi - lo),
                       off.reshape(-1))
    # fine: symmetric, under one code cell (data bits and floor stay out)
    return _Window(cur, ab, L, e, nrm, np.minimum(np.maximum(0.7 * cell, 1.0), 5.0), 0.0)


def _sample_profiles(images: Sequence[np.ndarray], counts: Sequence[int], maps: np.ndarray,
                     m_along: int) -> np.ndarray:
    """The intensity profiles (S, M*E) float32 at the sample map ``maps`` (S*M, 2E) (rows:
    sample k of profile j; E = 4 x the quads, ``counts[k]`` of them in ``images[k]``)."""
    if len(images) == 1:
        prof = cv2.remap(images[0], maps.reshape(_N_ACROSS, -1, 2), None, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        return prof.astype(np.float32)
    # each image's edges: a range of E in every profile row
    maps = maps.reshape(_N_ACROSS, m_along, -1, 2)
    parts, e0 = [], 0
    for image, c in zip(images, counts):
        if c:
            part = np.ascontiguousarray(maps[:, :, e0:e0 + 4 * c])
            parts.append(cv2.remap(image, part.reshape(_N_ACROSS, -1, 2), None,
                                   cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
                                   ).reshape(_N_ACROSS, m_along, -1))
            e0 += 4 * c
    return np.concatenate(parts, axis=2).reshape(_N_ACROSS, -1).astype(np.float32)


def _edge_offsets(prof: np.ndarray, half: np.ndarray, m_along: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per profile (M, E): the edge's offset from the window centre [px] (the centroid of the
    positive derivative, dark inside to bright outside) and whether it counts (a rising
    step of over 15 DN, inside the window); ``half`` (E,) the windows' half-widths."""
    E = half.size
    grad = prof[1:] - prof[:-1]
    grad -= 0.2 * _max(grad, 0)
    np.maximum(grad, 0.0, out=grad)
    wsum, first = _MOMENTS_T @ grad                              # per profile: sum, first
    contrast = _CONTRAST @ prof                                  # 2 x (bright out - dark in)
    s_hat = (first / np.maximum(wsum, 1e-9)).reshape(m_along, E) * half        # (M, E)
    valid = (((wsum > 0) & (contrast > 30.0)).reshape(m_along, E)
             & (np.abs(s_hat) < 0.95 * half))
    return s_hat, valid


def _fit_edge_lines(camera: CameraModel, cur: np.ndarray, win: _Window, t: np.ndarray,
                    t_col: np.ndarray, powers: np.ndarray, s_hat: np.ndarray,
                    valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
    """The line of each edge through its edge points: ``alpha, beta, ok`` (E,) of
    ``d = alpha + beta tau`` in the edge's frame (tau along the edge from its start corner,
    d across it, outward) and the frames ``(o, e_dir, nrm)`` (E, 2) each. The profiles run
    along the normal, so the noise is in d only and the line is fitted by weighted least
    squares of d on tau; with distortion, in the undistorted image (same frames there, one
    undistortion call for the edge points and the corners)."""
    n = cur.shape[0]
    E = 4 * n
    if camera.is_distorted:
        m_along = t.size
        pts = (win.base.reshape(E, 2) + t[:, None, None] * win.ab.reshape(E, 2)
               + s_hat[..., None] * win.nrm.reshape(E, 2))                         # (M, E, 2)
        und = undistort_pixels(camera, np.concatenate((pts.reshape(-1, 2), cur.reshape(-1, 2))))
        pts = und[:m_along * E].reshape(m_along, E, 2)
        o, e_dir, nrm_u = (x.reshape(E, 2) for x in _edge_frames(und[m_along * E:]
                                                                    .reshape(n, 4, 2)))
        rel = pts - o
        alpha, beta, ok = _fit_lines((rel * e_dir).sum(-1), (rel * nrm_u).sum(-1), valid)
        return alpha, beta, ok, (o, e_dir, nrm_u)
    alpha, beta, ok = _fit_lines(t_col, s_hat + win.off, valid, powers)          # tau = t L
    return (alpha, beta / np.maximum(win.L.reshape(E), 1e-9), ok,
            (cur.reshape(E, 2), win.e.reshape(E, 2), win.nrm.reshape(E, 2)))


def _intersect_lines(alpha: np.ndarray, beta: np.ndarray, o: np.ndarray, e_dir: np.ndarray,
                     nrm: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners (n, 4, 2) where the lines of edges k-1 and k meet, and whether they do (n, 4).
    Line d = alpha + beta tau  <=>  (nrm - beta e) . (p - o) = alpha: homogeneous lines
    (l_x, l_y, -(l . o) - alpha); the corner is their cross product."""
    lines = np.empty((4 * n, 3))
    lines[:, :2] = nrm - beta[:, None] * e_dir
    lines[:, 2] = -_sum(lines[:, :2] * o, -1) - alpha
    lines = lines.reshape(n, 4, 3)
    lp = lines.take(_PREV, axis=1)
    P = (lp.take(_CROSS_A, axis=2) * lines.take(_CROSS_B, axis=2)
         - lp.take(_CROSS_B, axis=2) * lines.take(_CROSS_A, axis=2))             # (n, 4, 3)
    good = np.abs(P[..., 2]) > 1e-12 * _max(np.abs(P[..., :2]), -1)
    return P[..., :2] / np.where(good, P[..., 2], 1.0)[..., None], good


def _edge_frames(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For quads (n, 4, 2): each edge's start corner (edge k runs from corner k to k+1), unit
    direction and unit outward normal (away from the quad's centre), each (n, 4, 2)."""
    ab = quads.take(_NEXT, axis=1) - quads
    e = ab / np.maximum(np.sqrt((ab * ab).sum(-1, keepdims=True)), 1e-9)
    nrm = e[..., ::-1] * _RIGHT                                                 # right normal
    rel = quads + 0.5 * ab - 0.25 * quads.sum(1, keepdims=True)
    return quads, e, np.where(((rel * nrm).sum(-1) < 0)[..., None], -nrm, nrm)


def _fit_lines(t: np.ndarray, d: np.ndarray, valid: np.ndarray, powers: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares lines ``d = alpha + beta t`` through the valid points of each
    edge (d, valid (M, E): M points on each of E edges; t the along-edge positions, either
    (M, 1) shared by all edges or (M, E)), refitted once without points beyond 3 sigmas of
    the residual (at least 0.25 px; when no point is beyond, the refit would repeat the fit
    and is skipped: on the rendered frames it is nearly always so). ``powers``: (3, M) rows
    1, t, t^2 for a shared t (computed when not given). Returns alpha, beta and ok (>= 4
    points left), each (E,)."""
    w = valid.astype(np.float64)
    shared = t.shape[1] == 1
    if shared and powers is None:
        powers = np.stack((np.ones(t.shape[0]), t[:, 0], t[:, 0] ** 2))       # (3, M)
    for _ in range(2):
        wd = w * d
        if shared:
            sums = powers @ w                                                 # (3, E)
            sums_d = powers[:2] @ wd                                          # (2, E)
            sw, st, stt = sums
            sd, std = sums_d
        else:
            sw, st, stt = w.sum(0), (w * t).sum(0), (w * t * t).sum(0)
            sd, std = wd.sum(0), (wd * t).sum(0)
        sw = np.maximum(sw, 1e-9)
        det = sw * stt - st * st
        num, pos = sw * std - st * sd, det > 0
        beta = num / det if _all(pos, None) else \
            np.divide(num, det, out=np.full(det.shape, np.nan), where=pos)
        alpha = (sd - beta * st) / sw
        res = d - alpha - beta * t
        thr = np.maximum(3.0 * np.sqrt(_sum(w * res * res, 0) / sw), 0.25)
        kept = w * (np.abs(res) <= thr)
        if not _any(kept != w, None):
            break                      # nothing rejected: the refit would be this fit again
        w = kept
    else:
        sw = _sum(kept, 0)
    # (without a refit sw counts kept's points: exact sums of 0 and 1, 1e-9 for none)
    ok = (sw >= 4) & np.isfinite(alpha) & np.isfinite(beta)
    return alpha, beta, ok
