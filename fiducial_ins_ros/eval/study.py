"""Monte-Carlo study: N seeded signal-level runs per case, the EKF against its baselines.

Cases: trajectory (hover, figure8, aggressive) x camera rate (10, 30 Hz) x map (dense: 11 x 11
markers 1 m apart; sparse: 5 x 5 markers 2.5 m apart, the same 10 m x 10 m floor).

Every run of every case feeds the *same* simulated data (seed r: IMU, marker frames) to

* ``ekf``: :class:`~fiducial_ins_ros.core.fusion.FusionEstimator` via
  :func:`~fiducial_ins_ros.sim.scenario.run_filter`, started at the first IMU sample from
  ``x0 ~ N(x_true, P0)`` with the configured ``P0`` (as :mod:`.consistency` does), output at
  every IMU sample;
* ``smoother``: the fixed-interval RTS smoother (:mod:`.smoother`) over the same EKF's forward
  pass from the same ``x0, P0`` (the study checks that its forward pass reproduces the EKF's
  output to 1e-9);
* ``tag_only``: per-frame marker poses, camera rate only (:mod:`.baselines`);
* ``imu_only``: dead reckoning from the true initial state (:mod:`.baselines`).

Errors are scored after ``settle_s`` (default 1 s, applied to every estimator alike) so that the
start-up transient from the deliberately wrong ``x0`` does not dominate a millimetre RMSE.

Sensor profiles (:mod:`~fiducial_ins_ros.sim.profiles`): ``ideal`` is the model the filter was
derived from, with the filter started from ``x0 ~ N(x_true, P0)`` as above. ``realistic`` (the
default of new studies) draws each run's IMU errors, mounting, corner noise, distortion, dropped
frames and map errors, and the EKF starts *itself* from the markers, as on a real platform, with
its default parameters; it is scored from ``settle_s`` after its first output. Both report the
pose NEES (position and attitude, 6 dof) and the final position error (divergence: > 5 cm).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.config import EstimatorConfig
from ..core.fusion import FusionEstimator
from ..core.rotations import wrap_angle
from ..core.state import ATT, POS
from ..sim.scenario import ScenarioConfig, run_filter, simulate
from ..vision.markers import MarkerMap
from .baselines import dead_reckoning, tag_only
from .jobs import JobRunner
from .metrics import EvaluationError
from .smoother import smooth_run

__all__ = ["StudyCase", "default_cases", "run_once", "CaseSummary", "run_study", "study_table",
           "baselines_table", "MAPS"]

#: Map name -> (nx, spacing [m]): the same 10 m x 10 m floor, dense or sparse.
MAPS = {"dense": (11, 1.0), "sparse": (5, 2.5)}


@dataclass(frozen=True)
class StudyCase:
    """One cell of the study: trajectory name, camera rate [Hz], map name (:data:`MAPS`), and
    how late the camera's stamps are [s] (:attr:`.ScenarioConfig.camera_delay`)."""

    trajectory: str
    camera_rate: float
    map_name: str
    camera_delay: float = 0.0

    @property
    def label(self) -> str:
        return f"{self.trajectory} {self.camera_rate:g} Hz {self.map_name}"

    def scenario(self, seed: int, duration: float, profile: str = "ideal",
                 params: dict | None = None) -> ScenarioConfig:
        """``params``: estimator parameters (dotted keys) over the defaults."""
        nx, spacing = MAPS[self.map_name]
        return ScenarioConfig(trajectory=self.trajectory, duration=duration,
                              camera_rate=self.camera_rate, seed=seed,
                              marker_map=MarkerMap.grid(nx, nx, spacing), profile=profile,
                              estimator=EstimatorConfig.from_params(params) if params else None,
                              camera_delay=self.camera_delay)


def default_cases() -> list[StudyCase]:
    """All 12 cases, trajectory-major."""
    return [StudyCase(tr, rate, m) for tr in ("hover", "figure8", "aggressive")
            for rate in (10.0, 30.0) for m in ("dense", "sparse")]


def _pos_rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err[:, POS] ** 2, axis=1)))) if len(err) else math.nan


def _att_rmse_deg(err: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.sum(err[:, ATT] ** 2, axis=1))))) if len(err) else math.nan


def pose_nees(rec) -> np.ndarray:
    """NEES (n,) of the pose [r_G, alpha] (6 dof) of a :class:`FilterRecord`."""
    idx = np.r_[POS, ATT]
    e = rec.error[:, idx]
    P = rec.P[:, idx][:, :, idx]
    return np.einsum("ni,ni->n", e, np.linalg.solve(P, e[:, :, None])[:, :, 0])


def run_once(case: StudyCase, seed: int, duration: float = 30.0, settle_s: float = 1.0,
             smoother: bool = True, profile: str = "ideal",
             baselines: bool = True, params: dict | None = None) -> dict[str, float]:
    """One seeded run of ``case``; returns the figures of every estimator (module docstring).

    Keys: ``ekf_pos`` [m], ``ekf_att`` [deg], ``ekf_nees`` (15 dof, mean), ``tag_pos`` [m],
    ``tag_att`` [deg], ``tag_avail`` [0..1], ``imu_pos`` [m], ``smoother_pos`` [m],
    ``smoother_att`` [deg], ``ekf_vs_forward`` (max |difference| of the two EKF runs),
    ``ekf_pose_nees`` (6 dof, mean), ``ekf_final`` [m] (position error at the end),
    ``ekf_start`` [s] (first output after the start of the run), ``ekf_recoveries``, ``ekf_yaw``
    [deg] (RMSE of psi), ``ekf_gated`` (fraction of the markers measured that the gate rejected).
    """
    if duration <= settle_s:
        raise EvaluationError(f"duration {duration} s must exceed the settle time {settle_s} s")
    run = simulate(case.scenario(seed, duration, profile, params))
    cfg = run.estimator or EstimatorConfig.default()
    P0 = cfg.initial_covariance()
    rng = np.random.default_rng(10_000 + seed)
    x0 = run.true_state(0) + np.linalg.cholesky(P0) @ rng.standard_normal(P0.shape[0])
    t_settle = float(run.imu.t[0]) + settle_s

    if profile == "ideal":
        rec = run_filter(run, FusionEstimator(cfg), x0=x0, P0=P0)
    else:                                  # a real platform's start: from the markers
        rec = run_filter(run, FusionEstimator(cfg))
    if len(rec.t) == 0:
        raise EvaluationError(f"{case.label} seed {seed}: the filter never started")
    t_ekf = max(t_settle, float(rec.t[0]) + settle_s)
    keep = rec.t >= t_ekf
    e_ekf = rec.error[keep]
    out = {"ekf_pos": _pos_rmse(e_ekf), "ekf_att": _att_rmse_deg(e_ekf),
           "ekf_nees": float(np.mean(rec.nees()[keep])),
           "ekf_pose_nees": float(np.mean(pose_nees(rec)[keep])),
           "ekf_final": float(np.linalg.norm(rec.error[-1, POS])),
           "ekf_start": float(rec.t[0] - run.imu.t[0]),
           "ekf_recoveries": float(rec.estimator.all_counters().get("recoveries", 0)),
           "ekf_yaw": float(np.degrees(np.sqrt(np.mean(e_ekf[:, 8] ** 2)))),
           "ekf_gated": rec.estimator.all_counters().get("marker_gated", 0)
           / max(1, sum(len(f.observations) for f in run.frames))}

    if not baselines:
        return out
    tag = tag_only(run, cfg)
    tk = tag.t >= t_settle
    e_tag = np.zeros((int(tk.sum()), 15))
    e_tag[:, POS] = tag.r_G[tk] - tag.x_true[tk, POS]
    e_tag[:, ATT] = wrap_angle(tag.alpha[tk] - tag.x_true[tk, ATT])
    frames_after = sum(1 for f in run.frames if f.t >= t_settle)
    out.update(tag_pos=_pos_rmse(e_tag), tag_att=_att_rmse_deg(e_tag),
               tag_avail=float(tk.sum()) / frames_after if frames_after else 0.0)

    dr = dead_reckoning(run, cfg)
    e_dr = (dr.x - dr.x_true)[dr.t >= t_settle]
    out["imu_pos"] = _pos_rmse(e_dr)

    if smoother and profile == "ideal":
        fp, sm = smooth_run(run, cfg, x0, P0)
        imu_nodes = np.flatnonzero(fp.is_imu)[1:]
        # The estimator publishes at an IMU stamp before a frame of the same stamp is applied:
        # its output there is the forward pass's prior.
        out["ekf_vs_forward"] = float(np.abs(fp.x_prior[imu_nodes] - rec.x).max())
        truth = np.array([run.true_state(k) for k in range(1, len(run.imu.t))])
        e_sm = sm.x[imu_nodes] - truth
        e_sm[:, ATT] = wrap_angle(e_sm[:, ATT])
        e_sm = e_sm[sm.t[imu_nodes] >= t_settle]
        out.update(smoother_pos=_pos_rmse(e_sm), smoother_att=_att_rmse_deg(e_sm))
    return out


@dataclass
class CaseSummary:
    """Per-run figures of one case (``runs[key]`` is a list over seeds) and their statistics."""

    case: StudyCase
    runs: dict[str, list[float]] = field(default_factory=dict)

    def mean(self, key: str) -> float:
        """Mean over the runs where ``key`` is defined (NaN: tag-only never had 3 markers)."""
        v = np.asarray(self.runs[key], float)
        return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else math.nan

    def std(self, key: str) -> float:
        v = np.asarray(self.runs[key], float)
        return float(np.nanstd(v, ddof=1)) if np.isfinite(v).sum() > 1 else 0.0

    def ratio(self, num: str, den: str) -> tuple[float, float]:
        """Mean and standard deviation over runs of the per-run ratio num/den."""
        r = np.asarray(self.runs[num], float) / np.asarray(self.runs[den], float)
        r = r[np.isfinite(r)]
        if r.size == 0:
            return math.nan, math.nan
        return float(np.mean(r)), float(np.std(r, ddof=1)) if r.size > 1 else 0.0


def _job(args: tuple) -> tuple[StudyCase, dict[str, float]]:
    case, seed, duration, settle, smoother, profile, baselines, params = args
    return case, run_once(case, seed, duration, settle, smoother, profile, baselines, params)


def run_study(cases: list[StudyCase] | None = None, runs: int = 5, duration: float = 30.0,
              settle_s: float = 1.0, smoother: bool = True, workers: int = 1,
              first_seed: int = 0, profile: str = "ideal", baselines: bool = True,
              params: dict | None = None, scheduler=None) -> tuple[list[CaseSummary], float]:
    """``runs`` seeded runs (seeds first_seed..) of each case; returns the summaries and the wall
    time [s]. ``workers`` > 1 runs them in that many local processes, ``scheduler`` (a Dask
    scheduler's address or a ``distributed.Client``) on that cluster (:class:`.jobs.JobRunner`;
    the results do not depend on where they ran)."""
    if runs < 1:
        raise EvaluationError(f"--runs must be >= 1, got {runs}")
    cases = cases or default_cases()
    jobs = [(c, first_seed + r, duration, settle_s, smoother, profile, baselines, params)
            for c in cases for r in range(runs)]
    t0 = time.perf_counter()
    with JobRunner(_job, workers=workers, scheduler=scheduler) as runner:
        results = runner.map((j,) for j in jobs)
    summaries = {c: CaseSummary(c) for c in cases}
    for case, figures in results:
        for k, v in figures.items():
            summaries[case].runs.setdefault(k, []).append(v)
    return [summaries[c] for c in cases], time.perf_counter() - t0


def _pm(mean: float, std: float, scale: float, digits: int) -> str:
    if not math.isfinite(mean):
        return "n/a (no frame with 3 markers)"
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


def study_table(summaries: list[CaseSummary]) -> str:
    """Markdown: per case, mean ± standard deviation over runs of every estimator's figures."""
    has_sm = all("smoother_pos" in s.runs for s in summaries)
    head = ("| case | runs | EKF pos RMSE [mm] | EKF att [deg] | EKF NEES (15) | EKF pose NEES (6) "
            "| EKF final error, worst run [mm] | tag-only pos [mm] "
            "| tag-only frames solved | IMU-only pos [m] |")
    sep = "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    if has_sm:
        head += " RTS smoother pos [mm] |"
        sep += "---:|"
    lines = [head, sep]
    for s in summaries:
        n = len(s.runs["ekf_pos"])
        row = (f"| {s.case.label} | {n} | {_pm(s.mean('ekf_pos'), s.std('ekf_pos'), 1e3, 2)} "
               f"| {_pm(s.mean('ekf_att'), s.std('ekf_att'), 1, 3)} "
               f"| {_pm(s.mean('ekf_nees'), s.std('ekf_nees'), 1, 1)} "
               f"| {_pm(s.mean('ekf_pose_nees'), s.std('ekf_pose_nees'), 1, 1)} "
               f"| {1e3 * max(s.runs['ekf_final']):.1f} "
               f"| {_pm(s.mean('tag_pos'), s.std('tag_pos'), 1e3, 2)} "
               f"| {100 * s.mean('tag_avail'):.0f}% "
               f"| {_pm(s.mean('imu_pos'), s.std('imu_pos'), 1, 2)} |")
        if has_sm:
            row += f" {_pm(s.mean('smoother_pos'), s.std('smoother_pos'), 1e3, 2)} |"
        lines.append(row)
    return "\n".join(lines)


def baselines_table(summaries: list[CaseSummary]) -> str:
    """Markdown: the position-RMSE ratios EKF / tag-only (target <= 0.5), EKF / smoother."""
    has_sm = all("smoother_pos" in s.runs for s in summaries)
    lines = ["| case | EKF / tag-only (target <= 0.5) | meets target | EKF / IMU-only "
             + ("| EKF / RTS smoother |" if has_sm else "|"),
             "|---|---:|:---:|---:|" + ("---:|" if has_sm else "")]
    for s in summaries:
        rt, st = s.ratio("ekf_pos", "tag_pos")
        ri, si = s.ratio("ekf_pos", "imu_pos")
        ok = "yes" if math.isfinite(rt) and rt <= 0.5 else ("n/a" if not math.isfinite(rt) else "no")
        row = f"| {s.case.label} | {_pm(rt, st, 1, 3)} | {ok} | {ri:.2e} |"
        if has_sm:
            rs, ss = s.ratio("ekf_pos", "smoother_pos")
            row += f" {_pm(rs, ss, 1, 2)} |"
        lines.append(row)
    return "\n".join(lines)
