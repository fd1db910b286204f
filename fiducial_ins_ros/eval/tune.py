"""``fiducial_ins tune BAG``: the noise parameters of a user's own recording, from the recording.

Two steps, each on what the bag can tell:

1. **Allan deviation** of the gyro and the accelerometer over the longest still segment of the
   bag (consecutive 1 s windows that pass the filter's own still test,
   :func:`~fiducial_ins_ros.core.initialization.still_window`): the overlapping Allan variance
   fitted with ``N^2 / tau + K^2 tau / 3 + R^2 tau^2 / 2`` (white noise, rate random walk, a rate
   ramp for slow drift), weighted by each tau's number of independent clusters. ``N`` is the
   white-noise density (the -1/2 slope read at tau = 1 s), ``K`` the bias random walk (the +1/2
   slope at tau = 3 s; reported only where the segment is long enough to show it, at least 30 s:
   shorter segments cannot tell it from the white noise). The densities found are the start of
   step 2 and its lower bound (vibration in motion only adds noise to a still sensor's).
2. **Maximum likelihood of the innovations**: the bag is detected and measured **once** (the
   package's :class:`~fiducial_ins_ros.vision.measurement.MarkerMeasurer` through the
   :class:`~fiducial_ins_ros.pipeline.Pipeline`, as ``fiducial_ins run`` measures it; R from the
   params' corner model, ``vision.corner_noise`` treated as ``fixed``), keeping the IMU samples
   and the marker frames in bag order. Every evaluation of a candidate is then a
   :class:`~fiducial_ins_ros.core.fusion.FusionEstimator` run over them with the candidate's
   parameters, scored by ``sum(log det S + y' S^-1 y)`` over the markers of the images from
   ``burn_in_s`` after the first marker on (the innovations' -2 log likelihood up to a
   constant). The gate stays the params' own; a gated marker counts ``log det S + gate`` (its NIS
   capped at the gate), so that candidates that gate different markers stay comparable.
   Tuned: ``imu.accel_noise_density``, ``imu.gyro_noise_density`` (log scale), the corner noise
   as one scale ``k`` of the corner model (R of (7) is linear in the corner variance: the
   candidate multiplies every marker's R by ``k^2``; written as ``vision.sigma_px`` and
   ``vision.sigma_edge_px`` times ``k``), and ``camera.time_offset``.

The optimiser (:func:`optimise`) is a batched coordinate search: each round evaluates
``centre +- step`` along every parameter as one batch (local processes by default, a Dask cluster
with ``scheduler``: :class:`.jobs.JobRunner`), fits a parabola per parameter, then tries half,
all and twice the parabolas' combined move and the best single probe as a second batch; a move
is taken only if it lowers the objective by more than ``MIN_GAIN`` (the objective is -2 log L: a
likelihood-ratio step); a step halves where the centre stays best along it and grows where the
parabola's minimum lies beyond twice the step. The search ends when a round at the finest
steps gains less than 3.84 (chi-square 1 dof, 95 %). Then one more batch probes each parameter at
+-25 % (+-1 ms for the time offset) around the optimum: the parabola's curvature gives its 95 %
interval; a density the innovations cannot pin within a factor of 2 keeps its
start (Allan's, or the params') and says so in the params file.

**t_d's value and interval** come from a second look (:func:`profile_time_offset`): the
innovations' profile along t_d with the other parameters at the optimum and the gate open
(``TIME_OFFSET_PROFILE_GATE``), a parabola fitted over a grid: with the params' gate the
objective steps where markers change sides of the gate, which put the search's t_d 11 ms off on
the realistic figure-eight at a half width of 0.3 ms.

**How the file treats t_d** (:func:`time_offset_mode`): held at the value found where its 95 %
interval moves the markers (the bag's RMS speed times the half width) by less than the tuned
filter's own position sigma; otherwise the file sets ``camera.estimate_time_offset`` with the
value found as the online estimate's prior (sigma: the half width, at least
``TIME_OFFSET_SIGMA_FLOOR``), because the likelihood's interval along t_d understates what the
bag leaves open (the gate makes the objective ragged there). "After" is evaluated as the file
has the filter run.

Also tuned: ``map.position_sigma`` (log scale from 10 um; an exact map ends at the floor). Not
tuned: the bias random walks (a short bag cannot see them; the Allan fit reports them from a
still segment of 30 s or more), the gate, the initial sigmas (the params' as given). The filter
always starts itself from the markers here (``init.use_given_pose`` is not replayed).

What the innovations cannot see: an error that every marker of an image shares (a range bias of
the corner detector, say) moves the position, not the innovations. On simulated bags the tuned
filter's position NEES (3 dof, printed when the bag has ground truth) is the check.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..core.measurements import ImuSample, MarkerFrame
from ..core.state import POS, VEL
from ..errors import BagError, ConfigError, InputRejected

__all__ = ["allan_deviation", "AllanFit", "fit_allan", "still_segments", "ImuNoiseFit",
           "imu_noise_from_still", "TuneData", "measure_bag", "Evaluation", "evaluate",
           "TuneParameter", "optimise", "TuneResult", "tune", "params_file_text", "TUNED_KEYS",
           "MIN_GAIN", "profile_time_offset"]

#: objective decrease [-2 log L] a move must bring to be taken (a likelihood-ratio step: 1 is
#: e^0.5 in likelihood); smaller gains are noise of the search, not information
MIN_GAIN = 1.0
#: -2 log L rise that bounds a 95 % interval of one parameter (chi-square 1 dof)
CHI2_1_95 = 3.841
#: the smallest map sigma searched [m] (log scale: 0 is not reachable; 10 um is an exact map)
MAP_SIGMA_FLOOR = 1e-5
#: lowest density searched, over Allan's: a moving sensor is no quieter than a still one, less
#: the Allan estimate's own error (a few % on a 3 s segment at 200 Hz)
ALLAN_FLOOR = 0.9
#: shortest still segment [s] whose Allan deviation is used
MIN_STILL_S = 2.0
#: shortest still segment [s] whose Allan deviation is read for the bias random walk
MIN_STILL_RANDOM_WALK_S = 30.0

#: least prior sigma [s] of t_d where the written file has the filter estimate it: what one
#: bag's likelihood was wrong by (the figure-eight's ideal bag: 1.7 ms, see
#: :func:`time_offset_mode`); also about what an auto-exposure camera's stamp moves by, its
#: exposure's mid-point shifting by half the change of a 5-20 ms exposure
TIME_OFFSET_SIGMA_FLOOR = 0.002

#: the gate (chi-square quantile, 3 dof) of the runs of t_d's profile (:func:`profile_time_offset`):
#: open enough that the filter's gate decisions do not change along t_d (the params' 0.999 gated
#: 23-51 of 3951 markers on the realistic figure-eight, depending on t_d; this 2-5)
TIME_OFFSET_PROFILE_GATE = 1.0 - 1e-6
#: half span [s] and step [s] of the profile's first grid (the second is fitted to its interval)
TIME_OFFSET_PROFILE_SPAN = 0.008
TIME_OFFSET_PROFILE_POINTS = 8
#: the narrowest half span [s] the profile's grid is refitted over (the search's last step)
TIME_OFFSET_PROFILE_MIN_SPAN = 2e-4

#: the keys the written params file sets (the last two: how the filter treats t_d)
TUNED_KEYS = ("imu.accel_noise_density", "imu.gyro_noise_density", "vision.sigma_px",
              "vision.sigma_edge_px", "map.position_sigma", "camera.time_offset",
              "camera.estimate_time_offset", "camera.time_offset_sigma")


# ---- Allan deviation -------------------------------------------------------------------------
def allan_deviation(y: np.ndarray, rate_hz: float, taus: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of ``y`` (n,) or (n, k) sampled at ``rate_hz``: ``(tau (m,)
    [s], adev (m,) or (m, k), clusters (m,))``, ``clusters`` the number of independent
    2-tau clusters (n / m, the weight of each tau). ``taus`` default: log-spaced from one sample
    to a tenth of the record."""
    y = np.asarray(y, float)
    if y.ndim == 1:
        return tuple(a if i != 1 else a[:, 0] for i, a in
                     enumerate(allan_deviation(y[:, None], rate_hz, taus)))
    n = y.shape[0]
    if n < 20:
        raise ConfigError(f"Allan deviation needs at least 20 samples, got {n}")
    dt = 1.0 / rate_hz
    if taus is None:
        m = np.unique(np.round(np.logspace(0, math.log10(max(1, n // 10)), 40)).astype(int))
    else:
        m = np.unique(np.clip(np.round(np.asarray(taus) / dt).astype(int), 1, (n - 1) // 2))
    theta = np.vstack((np.zeros((1, y.shape[1])), np.cumsum(y, axis=0) * dt))
    out = np.empty((m.size, y.shape[1]))
    for j, mj in enumerate(m):
        d = theta[2 * mj:] - 2.0 * theta[mj:-mj] + theta[:-2 * mj]
        out[j] = np.sqrt(np.mean(d * d, axis=0) / (2.0 * (mj * dt) ** 2))
    return m * dt, out, n / m


@dataclass(frozen=True)
class AllanFit:
    """White-noise density ``white`` (sigma at tau = 1 s on the -1/2 line) [unit/sqrt(Hz)],
    bias random walk ``random_walk`` (sigma at tau = 3 s on the +1/2 line) [unit/s/sqrt(Hz)],
    bias instability (the Allan deviation's minimum / 0.664) [unit], the record length [s]."""

    white: float
    random_walk: float
    bias_instability: float
    duration_s: float


def fit_allan(tau: np.ndarray, adev: np.ndarray, clusters: np.ndarray, duration_s: float
              ) -> AllanFit:
    """Fit ``avar = N^2/tau + K^2 tau/3 + R^2 tau^2/2`` (non-negative terms) to one axis, each tau
    weighted by its clusters over its variance (the relative error of an Allan variance is about
    1/sqrt(clusters))."""
    from scipy.optimize import nnls

    avar = np.asarray(adev, float) ** 2
    tau = np.asarray(tau, float)
    keep = (avar > 0) & np.isfinite(avar) & (np.asarray(clusters) >= 4)
    tau, avar, w = tau[keep], avar[keep], np.sqrt(np.asarray(clusters, float)[keep]) / avar[keep]
    if tau.size < 3:
        raise ConfigError("too few Allan deviation points to fit (the still segment is too short)")
    A = np.column_stack((1.0 / tau, tau / 3.0, tau * tau / 2.0)) * w[:, None]
    coef, _ = nnls(A, avar * w)
    return AllanFit(float(math.sqrt(coef[0])), float(math.sqrt(coef[1])),
                    float(np.sqrt(avar.min()) / 0.664), float(duration_s))


def still_segments(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, gravity: float,
                   window_s: float = 1.0, max_gyro_std: float = 0.1,
                   max_accel_std: float = 0.3, smooth_s: float = 0.05) -> list[tuple[int, int]]:
    """Index ranges ``[i0, i1)`` of runs of consecutive ``window_s`` windows that each pass
    :func:`~fiducial_ins_ros.core.initialization.still_window` (the filter's still-start test,
    its thresholds), longest first. The test sees the readings averaged over ``smooth_s``: a
    vehicle standing with its motors running vibrates (tens of Hz, 0.2-1 m/s^2 on a multirotor)
    without moving. (The Allan fit then reads the white noise under the tones; the search over
    the innovations raises the densities for the vibration in motion.)"""
    from ..core.initialization import still_window

    t = np.asarray(t, float)
    if t.size < 10:
        return []
    if t.size > 1 and smooth_s > 0.0:
        k = max(1, int(round(smooth_s * (t.size - 1) / max(t[-1] - t[0], 1e-9))))
        gyro, accel = _moving_mean(gyro, k), _moving_mean(accel, k)
    edges = np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, window_s))
    edges = np.append(edges, t.size)
    runs: list[tuple[int, int]] = []
    start = None
    for a, b in zip(edges[:-1], edges[1:]):
        ok = b - a >= 10 and still_window(t[a:b], gyro[a:b], accel[a:b], gravity, max_gyro_std,
                                          max_accel_std, max_drift_chi2=math.inf) is not None
        if ok and start is None:
            start = a
        if not ok and start is not None:
            runs.append((start, a))
            start = None
        if ok:
            end = b
    if start is not None:
        runs.append((start, end))
    return sorted(runs, key=lambda r: r[0] - r[1])


def _moving_mean(y: np.ndarray, k: int) -> np.ndarray:
    """Centred moving mean over ``k`` samples (shorter at the ends), same shape as ``y``."""
    y = np.asarray(y, float)
    if k <= 1:
        return y
    c = np.vstack((np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)))
    i = np.arange(y.shape[0])
    lo, hi = np.maximum(i - k // 2, 0), np.minimum(i - k // 2 + k, y.shape[0])
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


@dataclass(frozen=True)
class ImuNoiseFit:
    """The Allan fits of gyro and accelerometer (per axis; ``gyro`` and ``accel`` the RMS over
    the axes of the white densities), the segment [t0, t1] [s] they came from."""

    gyro: float
    accel: float
    gyro_random_walk: float | None
    accel_random_walk: float | None
    gyro_axes: tuple[AllanFit, ...]
    accel_axes: tuple[AllanFit, ...]
    t0: float
    t1: float

    @property
    def duration_s(self) -> float:
        return self.t1 - self.t0


def imu_noise_from_still(imu: Sequence[ImuSample], gravity: float) -> ImuNoiseFit | None:
    """Allan fits over the longest still segment of ``imu`` (readings in the IMU's own axes: the
    densities are the same in any axes), None when there is none of ``MIN_STILL_S``."""
    if len(imu) < 20:
        return None
    t = np.array([s.t for s in imu])
    g = np.array([s.gyro for s in imu])
    a = np.array([s.accel for s in imu])
    segs = still_segments(t, g, a, gravity)
    if not segs:
        return None
    i0, i1 = segs[0]
    dur = float(t[i1 - 1] - t[i0])
    if dur < MIN_STILL_S or i1 - i0 < 40:
        return None
    rate = (i1 - i0 - 1) / dur
    fits = {}
    for name, y in (("gyro", g[i0:i1]), ("accel", a[i0:i1])):
        tau, adev, cl = allan_deviation(y - y.mean(axis=0), rate)
        fits[name] = tuple(fit_allan(tau, adev[:, k], cl, dur) for k in range(3))
    rms = lambda fs, attr: float(np.sqrt(np.mean([getattr(f, attr) ** 2 for f in fs])))  # noqa
    long = dur >= MIN_STILL_RANDOM_WALK_S
    return ImuNoiseFit(rms(fits["gyro"], "white"), rms(fits["accel"], "white"),
                       rms(fits["gyro"], "random_walk") if long else None,
                       rms(fits["accel"], "random_walk") if long else None,
                       fits["gyro"], fits["accel"], float(t[i0]), float(t[i1 - 1]))


# ---- the bag, measured once ------------------------------------------------------------------
@dataclass
class TuneData:
    """What every evaluation replays: the validated params, the IMU samples and marker frames in
    bag order (``events``; frames with R from the params' corner model), the truth positions
    when the bag has them (``truth_t`` [s], ``truth_r`` (n, 3) [m], filter time base), the
    stamp [s] from which images are scored, and the corner model's scale that the markers' fit
    residuals give (:mod:`..vision.corner_noise` over the whole bag: the search's start)."""

    values: dict[str, Any]
    events: list[ImuSample | MarkerFrame]
    truth_t: np.ndarray | None = None
    truth_r: np.ndarray | None = None
    score_from: float = 0.0
    corner_scale: float = 1.0      # the corner noise's scale from the fits' residuals
    images: int = 0
    markers: int = 0
    epoch_ns: int = 0
    wall_s: float = 0.0

    @property
    def imu(self) -> list[ImuSample]:
        return [e for e in self.events if isinstance(e, ImuSample)]


def measure_bag(bag: str | Path, values: Mapping[str, Any], remap: Mapping[str, str] | None = None,
                burn_in_s: float = 2.0) -> TuneData:
    """Read ``bag`` once: IMU samples, each image detected and measured (as ``fiducial_ins run``
    does, in this process), the truth positions. ConfigError/BagError with what is missing: no
    IMU topic or samples, no images, no mapped marker in any image."""
    from ..offline import INPUT_TOPICS
    from ..io.bag import BagReader
    from ..pipeline import pipeline_from_params
    from ..ros import feed
    from ..vision.corner_noise import CornerNoiseConfig, CornerNoiseEstimator

    t_wall = time.perf_counter()
    values = dict(values)
    remap = dict(remap or {})
    names = {role: remap.get(n, n) for role, n in INPUT_TOPICS.items()}
    compressed = bool(values.get("image.compressed"))
    image_topic = names["compressed" if compressed else "image"]
    pipe = pipeline_from_params(values)
    residuals = CornerNoiseEstimator(CornerNoiseConfig(
        prior_px=float(values["vision.sigma_px"]),
        prior_edge_px=float(values["vision.sigma_edge_px"]),
        window=1_000_000))
    events: list[ImuSample | MarkerFrame] = []
    truth_t, truth_r = [], []
    images = markers = 0
    first_marker_t = None
    reader = BagReader(bag)
    try:
        topics = reader.topics()
        if names["imu"] not in topics:
            raise BagError(f"bag {bag} has no {names['imu']} topic (topics: {sorted(topics)}); "
                           "remap it with -r /imu/data:=TOPIC")
        if image_topic not in topics:
            raise BagError(f"bag {bag} has no {image_topic} topic (topics: {sorted(topics)}): "
                           "tune needs the camera images")
        wanted = [names["imu"], image_topic, names["camera_info"], names["truth"]]
        for m in reader.messages([w for w in wanted if w in topics]):
            if m.topic == names["imu"]:
                try:
                    events.append(feed.imu_sample(pipe, m.data))
                except Exception:
                    pipe.count_rejection("imu_malformed")
            elif m.topic == names["camera_info"]:
                try:
                    feed.camera_info(pipe, m.decode())
                except BagError:
                    pipe.count_rejection("camera_info_malformed")
            elif m.topic == image_topic:
                try:
                    got = feed.image_mono(pipe, m.data if not compressed else m.decode(),
                                          compressed)
                except Exception:                   # bytes that do not decode as an image
                    pipe.count_rejection("image_malformed")
                    continue
                if got is None:
                    continue
                try:
                    frame, report = pipe.measure(*got)
                except InputRejected:
                    continue
                residuals.apply(frame, report)          # fed; R stays the params' model
                images += 1
                events.append(frame)
                if frame.observations:
                    markers += len(frame.observations)
                    if first_marker_t is None:
                        first_marker_t = frame.t
            elif m.topic == names["truth"]:
                try:
                    msg = m.decode()
                    p = msg.pose.pose.position
                except (BagError, AttributeError):   # not nav_msgs/Odometry: no NEES
                    continue
                ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                truth_t.append(pipe.time.seconds(ns))
                truth_r.append((p.x, p.y, p.z))
    finally:
        reader.close()
    n_imu = sum(isinstance(e, ImuSample) for e in events)
    if n_imu < 20:
        raise BagError(f"bag {bag}: {n_imu} usable IMU samples on {names['imu']}; tune needs the "
                       "IMU")
    if images == 0:
        raise BagError(f"bag {bag}: no image could be measured on {image_topic} (is there a "
                       f"{names['camera_info']}, or a camera_info_file in --params?)")
    if first_marker_t is None:
        raise BagError(f"bag {bag}: {images} images but not one mapped marker in them; check "
                       "marker_map and the camera")
    tt = np.array(truth_t) if truth_t else None
    tr = np.array(truth_r) if truth_r else None
    if tt is not None:
        order = np.argsort(tt, kind="stable")
        tt, tr = tt[order], tr[order]
    return TuneData(values, events, tt, tr, first_marker_t + burn_in_s, residuals.scale, images,
                    markers,
                    int(pipe.time.epoch_ns or 0), time.perf_counter() - t_wall)


# ---- one evaluation --------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """One filter run's score: ``objective`` (-2 log L of the scored innovations, up to a
    constant), markers scored / accepted / gated, the accepted NIS sum and its dof, the position
    NEES mean (3 dof; NaN without truth or when not asked), resets and recoveries."""

    objective: float
    scored: int
    accepted: int
    gated: int
    nis: float
    dof: int
    nees: float = math.nan
    nees_n: int = 0
    recoveries: int = 0
    rmse: float = math.nan            # position RMSE [m] against the truth (NaN without)
    speed_rms: float = math.nan       # the output's RMS speed [m/s] (with ``nees``)
    position_sigma: float = math.nan  # the output's median position sigma [m] (with ``nees``)

    @property
    def nis_per_dof(self) -> float:
        return self.nis / self.dof if self.dof else math.nan


def candidate_values(values: Mapping[str, Any], candidate: Mapping[str, float]) -> dict[str, Any]:
    """The params with a candidate's values: its keys are the dotted params, and ``corner_scale``
    multiplies ``vision.sigma_px`` and ``vision.sigma_edge_px``."""
    out = dict(values)
    for k, v in candidate.items():
        if k == "corner_scale":
            out["vision.sigma_px"] = float(values["vision.sigma_px"]) * v
            out["vision.sigma_edge_px"] = float(values["vision.sigma_edge_px"]) * v
        else:
            out[k] = float(v)
    return out


def evaluate(data: TuneData, candidate: Mapping[str, float], nees: bool = False,
             recovery: bool = False, time_offset_sigma: float | None = None) -> Evaluation:
    """The filter over ``data`` with ``candidate`` (:func:`candidate_values`), scored (module
    docstring). A module-level function of picklable arguments: the job the tuner distributes.

    ``nees``: also the statistics of the filter's output against the truth (NEES, RMSE) and its
    own (speed, position sigma). ``time_offset_sigma``: the filter estimates t_d online from
    the candidate's ``camera.time_offset`` with this prior sigma [s], as a params file with
    ``camera.estimate_time_offset`` runs it; None: t_d held at the candidate's (the search).
    ``recovery`` False (the default here): without the divergence monitor's bias inflations and
    restarts, which are discrete events that made the objective jump by hundreds between time
    offsets 0.5 ms apart (a 20 s figure-eight) where the filter itself is smooth in them."""
    from ..core.fusion import FusionEstimator
    from ..pipeline import PipelineConfig
    from ..vision.corner_noise import scaled_corner_variance

    # scored on the position measurement (7) whatever the user's update.measurement: the
    # parameters tuned (IMU densities, corner and map sigma, time offset) are those of both modes
    values = {**candidate_values(data.values, candidate), "update.measurement": "position",
              "camera.estimate_time_offset": time_offset_sigma is not None}
    if time_offset_sigma is not None:
        values["camera.time_offset_sigma"] = float(time_offset_sigma)
    cfg = PipelineConfig.from_params(values).estimator
    est = FusionEstimator(cfg, recovery=recovery)
    k2 = float(candidate.get("corner_scale", 1.0)) ** 2
    gate = cfg.gate_nis
    offset = cfg.camera_time_offset
    score = {"obj": 0.0, "n": 0, "acc": 0, "gated": 0, "nis": 0.0}
    ekf = est.ekf
    ekf_update = ekf.update

    def scored_update(frame: MarkerFrame, rate=None):
        """The filter's own update, then the frame's score from the prior it was applied to
        (the Ekf replaces x and P on update, never edits them: the references stay the
        prior)."""
        x, P = ekf.x, ekf.P
        fu = ekf_update(frame, rate)
        if fu.t - offset >= data.score_from:           # scored by the image's own stamp
            _score_frame(frame, fu, x, P, cfg, gate, score)
        return fu

    ekf.update = scored_update
    outputs = []
    for e in data.events:
        if isinstance(e, ImuSample):
            out = est.add_imu(e)
            if nees and out is not None and out.t >= data.score_from:
                outputs.append(out)
        else:
            est.add_markers(scaled_corner_variance(e, k2))
    ekf.update = ekf_update
    obj = score["obj"] if score["n"] else math.inf
    return Evaluation(obj, score["n"], score["acc"], score["gated"], score["nis"],
                      3 * score["acc"], recoveries=int(est.all_counters().get("recoveries", 0)),
                      **_output_statistics(data, outputs))


def _output_statistics(data: TuneData, outputs: list) -> dict[str, Any]:
    """The filter's outputs' RMS speed and median position sigma, and against the truth (where
    the bag has it) the position NEES (3 dof) and RMSE: :class:`Evaluation`'s fields."""
    if not outputs:
        return {}
    t = np.array([o.t for o in outputs])
    r = np.array([o.x[POS] for o in outputs])
    P = np.array([o.P[POS, POS] for o in outputs])
    v = np.array([o.x[VEL] for o in outputs])
    out = {"speed_rms": float(np.sqrt(np.mean(np.sum(v ** 2, axis=1)))),
           "position_sigma": float(np.median(np.sqrt(np.trace(P, axis1=1, axis2=2) / 3.0)))}
    if data.truth_t is None:
        return out
    inside = (t >= data.truth_t[0]) & (t <= data.truth_t[-1])
    if inside.any():
        truth = np.column_stack([np.interp(t[inside], data.truth_t, data.truth_r[:, k])
                                 for k in range(3)])
        err = r[inside] - truth
        nees_v = np.einsum("ni,ni->n", err, np.linalg.solve(P[inside], err[:, :, None])[:, :, 0])
        out.update(nees=float(nees_v.mean()), nees_n=int(inside.sum()),
                   rmse=float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))))
    return out


def _score_frame(frame: MarkerFrame, fu: Any, x: np.ndarray, P: np.ndarray, cfg: Any,
                 gate: float, score: dict) -> None:
    """Add one image to ``score``: the accepted markers' joint ``log det S + y' S^-1 y`` (their
    stacked S = H P H' + R from the prior, so that the position uncertainty they share counts
    once), each gated marker ``log det S_i + gate``."""
    from ..core.model import linearize_markers

    acc = [i for i, r in enumerate(fu.results) if r.accepted]
    for r in fu.results:
        if r.reason == "marker_gated" and r.S is not None:
            sign, logdet = np.linalg.slogdet(r.S)
            if sign > 0:
                score["obj"] += logdet + gate
                score["gated"] += 1
                score["n"] += 1
    if not acc:
        return
    obs = [frame.observations[i] for i in acc]
    _, H = linearize_markers(x, np.array([o.r_G_iG for o in obs]), cfg.D_CB, cfg.r_B_CB)
    nu = np.concatenate([fu.results[i].innovation for i in acc])
    S = H @ P @ H.T
    for j, o in enumerate(obs):
        S[3 * j:3 * j + 3, 3 * j:3 * j + 3] += o.R_C
    try:
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return
    w = np.linalg.solve(L, nu)
    score["obj"] += 2.0 * float(np.log(np.diag(L)).sum()) + float(w @ w)
    score["n"] += len(acc)
    score["acc"] += len(acc)
    score["nis"] += sum(fu.results[i].nis for i in acc)


def _objective_job(data: TuneData, candidate: dict) -> float:
    return evaluate(data, candidate).objective


# ---- the search ------------------------------------------------------------------------------
@dataclass(frozen=True)
class TuneParameter:
    """One tuned parameter: its candidate key, start, bounds, first and last step, and whether it
    is searched on a log scale (steps are then factors: log(step))."""

    key: str
    start: float
    lower: float
    upper: float
    step: float
    min_step: float
    log: bool = True
    source: str = ""           # where the start came from, for the params file
    profile_step: float = math.log(1.25)   # the probe of the final 95 % interval

    def to_z(self, v: float) -> float:
        return math.log(v) if self.log else v

    def from_z(self, z: float) -> float:
        return math.exp(z) if self.log else z

    def clip(self, z: float) -> float:
        return min(max(z, self.to_z(self.lower)), self.to_z(self.upper))


@dataclass
class SearchResult:
    """The optimum (``values``: key -> value), its objective, the start's, each parameter's 95 %
    half-width on its own scale (``half_width``, inf: not identified), the evaluations run and
    the rounds."""

    values: dict[str, float]
    objective: float
    start_objective: float
    half_width: dict[str, float]
    evaluations: int
    rounds: int
    wall_s: float


def optimise(params: Sequence[TuneParameter], objective_batch, max_rounds: int = 12,
             log: Any = None) -> SearchResult:
    """Batched coordinate search (module docstring) over ``params``; ``objective_batch(list of
    candidate dicts) -> list of objectives`` evaluates one batch (a :class:`.jobs.JobRunner`)."""
    t0 = time.perf_counter()
    z = {p.key: p.clip(p.to_z(p.start)) for p in params}
    step = {p.key: p.step for p in params}
    by_key = {p.key: p for p in params}
    cand = lambda zz: {k: by_key[k].from_z(v) for k, v in zz.items()}  # noqa: E731
    f0 = objective_batch([cand(z)])[0]
    start_f = f0
    n_eval = 1
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        probes = []
        for p in params:
            for sgn in (-1.0, 1.0):
                zz = dict(z)
                zz[p.key] = p.clip(z[p.key] + sgn * step[p.key])
                probes.append(zz)
        fs = objective_batch([cand(zz) for zz in probes])
        n_eval += len(probes)
        moves, singles = {}, []
        for i, p in enumerate(params):
            fm, fp = fs[2 * i], fs[2 * i + 1]
            zm, zp = probes[2 * i][p.key], probes[2 * i + 1][p.key]
            singles += [(fm, probes[2 * i]), (fp, probes[2 * i + 1])]
            moves[p.key] = _parabola_move(z[p.key], zm, zp, f0, fm, fp, 2.0 * step[p.key])
        # along the parabolas' combined move: half, all and twice of it (correlated
        # parameters make the valley diagonal), and the best single probe
        extra = [{k: by_key[k].clip(z[k] + t * moves[k]) for k in z} for t in (0.5, 1.0, 2.0)]
        best_single = min(singles, key=lambda s: s[0])
        extra.append(best_single[1])
        fe = objective_batch([cand(zz) for zz in extra])
        n_eval += len(extra)
        options = [(f0, z)] + singles + list(zip(fe, extra))
        f_best, z_best = min(options, key=lambda s: s[0] if math.isfinite(s[0]) else math.inf)
        moved = f_best < f0 - MIN_GAIN
        for i, p in enumerate(params):
            fm, fp = fs[2 * i], fs[2 * i + 1]
            if not (fm < f0 - MIN_GAIN or fp < f0 - MIN_GAIN):      # the centre is best here
                step[p.key] = max(p.min_step, 0.5 * step[p.key])
            elif abs(moves[p.key]) >= 2.0 * step[p.key] * 0.999:    # far from its minimum
                step[p.key] = min(2.0 * p.step, 1.5 * step[p.key])
        if log is not None:
            log(f"round {rounds}: objective {f_best if moved else f0:.1f} ("
                + ", ".join(f"{p.key} {by_key[p.key].from_z((z_best if moved else z)[p.key]):.4g}"
                            for p in params) + f"), {n_eval} evaluations")
        gain = f0 - f_best
        if moved:
            z, f0 = dict(z_best), f_best
        if gain < CHI2_1_95 and all(step[p.key] <= 2.0 * p.min_step for p in params):
            break                           # no significant gain left at the finest steps
    # each parameter's 95 % half-width from a parabola over +-profile_step at the optimum
    probes = []
    for p in params:
        for sgn in (-1.0, 1.0):
            zz = dict(z)
            zz[p.key] = z[p.key] + sgn * p.profile_step      # may leave the bounds: a probe
            probes.append(zz)
    fs = objective_batch([cand(zz) for zz in probes])
    n_eval += len(probes)
    half = {}
    for i, p in enumerate(params):
        c = (fs[2 * i] - 2.0 * f0 + fs[2 * i + 1]) / p.profile_step ** 2
        half[p.key] = math.sqrt(2.0 * CHI2_1_95 / c) if c > 0 and math.isfinite(c) else math.inf
    return SearchResult(cand(z), f0, start_f, half, n_eval, rounds, time.perf_counter() - t0)


def _parabola_move(z0: float, zm: float, zp: float, f0: float, fm: float, fp: float,
                   limit: float) -> float:
    """The step from ``z0`` to the vertex of the parabola through the three points (clipped to
    +-``limit``); toward the lower side when it opens downwards; 0 when nothing is finite."""
    if not all(map(math.isfinite, (f0, fm, fp))) or zp <= zm:
        finite = [(f, zz) for f, zz in ((f0, z0), (fm, zm), (fp, zp)) if math.isfinite(f)]
        return (min(finite)[1] - z0) if finite else 0.0
    # general three-point vertex (the probes may be clipped at a bound, so not symmetric)
    a, b = zm - z0, zp - z0
    den = a * b * (a - b)
    if den == 0.0:
        return 0.0
    c2 = (b * (fm - f0) - a * (fp - f0)) / den
    c1 = (a * a * (fp - f0) - b * b * (fm - f0)) / den
    if c2 <= 0.0:
        return a if fm < fp else b
    return float(min(max(-c1 / (2.0 * c2), -limit), limit))


def profile_time_offset(candidate: Mapping[str, float], objective_batch,
                        span: float = TIME_OFFSET_PROFILE_SPAN,
                        points: int = TIME_OFFSET_PROFILE_POINTS) -> tuple[float, float]:
    """t_d and its 95 % half width [s] from the innovations' profile along t_d, the other
    parameters held at ``candidate``'s, the gate at ``TIME_OFFSET_PROFILE_GATE``: a parabola
    fitted (least squares) to ``2 points + 1`` evaluations over ``+-span`` around the
    candidate's t_d (moved to an end while the end is the best point, by more than
    ``MIN_GAIN`` below the centre; twice at most), then again over ``+-`` twice the last fit's
    half width (``TIME_OFFSET_PROFILE_MIN_SPAN`` to ``span``) around its vertex while that
    narrows the grid by more than a fifth (three times at most): far from its minimum the objective is not a parabola (the filter loses the markers).
    Half width inf: no upward curvature, or the vertex beyond the last grid (t_d not identified;
    the candidate's t_d is kept); a narrower refit without one keeps the wider fit.

    Why not the search's own value and curvature: with the params' gate the objective along t_d
    is piecewise smooth with steps where a few markers change sides of the gate (and the filter's
    trajectory with them): on the realistic figure-eight (issue 12) a step of 80 at -31 ms put the
    search's t_d 11 ms off, and its +-1 ms probe straddled the step (half width 0.3 ms). With the
    gate open the objective is smooth; its argmax over 9 white-noise draws of that bag was
    -23.1 ms on average (truth -20), spread 2.8 ms, against a curvature's half width of about
    3.5 ms (bench/bench_td_attribution.py)."""
    def batch(centre: float, half: float) -> tuple[np.ndarray, np.ndarray]:
        grid = centre + half * np.arange(-points, points + 1) / points
        f = np.array(objective_batch([{**candidate, "camera.time_offset": float(g),
                                       "gate.probability": TIME_OFFSET_PROFILE_GATE}
                                      for g in grid]), float)
        return grid, f

    def fit(grid: np.ndarray, f: np.ndarray) -> tuple[float, float]:
        ok = np.isfinite(f)
        if ok.sum() < 3:
            return float(grid[points]), math.inf
        x = (grid[ok] - grid[points]) * 1e3                      # ms, about the centre
        c2, c1, _ = np.polyfit(x, f[ok] - f[ok].min(), 2)
        v = -c1 / (2.0 * c2) if c2 > 0.0 else math.nan
        if not x.min() < v < x.max():    # no upward curvature, or the vertex off the grid
            return float(grid[points]), math.inf
        return float(grid[points] + 1e-3 * v), 1e-3 * math.sqrt(CHI2_1_95 / c2)

    start = float(candidate["camera.time_offset"])
    centre = start
    for _ in range(3):
        grid, f = batch(centre, span)
        i = int(np.argmin(np.where(np.isfinite(f), f, np.inf)))
        if 0 < i < grid.size - 1 or not f[i] < f[points] - MIN_GAIN:
            break
        centre = float(grid[i])
    td, half = fit(grid, f)
    if not math.isfinite(half):          # not identified, or still falling at the last grid's
        return start, math.inf           # end (review finding: a clipped vertex read +-1 ms)
    width = span
    for _ in range(3):                   # narrower while the fit says the grid is too wide
        nxt = min(max(2.0 * half, TIME_OFFSET_PROFILE_MIN_SPAN), span)
        if nxt > 0.8 * width:
            break
        width = nxt
        td_n, half_n = fit(*batch(td, width))
        if not math.isfinite(half_n):    # a ragged narrow grid: the wider fit stands
            break
        td, half = td_n, half_n
    return td, half


# ---- the whole command -----------------------------------------------------------------------
@dataclass
class TuneResult:
    """What ``tune`` found: the Allan fit (or None), the search, the values before and after (as
    dotted params), the evaluations before and after, how each tuned key was found."""

    allan: ImuNoiseFit | None
    search: SearchResult
    before: dict[str, Any]
    after: dict[str, Any]
    eval_before: Evaluation
    eval_after: Evaluation
    how: dict[str, str] = field(default_factory=dict)
    data: TuneData | None = None
    where: str = ""


def tune_parameters(values: Mapping[str, Any], allan: ImuNoiseFit | None,
                    corner_start: float = 1.0) -> list[TuneParameter]:
    """The searched parameters: densities from Allan (bounds: ``ALLAN_FLOOR`` x to 100x: vibration
    only adds noise) or the params (1/100x to 100x), the corner scale (0.01-100, from
    ``corner_start``), the time offset
    (+-0.2 s around the params', first step 10 ms, last 0.2 ms), the map sigma (10 um-0.1 m)."""
    out = []
    for key, name in (("imu.accel_noise_density", "accel"), ("imu.gyro_noise_density", "gyro")):
        if allan is not None:
            v = getattr(allan, name)
            out.append(TuneParameter(key, v, ALLAN_FLOOR * v, 100.0 * v, math.log(2.0),
                                     math.log(1.05), source="allan"))
        else:
            v = float(values[key])
            out.append(TuneParameter(key, v, v / 100.0, 100.0 * v, math.log(3.0), math.log(1.05),
                                     source="params"))
    out.append(TuneParameter("corner_scale", corner_start, 0.01, 100.0, math.log(2.0),
                             math.log(1.05), source="fit residuals"))
    sig = float(values["map.position_sigma"])
    start = sig if sig >= MAP_SIGMA_FLOOR else 10.0 * MAP_SIGMA_FLOOR
    out.append(TuneParameter("map.position_sigma", start, MAP_SIGMA_FLOOR, 0.1, math.log(3.0),
                             math.log(1.1), source="params"))
    off = float(values["camera.time_offset"])
    out.append(TuneParameter("camera.time_offset", off, off - 0.2, off + 0.2, 0.01, 2e-4,
                             log=False, source="params", profile_step=1e-3))
    return out


def tune(bag: str | Path, values: Mapping[str, Any], remap: Mapping[str, str] | None = None,
         workers: int = 2, scheduler: Any = None, burn_in_s: float = 2.0, max_rounds: int = 12,
         log: Any = print, data: TuneData | None = None) -> TuneResult:
    """Measure ``bag`` (or take ``data``), fit Allan on its still segment, search (module
    docstring) with the jobs on ``workers`` local processes or the Dask ``scheduler``."""
    from .jobs import JobRunner

    if data is None:
        data = measure_bag(bag, values, remap, burn_in_s)
        log(f"measured {data.images} images ({data.markers} markers) and "
            f"{len(data.imu)} IMU samples in {data.wall_s:.1f} s")
    gravity = float(data.values.get("gravity", 9.80665))
    allan = imu_noise_from_still(data.imu, gravity)
    if allan is None:
        log(f"no still segment of {MIN_STILL_S:g} s: the densities start from the params")
    else:
        log(f"still {allan.t0:.1f}-{allan.t1:.1f} s ({allan.duration_s:.1f} s): Allan white noise "
            f"gyro {allan.gyro:.3g} rad/s/sqrt(Hz), accel {allan.accel:.3g} m/s^2/sqrt(Hz)")
    params = tune_parameters(data.values, allan, data.corner_scale)
    with JobRunner(_objective_job, shared=data, workers=workers, scheduler=scheduler) as runner:
        where = runner.where
        log(f"evaluations on {where}")
        res = optimise(params, lambda cands: runner.map((c,) for c in cands),
                       max_rounds=max_rounds, log=log)
        final = dict(res.values)
        td_search = final["camera.time_offset"]

        def counted(cands: list) -> list:
            res.evaluations += len(cands)
            return runner.map((c,) for c in cands)
        final["camera.time_offset"], res.half_width["camera.time_offset"] = \
            profile_time_offset(final, counted)
        log(f"t_d: {1e3 * td_search:.2f} ms from the search, "
            f"{1e3 * final['camera.time_offset']:.2f} ms from its profile with the gate open")
        how = {}
        for p in params:
            w = res.half_width.get(p.key, math.inf)
            if p.source == "allan" and res.values[p.key] <= p.lower * (1.0 + 1e-9):
                final[p.key] = p.start
                how[p.key] = ("the innovations ask for less than the still sensor's noise (a "
                              "mismatch elsewhere in the model): kept the Allan deviation value")
            elif p.log and w > math.log(2.0) and p.key.startswith("imu."):
                final[p.key] = p.start
                kept = "Allan deviation" if p.source == "allan" else "params"
                how[p.key] = ("not identified by the innovations (95 % interval wider than a "
                              f"factor 2): kept the {kept} value")
            elif p.key == "map.position_sigma" and res.values[p.key] <= p.lower * (1.0 + 1e-9):
                how[p.key] = (f"maximum likelihood of the innovations from {p.start:.4g}: at the "
                              "search's floor, the map looks exact to the innovations")
            elif p.log:
                origin = {"allan": "the Allan deviation's ", "fit residuals":
                          "the marker fits' residuals' "}.get(p.source, "")
                how[p.key] = (f"maximum likelihood of the innovations from {origin}{p.start:.4g}"
                              f", 95 % within x/{math.exp(w):.2f}")
            else:
                how[p.key] = ("maximum likelihood of the innovations along t_d with the gate open "
                              f"(the search's: {1e3 * td_search:.2f} ms), "
                              + (f"95 % within +-{1e3 * w:.2f} ms" if math.isfinite(w) else
                                 "not identified"))
    user_sigma = (float(data.values["camera.time_offset_sigma"])
                  if data.values.get("camera.estimate_time_offset") else None)
    ev_before = evaluate(data, {}, nees=True, time_offset_sigma=user_sigma)
    sigma, how_td = time_offset_mode(res.half_width.get("camera.time_offset", math.inf),
                                     evaluate(data, final, nees=True), user_sigma,
                                     float(data.values["camera.time_offset_sigma"]))
    ev_after = evaluate(data, final, nees=True, time_offset_sigma=sigma)
    before = {k: data.values[k] for k in TUNED_KEYS}
    after = candidate_values(data.values, final)
    after["camera.estimate_time_offset"] = sigma is not None
    if sigma is not None:
        after["camera.time_offset_sigma"] = sigma
        log(f"t_d: {how_td}")
    after = {k: after[k] for k in TUNED_KEYS}
    how["vision.sigma_px"] = how["vision.sigma_edge_px"] = (
        f"corner model scaled x{final['corner_scale']:.3f}: " + how.pop("corner_scale"))
    how["camera.estimate_time_offset"] = how_td
    how["camera.time_offset_sigma"] = ("the online estimate's prior sigma (above)"
                                       if sigma is not None else "not used (t_d held)")
    return TuneResult(allan, res, before, after, ev_before, ev_after, how, data, where)


def time_offset_mode(half_width: float, held: Evaluation, user_sigma: float | None,
                     prior_sigma: float = 0.02) -> tuple[float | None, str]:
    """Whether the written file holds t_d at the value found or has the filter estimate it
    online from there: the prior sigma [s] (None: held) and why.

    The likelihood's 95 % half width of t_d (``half_width`` [s]) understates what a bag leaves
    open: the filter's gate decisions change with t_d, so the objective is ragged along it (on
    the figure-eight's ideal bag it steps by ~20 where one marker changes sides of the gate), and
    the figure-eight's ideal bag put t_d 1.7 ms off at a half width of 0.48 ms. A t_d held that
    far off is a bias the covariance does not hold (position NEES 632 there). Where the markers
    move by more than the filter's own position sigma over that half width (speed times half
    width, from the ``held`` evaluation: t_d matters), the file has the filter estimate t_d,
    with a prior sigma of the half width and at least ``TIME_OFFSET_SIGMA_FLOOR`` (also in
    place of a user's own, ``user_sigma``); where the innovations did not identify t_d (an
    infinite half width), with the params' ``prior_sigma``. Where t_d does not matter a user's
    own online estimate stays on with its sigma.

    ``half_width`` is :func:`profile_time_offset`'s (the gate open). On the realistic
    figure-eight the search's own had been 0.3-0.6 ms at 9-11 ms off (a step of the gate), and
    this held it (position NEES 43-51); the profile's is 4.0-4.4 ms at 5.4-6.5 ms off, online
    (NEES 10-17; two seeds, BENCHMARKS.md). Still short there: the profile's interval does not
    hold the truth on either seed (the argmax moves with the IMU's white-noise level)."""
    if not math.isfinite(half_width):
        return prior_sigma, ("estimated online: t_d not identified by the innovations, the "
                             f"value found is the prior with the params' sigma "
                             f"{1e3 * prior_sigma:.1f} ms")
    moved = held.speed_rms * half_width
    if not (moved <= held.position_sigma):          # NaN included: not shown to be held
        sigma = max(half_width, TIME_OFFSET_SIGMA_FLOOR)
        return sigma, (f"estimated online: over t_d's 95 % interval (+-{1e3 * half_width:.2f} "
                       f"ms) the markers move {1e3 * moved:.2f} mm at the bag's "
                       f"{held.speed_rms:.2f} m/s RMS speed, more than the filter's position "
                       f"sigma ({1e3 * held.position_sigma:.3f} mm): the value found is the "
                       f"prior, with sigma {1e3 * sigma:.1f} ms")
    if user_sigma is not None:
        return user_sigma, "estimated online, as your params have it (the value found is the prior)"
    return None, (f"held: over t_d's 95 % interval (+-{1e3 * half_width:.2f} ms) the markers "
                  f"move {1e3 * moved:.3f} mm at the bag's {held.speed_rms:.2f} m/s RMS speed, "
                  f"within the filter's position sigma ({1e3 * held.position_sigma:.3f} mm)")


def params_file_text(result: TuneResult, user_values: Mapping[str, Any], bag: str,
                     node: str = "fiducial_ins") -> str:
    """A ROS params file: ``user_values`` (the keys the user's file set) with the tuned keys
    replaced, each tuned key with a comment saying before -> after and how it was found."""
    import yaml

    values = dict(user_values)
    values.update(result.after)
    values["vision.corner_noise"] = "fixed"
    tree: dict[str, Any] = {}
    for k in sorted(values):
        node_ = tree
        parts = k.split(".")
        for part in parts[:-1]:
            node_ = node_.setdefault(part, {})
        node_[parts[-1]] = values[k]
    e0, e1 = result.eval_before, result.eval_after
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = [f"# written by `fiducial_ins tune {bag}` on {stamp}",
             f"# NIS per dof {e0.nis_per_dof:.2f} -> {e1.nis_per_dof:.2f} (1 is consistent), "
             f"markers gated {e0.gated} -> {e1.gated} of {e1.scored}"
             + (f", position NEES (3 dof) {e0.nees:.2f} -> {e1.nees:.2f}"
                if math.isfinite(e1.nees) else ""),
             f"# {allan_text(result.allan)}",
             f"# {result.search.evaluations} filter runs over the bag ({result.where}); "
             f"-2 log L {result.search.start_objective:.1f} -> {result.search.objective:.1f}",
             f"{node}:", "  ros__parameters:"]
    comments = {k: f"{_fmt(result.before[k])} -> {_fmt(result.after[k])}: {result.how[k]}"
                for k in TUNED_KEYS}
    comments["vision.corner_noise"] = ("fixed: the tuned corner model is used as found (auto "
                                       "would re-estimate it from the fit residuals)")

    def emit(d: Mapping[str, Any], prefix: str, indent: int) -> None:
        for key, v in d.items():
            dotted = f"{prefix}{key}"
            pad = " " * indent
            if isinstance(v, dict):
                lines.append(f"{pad}{key}:")
                emit(v, dotted + ".", indent + 2)
                continue
            if dotted in comments:
                lines.append(f"{pad}# {comments[dotted]}")
            text = repr(float(f"{v:.6g}")) if isinstance(v, float) else \
                yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()
            lines.append(f"{pad}{key}: {text}")
    emit(tree, "", 4)
    return "\n".join(lines) + "\n"


def allan_text(a: ImuNoiseFit | None) -> str:
    """One line on the Allan fit: the segment, the densities, the bias random walks (or why
    not), bias instability."""
    if a is None:
        return f"Allan deviation: no still segment of {MIN_STILL_S:g} s in the bag"
    rw = (f"bias random walk gyro {a.gyro_random_walk:.3g} rad/s^2/sqrt(Hz), accel "
          f"{a.accel_random_walk:.3g} m/s^3/sqrt(Hz) (not written: drift in flight adds to a "
          "still sensor's)" if a.gyro_random_walk is not None else
          f"bias random walk not read (segment under {MIN_STILL_RANDOM_WALK_S:g} s)")
    bi = max(f.bias_instability for f in a.gyro_axes)
    return (f"Allan deviation over {a.duration_s:.1f} s still: white noise gyro {a.gyro:.3g} "
            f"rad/s/sqrt(Hz), accel {a.accel:.3g} m/s^2/sqrt(Hz); {rw}; gyro bias instability "
            f"under {bi:.3g} rad/s")


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def summary_text(result: TuneResult) -> str:
    """The table ``fiducial_ins tune`` prints: each tuned key before/after, NIS and NEES."""
    e0, e1 = result.eval_before, result.eval_after
    rows = ["| parameter | before | after | how |", "|---|---:|---:|---|"]
    for k in TUNED_KEYS:
        rows.append(f"| {k} | {_fmt(result.before[k])} | {_fmt(result.after[k])} | "
                    f"{result.how[k]} |")
    rows.append("")
    rows.append("before: your params with their corner model fixed (vision.corner_noise auto "
                "would rescale it as it runs)")
    rows.append(f"NIS per dof (accepted markers, from {result.data.score_from:.1f} s): "
                f"{e0.nis_per_dof:.3f} before, {e1.nis_per_dof:.3f} after (1 is consistent); "
                f"markers gated {e0.gated} -> {e1.gated} of {e1.scored}")
    if math.isfinite(e0.nees) or math.isfinite(e1.nees):
        rows.append(f"position NEES (3 dof, against /ground_truth/odom): {e0.nees:.2f} before, "
                    f"{e1.nees:.2f} after (3 is consistent)")
    else:
        rows.append("NEES: the bag has no ground truth")
    rows.append(allan_text(result.allan))
    rows.append(f"{result.search.evaluations} filter runs in {result.search.rounds} rounds, "
                f"{result.search.wall_s:.1f} s on {result.where}")
    return "\n".join(rows)
