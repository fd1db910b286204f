"""The camera model: plain data with sensor_msgs/CameraInfo semantics, numpy only.

``K`` (3, 3) intrinsics, ``D`` distortion coefficients, ``distortion_model`` one of
``plumb_bob`` (k1, k2, t1, t2, k3; also ``rational_polynomial`` with 8) or ``equidistant``
(k1..k4, the fisheye model), ``width`` and ``height`` in pixels. Camera frame: ROS optical
(z forward, x right, y down in the image).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics as in sensor_msgs/CameraInfo."""

    K: np.ndarray
    width: int
    height: int
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float).reshape(3, 3)
        D = np.asarray(self.D, dtype=float).ravel()
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        problems = self.check()
        if problems:
            raise ConfigError("invalid camera model: " + "; ".join(problems))
        self._derive()

    def _derive(self) -> None:
        """Derived constants, read per image by the detector and the measurement (the model is
        frozen; ``is_distorted`` alone was a few microseconds of np.any per call)."""
        K = self.K
        # equidistant is never a pinhole: with all k_i = 0 it is still the f-theta mapping
        object.__setattr__(self, "_distorted", bool(np.any(self.D != 0.0))
                           or self.distortion_model == "equidistant")
        object.__setattr__(self, "_intrinsics", (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                                 float(K[1, 2]), float(K[0, 1])))
        # (fx, fy) and (cx, cy) as arrays: a pinhole without skew projects in two operations
        object.__setattr__(self, "_focal", np.array([float(K[0, 0]), float(K[1, 1])]))
        object.__setattr__(self, "_centre", np.array([float(K[0, 2]), float(K[1, 2])]))

    def __setstate__(self, state: dict) -> None:
        # unpickling (also of a model pickled before the derived constants existed)
        self.__dict__.update(state)
        self._derive()

    def check(self) -> list[str]:
        """Reasons why this model is unusable (empty when it is fine)."""
        out = []
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))
                and self.width > 0 and self.height > 0):
            out.append(f"width and height must be positive whole numbers, got {self.width}x{self.height}")
        if not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            out.append("K must be finite with fx, fy > 0")
        if not np.all(np.isfinite(self.D)):
            out.append("D must be finite")
        if self.distortion_model not in DISTORTION_MODELS:
            out.append(f"distortion_model must be one of {DISTORTION_MODELS}, got {self.distortion_model!r}")
        elif self.distortion_model == "equidistant" and self.D.size != 4:
            out.append(f"equidistant distortion needs 4 coefficients, got {self.D.size}")
        elif self.distortion_model != "equidistant" and self.D.size not in (0, 4, 5, 8, 12, 14):
            out.append(f"{self.distortion_model} needs 4, 5 or 8 coefficients, got {self.D.size}")
        return out

    @property
    def fx(self) -> float:
        return self._intrinsics[0]

    @property
    def fy(self) -> float:
        return self._intrinsics[1]

    @property
    def cx(self) -> float:
        return self._intrinsics[2]

    @property
    def cy(self) -> float:
        return self._intrinsics[3]

    @property
    def skew(self) -> float:
        """K[0, 1]."""
        return self._intrinsics[4]

    @property
    def intrinsics(self) -> tuple[float, float, float, float, float]:
        """``(fx, fy, cx, cy, skew)`` as floats."""
        return self._intrinsics

    @property
    def is_distorted(self) -> bool:
        return self._distorted

    @staticmethod
    def from_fov(width: int = 640, height: int = 480, hfov_deg: float = 90.0,
                 D: Any = None, distortion_model: str = "plumb_bob") -> "CameraModel":
        """A centred pinhole camera with square pixels and the given horizontal field of view."""
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return CameraModel(K, int(width), int(height),
                           np.zeros(5) if D is None else np.asarray(D, float), distortion_model)

    @staticmethod
    def from_camera_info_dict(d: Mapping[str, Any]) -> "CameraModel":
        """From a CameraInfo-like mapping (ROS 2 ``k``/``d`` or ROS 1 ``K``/``D`` field names, or
        the camera_calibration YAML layout with ``camera_matrix: {data: [...]}``)."""
        def pick(*names):
            for n in names:
                if n in d:
                    v = d[n]
                    return v["data"] if isinstance(v, Mapping) and "data" in v else v
            return None
        K = pick("k", "K", "camera_matrix")
        if K is None:
            raise ConfigError("camera info has no K / k / camera_matrix")
        D = pick("d", "D", "distortion_coefficients")
        width = pick("width", "image_width")
        height = pick("height", "image_height")
        model = pick("distortion_model") or "plumb_bob"
        return CameraModel(np.asarray(K, float), int(width), int(height),
                           np.zeros(5) if D is None else np.asarray(D, float), str(model))

    def to_camera_info_dict(self) -> dict[str, Any]:
        return {"width": int(self.width), "height": int(self.height),
                "distortion_model": self.distortion_model,
                "k": [float(v) for v in self.K.ravel()], "d": [float(v) for v in self.D]}

    # ---- projection (numpy; matches cv2.projectPoints / cv2.fisheye.projectPoints) ---------
    def project(self, p_C: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of camera-frame points ``p_C`` (n, 3); points behind the camera give NaN."""
        p = np.asarray(p_C, dtype=float)
        if p.ndim < 2:                                  # (np.atleast_2d's shapes)
            p = p.reshape(1, -1)
        z = p[:, 2]
        # (a NaN depth behind the camera: dividing by it gives NaN without a warning. The
        # per-call cost, not the points', is what the tracked frames' few-dozen-point
        # projections pay, so the operations are few)
        xy = p[:, :2] / np.where(z > 1e-9, z, np.nan)[:, None]
        fx, fy, cx, cy, sk = self._intrinsics
        if not self._distorted and not sk:
            return xy * self._focal + self._centre          # fx x + cx, fy y + cy
        xd, yd = self.distort_normalized(xy[:, 0], xy[:, 1])
        uv = np.empty((z.shape[0], 2))
        uv[:, 0] = fx * xd + sk * yd + cx
        uv[:, 1] = fy * yd + cy
        return uv

    def project_columns(self, p_C: np.ndarray, in_front: bool = False) -> np.ndarray:
        """:meth:`project` of points as columns: pixels (2, m) of ``p_C`` (3, m), the same
        numbers (a pinhole without skew divides the rows in place of transposing them).
        ``in_front``: the caller knows every depth is above 1e-9 (none to replace by NaN)."""
        p = np.asarray(p_C, dtype=float)
        if self._distorted or self._intrinsics[4]:
            return self.project(p.T).T
        z = p[2] if in_front else np.where(p[2] > 1e-9, p[2], np.nan)
        return p[:2] / z * self._focal[:, None] + self._centre[:, None]

    def distort_normalized(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        D = self.D
        if not self.is_distorted:
            return x, y
        if self.distortion_model == "equidistant":
            r = np.hypot(x, y)
            th = np.arctan(r)
            th2 = th * th
            thd = th * (1 + D[0] * th2 + D[1] * th2 ** 2 + D[2] * th2 ** 3 + D[3] * th2 ** 4)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(r > 1e-12, thd / r, 1.0)
            return x * s, y * s
        k = np.zeros(8)
        k[:min(8, D.size)] = D[:8]
        k1, k2, p1, p2, k3, k4, k5, k6 = k
        r2 = x * x + y * y
        radial = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask (n,) of pixels at least ``margin`` px inside the image."""
        uv = np.atleast_2d(uv)
        return ((uv[:, 0] >= margin - 0.5) & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= margin - 0.5) & (uv[:, 1] <= self.height - 0.5 - margin))
