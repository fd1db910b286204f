"""The marker map: which markers lie where in the ground frame G, and how big they are.

File format (``config/markers.yaml``)::

    dictionary: DICT_APRILTAG_36h11     # any cv2.aruco predefined dictionary name
    default_size: 0.20                  # black-square edge length [m]
    markers:
      0: {position: [0.0, 0.0, 0.0]}                       # on the floor, facing up
      1: {position: [1.0, 0.0, 0.0], size: 0.15}           # its own size
      2: {position: [2.0, 0.0, 1.0], orientation_xyzw: [0, 0, 0, 1]}

``orientation_xyzw`` rotates marker-frame vectors into G (marker x right, y up in the printed
image, z out of the face, as OpenCV's ArUco marker frame). Default: identity, i.e. flat on the
floor facing up (+z of G), its x along G's x.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..core.measurements import UNIT_CORNERS
from ..core.rotations import matrix_from_quat, quat_from_matrix
from ..errors import MarkerMapError

DEFAULT_DICTIONARY = "DICT_APRILTAG_36h11"

#: The comment every written map file carries: what the keys mean, and the default orientation.
MAP_FILE_NOTE = """# Each marker: position [x, y, z] of its centre in the world frame [m]; optional size (black-square
# edge) [m] and orientation_xyzw, the quaternion rotating marker-frame vectors into the world frame
# (marker x right and y up in the printed image, z out of its face, as OpenCV's ArUco frame).
# Without orientation_xyzw a marker lies in the floor facing up (+z), its x along the world's x:
# the filter's start from a single marker and its marker-yaw update use this orientation, so a
# marker mounted otherwise (on a wall, or turned in the floor) must say so."""


@dataclass(frozen=True)
class Marker:
    """One mapped marker: id, centre position in G [m], edge size [m], R_GM (marker -> G)."""

    marker_id: int
    r_G_iG: np.ndarray
    size: float
    R_GM: np.ndarray = field(default_factory=lambda: np.eye(3))

    def corners_G(self) -> np.ndarray:
        """The four corners in G (4, 3), in OpenCV's ArUco order: top-left, top-right,
        bottom-right, bottom-left of the printed image (marker frame (-s,s), (s,s), (s,-s), (-s,-s))."""
        return self.r_G_iG + (self.size * UNIT_CORNERS) @ self.R_GM.T


@dataclass(frozen=True)
class MarkerMap:
    """The set of mapped markers. ``markers`` maps id -> :class:`Marker`."""

    dictionary: str
    default_size: float
    markers: Mapping[int, Marker]

    def __contains__(self, marker_id: int) -> bool:
        return marker_id in self.markers

    def __len__(self) -> int:
        return len(self.markers)

    def get(self, marker_id: int) -> Marker | None:
        return self.markers.get(marker_id)

    @property
    def ids(self) -> np.ndarray:
        return np.fromiter(self.markers.keys(), dtype=int, count=len(self.markers))

    def positions(self) -> np.ndarray:
        """Marker centres (n, 3) in the order of :attr:`ids`."""
        return np.array([m.r_G_iG for m in self.markers.values()]).reshape(-1, 3)

    # ---- construction and IO -------------------------------------------------------------
    @staticmethod
    def grid(nx: int = 11, ny: int = 11, spacing: float = 1.0, size: float = 0.2,
             origin: tuple[float, float] | None = None, dictionary: str = DEFAULT_DICTIONARY,
             first_id: int = 0) -> "MarkerMap":
        """An nx by ny grid of floor markers ``spacing`` apart, centred on G's origin by default."""
        if nx < 1 or ny < 1 or spacing <= 0 or size <= 0 or size >= spacing:
            raise MarkerMapError(f"grid needs nx, ny >= 1 and 0 < size < spacing; got nx={nx}, "
                                 f"ny={ny}, spacing={spacing}, size={size}")
        if origin is None:
            origin = (-(nx - 1) * spacing / 2.0, -(ny - 1) * spacing / 2.0)
        markers = {}
        for j in range(ny):
            for i in range(nx):
                mid = first_id + j * nx + i
                markers[mid] = Marker(mid, np.array([origin[0] + i * spacing,
                                                     origin[1] + j * spacing, 0.0]), size)
        return MarkerMap(dictionary, size, markers)

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "marker map") -> "MarkerMap":
        """Parse the YAML structure above; MarkerMapError names the entry and the reason."""
        if not isinstance(data, Mapping):
            raise MarkerMapError(f"{source}: top level must be a mapping")
        unknown = set(data) - {"dictionary", "default_size", "markers"}
        if unknown:
            raise MarkerMapError(f"{source}: unknown key(s) {sorted(unknown)}")
        dictionary = data.get("dictionary", DEFAULT_DICTIONARY)
        if not isinstance(dictionary, str) or not dictionary.startswith("DICT_"):
            raise MarkerMapError(f"{source}: 'dictionary' must be a cv2.aruco name like "
                                 f"DICT_APRILTAG_36h11, got {dictionary!r}")
        default_size = _positive(data.get("default_size", 0.2), f"{source}: 'default_size'")
        entries = data.get("markers")
        if not isinstance(entries, Mapping) or not entries:
            raise MarkerMapError(f"{source}: 'markers' must be a non-empty mapping id -> entry")
        markers = {}
        for key, entry in entries.items():
            where = f"{source}: marker {key!r}"
            try:
                mid = int(key)
            except (TypeError, ValueError):
                raise MarkerMapError(f"{where}: the id must be a whole number") from None
            if mid < 0 or str(mid) != str(key).strip():
                raise MarkerMapError(f"{where}: the id must be a non-negative whole number")
            if mid in markers:
                raise MarkerMapError(f"{where}: id given twice")
            if not isinstance(entry, Mapping):
                raise MarkerMapError(f"{where}: entry must be a mapping with 'position'")
            bad = set(entry) - {"position", "size", "orientation_xyzw"}
            if bad:
                raise MarkerMapError(f"{where}: unknown key(s) {sorted(bad)}")
            if "position" not in entry:
                raise MarkerMapError(f"{where}: 'position' is missing")
            pos = _vector(entry["position"], 3, f"{where}: 'position'")
            size = _positive(entry.get("size", default_size), f"{where}: 'size'")
            R = np.eye(3)
            if "orientation_xyzw" in entry:
                q = _vector(entry["orientation_xyzw"], 4, f"{where}: 'orientation_xyzw'")
                try:
                    R = matrix_from_quat(q)
                except ValueError as e:
                    raise MarkerMapError(f"{where}: 'orientation_xyzw' {e}") from None
            markers[mid] = Marker(mid, pos, size, R)
        return MarkerMap(dictionary, default_size, markers)

    @staticmethod
    def load(path: str | Path) -> "MarkerMap":
        from ..core.config import read_yaml_file

        data = read_yaml_file(path, "marker map", MarkerMapError)
        return MarkerMap.from_dict(data, source=str(path))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"dictionary": self.dictionary, "default_size": self.default_size,
                               "markers": {}}
        for mid, m in self.markers.items():
            e: dict[str, Any] = {"position": [round(float(v), 6) for v in m.r_G_iG]}
            if m.size != self.default_size:
                e["size"] = float(m.size)
            if not np.allclose(m.R_GM, np.eye(3)):
                e["orientation_xyzw"] = [round(float(v), 9) for v in quat_from_matrix(m.R_GM)]
            out["markers"][int(mid)] = e
        return out

    def save(self, path: str | Path, header: str = "") -> None:
        import yaml

        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        Path(path).write_text((header + "\n" if header else "") + text)


def _positive(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise MarkerMapError(f"{where} must be a positive number [m], got {v!r}")
    return float(v)


def _vector(v: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise MarkerMapError(f"{where} must be a list of {n} numbers, got {v!r}")
    try:
        arr = np.array([float(c) for c in v])
    except (TypeError, ValueError):
        raise MarkerMapError(f"{where} must hold numbers only, got {v!r}") from None
    if not np.all(np.isfinite(arr)):
        raise MarkerMapError(f"{where} must be finite, got {v!r}")
    return arr
