"""Plain sample types that simulation, bag replay and live topics all feed into the filter."""
from __future__ import annotations

from dataclasses import dataclass, fields
from operator import attrgetter

import numpy as np


#: A unit marker's corners (4, 3) in the marker frame, OpenCV's ArUco order (top-left, top-right,
#: bottom-right, bottom-left of the printed image; what SOLVEPNP_IPPE_SQUARE expects). Times the
#: edge size: the corners of a mapped marker (the vision's object points are these). Here, not in
#: corners.py, so that the detection workers import no numba (0.5 s of CPU at each start).
UNIT_CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
UNIT_CORNERS.flags.writeable = False


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading, in the IMU's own frame (the filter applies the mounting).

    t: stamp [s]; accel: specific force a_meas (3,) [m/s^2], +g on z at rest and level (seed 5);
    gyro: angular rate omega_meas (3,) [rad/s] (seed 3).
    """

    t: float
    accel: np.ndarray
    gyro: np.ndarray


@dataclass(frozen=True, slots=True)
class MarkerObservation:
    """One marker seen in one image: the seed's measurement (7) with its covariance.

    marker_id: the marker's id in the map; r_C_iC: position of marker i relative to the camera, in
    camera (optical) coordinates (3,) [m]; R_C: covariance of r_C_iC (3, 3) [m^2];
    r_G_iG: the marker's mapped position in G (3,) [m].
    """

    marker_id: int
    r_C_iC: np.ndarray
    R_C: np.ndarray
    r_G_iG: np.ndarray
    #: optional, for the single-marker pose fix (start-up and recovery; the update uses only (7)):
    #: the marker's attitude in C as the corners give it (maps marker to camera coordinates,
    #: the better of the two planar solutions), its mapped attitude R_GM (marker -> G), and the
    #: covariance (6, 6) of that pose over [dphi, dt] (rotation exp([dphi x]) R_CM, translation
    #: of r_C, both in C)
    R_CM: np.ndarray | None = None
    R_GM: np.ndarray | None = None
    pose_cov: np.ndarray | None = None
    #: optional, for ``update.measurement: corners`` (:mod:`.corners`): the four corners (4, 2)
    #: as undistorted normalised image coordinates (x/z, y/z in C), OpenCV's order, their
    #: covariance (8, 8) (ordered x0, y0, x1, ...), and the marker's mapped edge size [m]
    corners_n: np.ndarray | None = None
    corners_cov: np.ndarray | None = None
    size: float | None = None


@dataclass(frozen=True, slots=True)
class MarkerFrame:
    """All mapped markers seen in one image at stamp ``t`` [s]. ``time_offset`` [s]: how far
    ``t`` was moved from the camera's stamp onto the IMU clock (s of :mod:`.time_offset`)."""

    t: float
    observations: tuple[MarkerObservation, ...]
    time_offset: float = 0.0


_OBS_NAMES = tuple(f.name for f in fields(MarkerObservation))
_OBS_VALUES = attrgetter(*_OBS_NAMES)
_OBS_INDEX = {name: i for i, name in enumerate(_OBS_NAMES)}


def replace_observation(o: MarkerObservation, **changes) -> MarkerObservation:
    """``dataclasses.replace(o, **changes)`` at a third of its cost (no field introspection per
    call): the update path rebuilds every marker of every image once or twice."""
    v = list(_OBS_VALUES(o))
    for name, value in changes.items():
        v[_OBS_INDEX[name]] = value
    return MarkerObservation(*v)
