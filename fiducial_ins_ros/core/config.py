"""The estimator's configuration: one typed, validated object, filled from a nested dict.

Every key is declared once in :data:`ESTIMATOR_PARAMS` with its default, unit, range and a
description. The ROS node declares its parameters from the same table (so the descriptions and
ranges it shows are these), ``config/estimator.yaml`` documents the same keys, and a test checks
that the two agree.

Keys are dotted (``imu.gyro_noise_density``); a YAML file may nest them (``imu: {gyro_...}``) and
may wrap them ROS-style in ``<node_name>: {ros__parameters: {...}}``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from ..errors import ConfigError
from .rotations import matrix_from_quat


@dataclass(frozen=True)
class ParamSpec:
    """One configuration key: dotted name, default, unit, description and allowed range."""

    name: str
    default: Any
    description: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    length: int | None = None          # fixed length for list values
    choices: tuple[str, ...] | None = None

    @property
    def kind(self) -> type:
        if isinstance(self.default, bool):
            return bool
        if isinstance(self.default, (list, tuple)):
            return list
        if isinstance(self.default, int):
            return int
        return type(self.default)

    def validate(self, value: Any) -> Any:
        """Return ``value`` converted to this key's type, or raise ConfigError saying why."""
        where = f"parameter '{self.name}'"
        kind = self.kind
        if kind is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{where} must be true or false, got {value!r}")
            return value
        if kind is str:
            if not isinstance(value, str):
                raise ConfigError(f"{where} must be a string, got {value!r}")
            if self.choices is not None and value not in self.choices:
                raise ConfigError(f"{where} must be one of {list(self.choices)}, got {value!r}")
            return value
        if kind is list:
            if not isinstance(value, (list, tuple, np.ndarray)):
                raise ConfigError(f"{where} must be a list of {self.length} numbers, got {value!r}")
            try:
                arr = [float(v) for v in value]
            except (TypeError, ValueError):
                raise ConfigError(f"{where} must hold numbers only, got {value!r}") from None
            if self.length is not None and len(arr) != self.length:
                raise ConfigError(f"{where} must have {self.length} elements, got {len(arr)}")
            if not all(math.isfinite(v) for v in arr):
                raise ConfigError(f"{where} must be finite, got {value!r}")
            for v in arr:
                self._check_range(v, where)
            return arr
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number{' (' + self.unit + ')' if self.unit else ''}, "
                              f"got {value!r}")
        if kind is int:
            if float(value) != int(value):
                raise ConfigError(f"{where} must be a whole number, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        self._check_range(value, where)
        return value

    def _check_range(self, v: float, where: str) -> None:
        if self.min is not None and v < self.min:
            raise ConfigError(f"{where} must be >= {self.min} {self.unit}, got {v}".rstrip())
        if self.max is not None and v > self.max:
            raise ConfigError(f"{where} must be <= {self.max} {self.unit}, got {v}".rstrip())


#: Every key the filter core reads. Defaults are chosen for a real vehicle, not a still sensor
#: (issue 11; sim/profiles.py documents the numbers they cover): white noise 20x the ADIS16448
#: datasheet densities (vibration multiplies them 10-30x on a vehicle; VINS-Mono's EuRoC settings
#: are 24x / 40x), bias priors that cover MEMS turn-on biases of up to 0.1 rad/s and 0.2 m/s^2,
#: bias random walks that follow temperature drift and scale-factor errors; downward camera at
#: the body origin (camera x = body x, camera z = -body z).
ESTIMATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("gravity", 9.80665, "magnitude g of gravity; g_G = -g e3 (seed 5)", "m/s^2", 9.0, 10.5),
    ParamSpec("imu.orientation_in_body_xyzw", [0.0, 0.0, 0.0, 1.0],
              "rotation of the IMU frame in the body frame, as the quaternion of the TF "
              "body -> imu transform (rotates IMU vectors into body coordinates); any 3-D mounting",
              "", -1.0, 1.0, length=4),
    ParamSpec("imu.gyro_noise_density", 3.4e-3, "gyro white noise Q^g (seed 3), continuous PSD sqrt",
              "rad/s/sqrt(Hz)", 1e-7, 1.0),
    ParamSpec("imu.gyro_bias_random_walk", 1.0e-4, "gyro bias random walk Q^{beta_g} (seed 4)",
              "rad/s^2/sqrt(Hz)", 1e-9, 1.0),
    ParamSpec("imu.accel_noise_density", 4.0e-2, "accelerometer white noise Q^a (seed 5)",
              "m/s^2/sqrt(Hz)", 1e-6, 10.0),
    ParamSpec("imu.accel_bias_random_walk", 6.0e-3, "accelerometer bias random walk Q^{beta_a} (seed 6)",
              "m/s^3/sqrt(Hz)", 1e-8, 10.0),
    ParamSpec("imu.max_dt", 0.05, "longest IMU interval integrated in one step; a longer gap is "
              "bridged in steps of the nominal period, holding the last reading, and counted", "s",
              1e-4, 5.0),
    ParamSpec("imu.max_accel", 490.0, "readings with a larger specific force norm (50 g) are rejected",
              "m/s^2", 1.0, 5000.0),
    ParamSpec("imu.max_gyro", 35.0, "readings with a larger rate norm are rejected", "rad/s", 0.1, 500.0),
    ParamSpec("camera.orientation_in_body_xyzw", [1.0, 0.0, 0.0, 0.0],
              "rotation of the camera optical frame in the body frame (TF body -> camera_optical); "
              "its transpose is D^{C/B} of seed (9). Default: looking down, D^{C/B} = D1(pi)",
              "", -1.0, 1.0, length=4),
    ParamSpec("camera.position_in_body", [0.0, 0.0, 0.0],
              "camera origin in body coordinates, r_B^{C/B} of seed (9)", "m", -10.0, 10.0, length=3),
    ParamSpec("camera.time_offset", 0.0, "camera-IMU time offset t_d: an image stamped t_cam was "
              "taken at t_cam + t_d on the IMU clock (OpenVINS's calib_camimu_dt convention); a "
              "camera stamped 20 ms late has -0.02", "s", -0.5, 0.5),
    # the time offset as a state (core/time_offset.py)
    ParamSpec("camera.estimate_time_offset", False, "estimate t_d online as a 16th, calibration "
              "state (core/time_offset.py), camera.time_offset being its prior"),
    ParamSpec("camera.time_offset_sigma", 0.02, "prior 1-sigma of t_d when it is estimated",
              unit="s", min=1e-6, max=0.5),
    ParamSpec("camera.time_offset_hold", 2.0, "after each (re)start t_d is only considered (its "
              "uncertainty counted, the estimate held) for this long: a filter that has just "
              "started would read its own transient as a time offset", unit="s", min=0.0, max=60.0),
    ParamSpec("camera.time_offset_rate_window", 0.1, "half width of the window centred on an image "
              "over which the gyro is averaged for t_d's Jacobian (one sample's noise would look "
              "like information); a frame waits for the IMU to pass it", unit="s", min=0.0, max=0.5),
    ParamSpec("gate.probability", 0.999,
              "chi-square gate per marker (3 dof): a marker whose NIS exceeds this quantile is rejected",
              "", 0.5, 1.0 - 1e-12),
    ParamSpec("map.position_sigma", 0.003, "1-sigma of each axis of a mapped marker position: "
              "how well the map is known (tape-measured floors and printed tags: a few mm); added "
              "to the covariance R of every marker measurement (7)", "m", 0.0, 10.0),
    ParamSpec("update.mode", "stacked", "apply the markers of one image as one stacked update or "
              "one by one (same result; sequential is cheaper for many markers)", "",
              choices=("stacked", "sequential")),
    ParamSpec("update.marker_yaw", True, "when an image gives fewer than three accepted markers, "
              "also use their in-plane rotation from their four corners after the position update "
              "(7) (core/marker_yaw.py): with one marker in view it is what observes yaw"),
    ParamSpec("update.measurement", "corners", "what a marker contributes: 'position', its "
              "position relative to the camera (seed (7)), or 'corners', its four corners' "
              "undistorted image coordinates predicted from the state through its mapped pose "
              "and size (core/corners.py: 8 numbers, so one marker in view observes yaw); "
              "markers without corners (signal-level simulation) always give their position", "",
              choices=("position", "corners")),
    ParamSpec("update.max_iterations", 5, "iterated-EKF relinearisations per image at most; they "
              "happen only after a large correction (start-up, after an outage); 1 = plain EKF",
              "", 1, 20),
    ParamSpec("initial.position_sigma", 0.1, "initial 1-sigma of each position axis when the "
              "pose is given rather than solved from markers", "m", 1e-6, 1e3),
    ParamSpec("initial.velocity_sigma", 2.0, "initial 1-sigma of each velocity axis (the filter starts "
              "at rest: this must cover the speed it may really have then)", "m/s", 1e-6, 1e3),
    ParamSpec("initial.attitude_sigma", 0.035, "initial 1-sigma of each Euler angle when the pose is "
              "given rather than solved from markers", "rad", 1e-6, 3.2),
    ParamSpec("initial.accel_bias_sigma", 0.12, "initial 1-sigma of each accelerometer bias axis",
              "m/s^2", 1e-6, 10.0),
    ParamSpec("initial.gyro_bias_sigma", 0.06, "initial 1-sigma of each gyro bias axis", "rad/s",
              1e-8, 1.0),
    ParamSpec("adapt.process_noise", False, "scale the IMU noise densities and bias random walks "
              "(one common factor) so that the marker innovations match their covariance "
              "(core/adaptation.py: covariance matching over a sliding window)"),
    ParamSpec("adapt.window", 4.0, "sliding window of the adaptation's innovation statistic", "s",
              0.1, 60.0),
    ParamSpec("adapt.time_constant", 4.0, "time constant of the adaptation: how slowly the scale "
              "follows the window's statistic", "s", 0.1, 600.0),
    ParamSpec("adapt.min_scale", 0.05, "smallest factor the adaptation may put on the configured "
              "densities", "", 1e-3, 1.0),
    ParamSpec("adapt.max_scale", 20.0, "largest factor the adaptation may put on the configured "
              "densities", "", 1.0, 1e3),
    ParamSpec("adapt.min_frames", 10, "frames with a statistic (a cross term, or one marker's lag "
              "term) the adaptation's window must hold before the scale may move", "", 1, 10000),
    ParamSpec("adapt.settle", 2.0, "after a start or recovery the scale does not move for this "
              "long (a fresh filter's P is the prior's, not Q's)", "s", 0.0, 600.0),
    # ---- fusion (core/history.py, core/startup.py, core/policy.py) ----
    ParamSpec("history.seconds", 1.0, "how far back a late image can still be applied at its own "
              "stamp (IMU samples and states kept for roll-back and replay)", "s", 0.05, 30.0),
    ParamSpec("history.extra_samples", 64, "IMU samples (and filter states) older than "
              "history.seconds kept before the history is trimmed: it is cut in batches of this "
              "many, one list deletion per batch instead of one per IMU sample", "",
              1, 100000),
    ParamSpec("init.min_markers", 3, "markers needed in one image to initialise automatically "
              "from it (and for a recovery's multi-marker fix)", "", 3, 100),
    ParamSpec("init.single_marker", True, "when no image shows init.min_markers markers, start "
              "from the best single marker's four corners (the planar ambiguity resolved by the "
              "accelerometer's up direction)"),
    ParamSpec("time.max_backward_jump", 1.0, "an IMU stamp this much older than the last one (a bag "
              "restarted) resets the filter; smaller steps back are dropped and counted", "s",
              0.0, 3600.0),
    ParamSpec("time.max_imu_gap", 1.0, "no IMU sample for this long resets the filter", "s",
              0.01, 3600.0),
    # ---- the start-up's IMU checks (core/startup.py's module docstring) ----
    ParamSpec("init.still_window", 1.0, "a window this long over which the IMU stood still "
              "before the start gives the gyro bias (and roll and pitch, when it ends at the "
              "start)", "s", 0.05, 60.0),
    ParamSpec("init.still_gyro_std", 0.1, "still: the gyro spread over the window stays below "
              "this", "rad/s", 1e-6, 10.0),
    ParamSpec("init.still_accel_std", 1.5, "still: the specific force spread stays below this "
              "(a vehicle standing with its motors running vibrates: 0.5 m/s^2 in the realistic "
              "profile, which 0.3 never took for still; slow motion fails the drift test)",
              "m/s^2", 1e-6, 100.0),
    ParamSpec("init.still_max_age", 60.0, "a still window that ended longer than this before the "
              "start is not used (the gyro bias may have moved since)", "s", 0.0, 3600.0),
    ParamSpec("init.still_at_start", 0.25, "roll and pitch from the still window only when it "
              "ended at most this long before the start (the vehicle may have tilted since)",
              "s", 0.0, 10.0),
    ParamSpec("init.up_window", 0.1, "'up' is the mean specific force over this long before a "
              "fix", "s", 0.001, 10.0),
    ParamSpec("init.start_accel_allowance", 1.0, "at a start in motion, that mean is gravity "
              "plus an acceleration the filter does not know yet, up to this per axis "
              "(1-sigma): it still fixes a small single marker's tilt to about 6 deg", "m/s^2",
              1e-3, 100.0),
    # ---- divergence recovery (core/recovery.py's module docstring) ----
    ParamSpec("recovery.fail_fraction", 0.5, "a frame fails when more than this fraction of its "
              "usable markers is gated", "", 0.0, 1.0),
    ParamSpec("recovery.min_frames", 5, "failing frames in a row before a recovery", "", 1, 1000),
    ParamSpec("recovery.min_frames_single", 15, "failing frames in a row before a frame that "
              "shows one marker alone may give the fix: over a sparse map a diverged filter may "
              "not see two markers at once for a long time, and a lone wrong map entry must "
              "fail this long first", "", 1, 10000),
    ParamSpec("recovery.window_frames", 15, "frames of the accepted markers' windowed NIS", "",
              1, 10000),
    ParamSpec("recovery.max_window_nis", 6.0, "that windowed NIS per dof above this also counts as "
              "divergence (its chi-square band is about 0.7-1.4)", "", 1.0, 1e6),
    ParamSpec("recovery.holdoff", 1.0, "after a recovery, the next waits at least this long",
              "s", 0.0, 3600.0),
    ParamSpec("recovery.max_holdoff", 4.0, "the hold-off doubles after each recovery that did not "
              "hold (the next one came within five hold-offs), up to this: a persistent fault "
              "must not leave the filter coasting on the IMU for long", "s", 0.0, 3600.0),
    ParamSpec("recovery.inflate_tail_z", 4.75, "the bias covariance is inflated (once per window) "
              "when the windowed NIS exceeds its chi-square quantile at this many standard "
              "normal deviates (about 1e-6)", "", 0.0, 100.0),
    ParamSpec("recovery.inflate_fraction", 0.25, "that inflation adds this fraction of the initial "
              "bias covariance", "", 0.0, 100.0),
    ParamSpec("recovery.fix_agreement", 0.3, "the pose fixes of the last two failing frames must "
              "agree within this in position", "m", 0.0, 100.0),
    ParamSpec("recovery.fix_agreement_angle", 0.17, "... and within this in attitude", "rad",
              0.0, 3.2),
)

_SPECS = {s.name: s for s in ESTIMATOR_PARAMS}


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> dotted keys. A ``{node: {ros__parameters: {...}}}`` wrapper is removed."""
    if prefix == "" and len(d) == 1:
        (only,) = d.values()
        if isinstance(only, Mapping) and set(only) == {"ros__parameters"}:
            d = only["ros__parameters"]
    out: dict[str, Any] = {}
    for k, v in d.items():
        if not isinstance(k, str):
            raise ConfigError(f"configuration key {k!r} is not a string")
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


# Plain (unquoted) scalars are typed as ROS 2's params parser types them (rcl_yaml_param_parser,
# parse.c get_value): the bool words below, else a whole-string C strtol(..., 0) (decimal, 0x hex,
# leading-0 octal), else a whole-string strtod (4e-3, 1e5, .5, +1.0, 5., inf, nan, hex floats)
# or YAML's .inf/.nan; a value out of range (1e999, an int beyond 64 bits as an int) falls
# through to the next type. Everything else is a string (1_000, 2026-12-17); ~ / null stay null.
_ROS_TRUE = {"Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"}
_ROS_FALSE = {"N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"}
_C_INT = re.compile(r"[+-]?(?:0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)")
_C_DEC_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_C_HEX_FLOAT = re.compile(r"[+-]?0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)"
                          r"(?:[pP][+-]?[0-9]+)?")
_C_SPECIAL = re.compile(r"[+-]?(?:inf|infinity|nan)", re.IGNORECASE)
_YAML_SPECIAL = {".nan": math.nan, ".NaN": math.nan, ".NAN": math.nan}
_YAML_SPECIAL.update({f"{sign}{w}": (-math.inf if sign == "-" else math.inf)
                      for sign in ("", "+", "-") for w in (".inf", ".Inf", ".INF")})


def ros_scalar(text: str) -> Any:
    """The value ROS 2's params parser gives the plain YAML scalar ``text`` (see above)."""
    if text in _ROS_TRUE or text in _ROS_FALSE:
        return text in _ROS_TRUE
    if _C_INT.fullmatch(text):
        digits = text.lstrip("+-")
        base = 16 if digits[:2] in ("0x", "0X") else 8 if len(digits) > 1 and digits[0] == "0" \
            else 10
        v = int(digits[2:] if base == 16 else digits, base) * (-1 if text[0] == "-" else 1)
        if -2 ** 63 <= v < 2 ** 63:
            return v
    if text in _YAML_SPECIAL:
        return _YAML_SPECIAL[text]
    if _C_SPECIAL.fullmatch(text):
        return float(text)
    v = None
    if _C_DEC_FLOAT.fullmatch(text):
        v = float(text)
        mantissa = re.split(r"[eE]", text)[0]
    elif _C_HEX_FLOAT.fullmatch(text):
        v = float.fromhex(text)
        mantissa = re.split(r"[pP]", text.lstrip("+-")[2:])[0]
    if v is not None:
        underflow = v == 0.0 and any(c not in "0.+-" for c in mantissa)
        if math.isfinite(v) and not underflow:          # else strtod's ERANGE: a string
            return v
    return text


def _ros_yaml_loader() -> type:
    """A yaml SafeLoader typing plain scalars by :func:`ros_scalar`; mapping keys are never
    booleans (a ``y:`` key stays the string ``y``), numbers there stay numbers (marker ids)."""
    import yaml

    str_tag, ros_tag = "tag:yaml.org,2002:str", "tag:fiducial_ins:ros_scalar"

    class RosLoader(yaml.SafeLoader):
        def resolve(self, kind, value, implicit):
            if kind is yaml.ScalarNode and implicit[0] and value != "<<":     # << : a merge
                if value in ("", "~", "null", "Null", "NULL"):
                    return "tag:yaml.org,2002:null"
                return ros_tag
            return super().resolve(kind, value, implicit)

        def construct_mapping(self, node, deep=False):
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag == ros_tag and \
                        isinstance(ros_scalar(key_node.value), bool):
                    key_node.tag = str_tag
            return super().construct_mapping(node, deep)

    RosLoader.add_constructor(ros_tag, lambda loader, node: ros_scalar(node.value))
    return RosLoader


def read_yaml_file(path: str | Path, what: str, error: type[ConfigError] = ConfigError) -> Any:
    """The parsed content of a YAML file; ``error`` naming ``what`` and the file if it cannot be
    read or is not valid YAML (the one reader for parameters, marker maps and camera infos).
    Unquoted values are typed as ROS 2's own params parser types them (:func:`ros_scalar`)."""
    import yaml

    path = Path(path)
    try:
        return yaml.load(path.read_text(), Loader=_ros_yaml_loader())
    except OSError as e:
        raise error(f"cannot read {what} {path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise error(f"{what} {path} is not valid YAML: {e}") from None


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML parameters file into dotted keys; ConfigError naming the file if it is malformed."""
    path = Path(path)
    data = read_yaml_file(path, "parameters file")
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"parameters file {path} must hold a mapping at the top level")
    return flatten(data)


def validate_params(values: Mapping[str, Any], specs: Iterable[ParamSpec],
                    ignore_prefixes: Iterable[str] = ()) -> dict[str, Any]:
    """Check dotted ``values`` against ``specs``: unknown keys and bad values raise ConfigError.

    Keys missing from ``values`` take their defaults. Keys starting with one of
    ``ignore_prefixes`` are left for another layer to check.
    """
    table = {s.name: s for s in specs}
    ignore = tuple(ignore_prefixes)
    unknown = [k for k in values if k not in table and not k.startswith(ignore)]
    if unknown:
        raise ConfigError(f"unknown parameter(s) {sorted(unknown)}; known: {sorted(table)}")
    out = {}
    for name, spec in table.items():
        out[name] = spec.validate(values[name]) if name in values else spec.validate(spec.default)
    return out


#: RecoverySettings' fields -> their ``recovery.`` keys
_RECOVERY_KEYS = {"fail_fraction": "fail_fraction", "min_frames": "min_frames",
                  "window_frames": "window_frames", "max_window_nis": "max_window_nis",
                  "holdoff_s": "holdoff", "max_holdoff_s": "max_holdoff",
                  "inflate_tail_z": "inflate_tail_z", "inflate_fraction": "inflate_fraction",
                  "fix_agreement_m": "fix_agreement", "fix_agreement_rad": "fix_agreement_angle",
                  "min_frames_single": "min_frames_single"}


@dataclass(frozen=True)
class RecoverySettings:
    """Divergence detection and recovery (core/recovery.py's module docstring): the
    ``recovery.`` keys of :data:`ESTIMATOR_PARAMS`. Times [s]."""

    fail_fraction: float = 0.5
    min_frames: int = 5
    window_frames: int = 15
    max_window_nis: float = 6.0
    holdoff_s: float = 1.0
    max_holdoff_s: float = 4.0
    inflate_tail_z: float = 4.75
    inflate_fraction: float = 0.25
    fix_agreement_m: float = 0.3
    fix_agreement_rad: float = 0.17
    min_frames_single: int = 15
    # not parameters: a recovery within holdoff_reset_after holdoffs of the last one doubles
    # (holdoff_growth) the holdoff, up to max_holdoff_s; its velocity uses the IMU reading at its
    # fix only when one is within accel_at_fix_max_s [s] of it
    holdoff_growth: float = 2.0
    holdoff_reset_after: float = 5.0
    accel_at_fix_max_s: float = 0.05

    @staticmethod
    def from_values(p: Mapping[str, Any]) -> "RecoverySettings":
        """From the validated dotted values ``p`` (every ``recovery.`` key present)."""
        return RecoverySettings(**{f: p[f"recovery.{k}"] for f, k in _RECOVERY_KEYS.items()})


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything the EKF needs, validated. Build with :meth:`from_params` or :meth:`default`."""

    gravity: float
    D_BI: np.ndarray            # maps IMU coordinates to body coordinates (3, 3)
    gyro_noise_density: float
    gyro_bias_random_walk: float
    accel_noise_density: float
    accel_bias_random_walk: float
    imu_max_dt: float
    imu_max_accel: float
    imu_max_gyro: float
    D_CB: np.ndarray            # seed's D^{C/B}: maps body coordinates to camera coordinates
    r_B_CB: np.ndarray          # seed's r_B^{C/B} [m]
    gate_probability: float
    update_mode: str
    update_max_iterations: int
    initial_sigmas: np.ndarray = field(repr=False)  # (15,) 1-sigma per state
    map_position_sigma: float = 0.0                 # [m] per axis, added to every R of (7)
    update_measurement: str = "corners"             # "position" (7) or "corners" (core/corners)
    update_marker_yaw: bool = False
    camera_time_offset: float = 0.0                 # [s] t_IMU = t_cam + this
    camera_estimate_time_offset: bool = False       # t_d as a state (core/time_offset.py)
    camera_time_offset_sigma: float = 0.02          # [s] its prior sigma
    camera_time_offset_hold: float = 2.0            # [s] considered, not moved, after a start
    camera_time_offset_rate_window: float = 0.1     # [s] half window of the gyro mean
    adapt_process_noise: bool = False               # core/adaptation.py
    adapt_window: float = 4.0                       # [s]
    adapt_time_constant: float = 4.0                # [s]
    adapt_scale_bounds: tuple[float, float] = (0.05, 20.0)   # on the densities
    adapt_min_frames: int = 10
    adapt_settle: float = 2.0                       # [s]
    # the fusion's own numbers (core/history.py, core/startup.py, core/policy.py)
    history_s: float = 1.0                          # [s] history.seconds
    history_extra_samples: int = 64                 # history.extra_samples
    init_min_markers: int = 3                       # init.min_markers
    init_single_marker: bool = True                 # init.single_marker
    still_window_s: float = 1.0                     # [s] init.still_window
    still_gyro_std: float = 0.1                     # [rad/s] init.still_gyro_std
    still_accel_std: float = 1.5                    # [m/s^2] init.still_accel_std
    still_max_age_s: float = 60.0                   # [s] init.still_max_age
    still_at_start_s: float = 0.25                  # [s] init.still_at_start
    still_check_fraction: float = 0.25              # the still check runs every this fraction
    still_coverage_fraction: float = 0.9            # of the window, once samples span this of it
    up_window_s: float = 0.1                        # [s] init.up_window
    start_accel_allowance: float = 1.0              # [m/s^2] init.start_accel_allowance
    max_backward_jump_s: float = 1.0                # [s] time.max_backward_jump
    max_imu_gap_s: float = 1.0                      # [s] time.max_imu_gap
    recovery: RecoverySettings = field(default_factory=RecoverySettings)   # recovery.*

    @property
    def gate_nis(self) -> float:
        """The NIS gate per marker: the ``gate_probability`` quantile of chi-square, 3 dof."""
        return chi2_quantile(self.gate_probability, 3)

    def gate_nis_dof(self, dof: int) -> float:
        """The NIS gate of a measurement with ``dof`` degrees of freedom (8: a marker's corners)."""
        return chi2_quantile(self.gate_probability, dof)

    @staticmethod
    def from_params(values: Mapping[str, Any], ignore_prefixes: Iterable[str] = ()) -> "EstimatorConfig":
        """Build from dotted (or nested) keys; raises ConfigError naming the key and the reason."""
        if any(isinstance(v, Mapping) for v in values.values()):
            values = flatten(values)
        p = validate_params(values, ESTIMATOR_PARAMS, ignore_prefixes)
        try:
            D_BI = matrix_from_quat(p["imu.orientation_in_body_xyzw"])
        except ValueError as e:
            raise ConfigError(f"parameter 'imu.orientation_in_body_xyzw': {e}") from None
        try:
            R_BC = matrix_from_quat(p["camera.orientation_in_body_xyzw"])
        except ValueError as e:
            raise ConfigError(f"parameter 'camera.orientation_in_body_xyzw': {e}") from None
        sig = np.repeat([p["initial.position_sigma"], p["initial.velocity_sigma"],
                         p["initial.attitude_sigma"], p["initial.accel_bias_sigma"],
                         p["initial.gyro_bias_sigma"]], 3)
        return EstimatorConfig(
            gravity=p["gravity"], D_BI=D_BI,
            gyro_noise_density=p["imu.gyro_noise_density"],
            gyro_bias_random_walk=p["imu.gyro_bias_random_walk"],
            accel_noise_density=p["imu.accel_noise_density"],
            accel_bias_random_walk=p["imu.accel_bias_random_walk"],
            imu_max_dt=p["imu.max_dt"], imu_max_accel=p["imu.max_accel"],
            imu_max_gyro=p["imu.max_gyro"],
            D_CB=R_BC.T.copy(), r_B_CB=np.asarray(p["camera.position_in_body"], dtype=float),
            gate_probability=p["gate.probability"], update_mode=p["update.mode"],
            update_measurement=p["update.measurement"],
            update_max_iterations=p["update.max_iterations"],
            initial_sigmas=sig, map_position_sigma=p["map.position_sigma"],
            update_marker_yaw=p["update.marker_yaw"],
            camera_time_offset=p["camera.time_offset"],
            camera_estimate_time_offset=p["camera.estimate_time_offset"],
            camera_time_offset_sigma=p["camera.time_offset_sigma"],
            camera_time_offset_hold=p["camera.time_offset_hold"], camera_time_offset_rate_window=(
                p["camera.time_offset_rate_window"]),
            adapt_process_noise=p["adapt.process_noise"], adapt_window=p["adapt.window"],
            adapt_time_constant=p["adapt.time_constant"],
            adapt_scale_bounds=(p["adapt.min_scale"], p["adapt.max_scale"]),
            adapt_min_frames=p["adapt.min_frames"], adapt_settle=p["adapt.settle"],
            history_s=p["history.seconds"], history_extra_samples=p["history.extra_samples"],
            init_min_markers=p["init.min_markers"], init_single_marker=p["init.single_marker"],
            still_window_s=p["init.still_window"], still_gyro_std=p["init.still_gyro_std"],
            still_accel_std=p["init.still_accel_std"], still_max_age_s=p["init.still_max_age"],
            still_at_start_s=p["init.still_at_start"], up_window_s=p["init.up_window"],
            start_accel_allowance=p["init.start_accel_allowance"],
            max_backward_jump_s=p["time.max_backward_jump"], max_imu_gap_s=p["time.max_imu_gap"],
            recovery=RecoverySettings.from_values(p),
        )

    @staticmethod
    def default() -> "EstimatorConfig":
        return EstimatorConfig.from_params({})

    def initial_covariance(self) -> np.ndarray:
        return np.diag(self.initial_sigmas ** 2)


def chi2_upper_tail(x: float, dof: int) -> float:
    """``Q(x) = P(chi2_dof > x)`` for an integer dof >= 1, in closed form: for even dof
    ``exp(-x/2) sum_{j<dof/2} (x/2)^j / j!``; for odd dof ``erfc(sqrt(x/2))`` plus
    ``exp(-x/2) sum_{j=1}^{(dof-1)/2} (x/2)^(j-1/2) / Gamma(j+1/2)``."""
    h = 0.5 * x
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for j in range(1, dof // 2):
            term *= h / j
            total += term
        return math.exp(-h) * total
    total = math.erfc(math.sqrt(h))
    term = math.sqrt(h) / math.gamma(1.5)          # (x/2)^(1/2) / Gamma(3/2)
    for j in range(1, (dof - 1) // 2 + 1):
        total += math.exp(-h) * term
        term *= h / (j + 0.5)
    return total


def chi2_quantile(p: float, dof: int = 3) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` (integer >= 1) degrees of
    freedom (what ``scipy.stats.chi2.ppf(p, dof)`` gives, to a few ulp; importing scipy.stats
    costs 0.4-0.5 s of start-up, more than the rest of the filter's imports). Newton's method on
    the upper tail :func:`chi2_upper_tail` (so that p near 1 keeps its precision), from the
    Wilson-Hilferty approximation. ``p`` in (0, 1)."""
    p = float(p)
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi-square quantile of p = {p}: p must be in (0, 1)")
    if int(dof) != dof or dof < 1:
        raise ValueError(f"chi-square quantile with {dof} dof: dof must be an integer >= 1")
    from statistics import NormalDist

    k = int(dof)
    q = 1.0 - p
    z = NormalDist().inv_cdf(p)
    c = 2.0 / (9.0 * k)
    x = max(k * (1.0 - c + z * math.sqrt(c)) ** 3, 1e-6)
    log_norm = 0.5 * k * math.log(2.0) + math.lgamma(0.5 * k)
    for _ in range(100):
        tail = chi2_upper_tail(x, k)
        pdf = math.exp((0.5 * k - 1.0) * math.log(x) - 0.5 * x - log_norm)
        step = (tail - q) / pdf if p > 0.5 else ((1.0 - tail) - p) / -pdf
        x_new = x + step
        if x_new <= 0.0:
            x_new = 0.5 * x
        if abs(x_new - x) <= 1e-15 * x:
            return x_new
        x = x_new
    return x
