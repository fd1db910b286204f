"""Filter consistency tests (Bar-Shalom, Li, Kirubarajan 2001, section 5.4).

Over N independent Monte-Carlo runs, the run-averaged NEES at each time step, times N, is
chi-square with N n_x degrees of freedom if the filter is consistent; its two-sided
``1 - alpha`` acceptance band is ``[chi2.ppf(alpha/2, N n) / N, chi2.ppf(1 - alpha/2, N n) / N]``.
The same holds for the NIS of the measurement updates with n = the measurement dimension.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from ..core.config import EstimatorConfig
from ..core.fusion import FusionEstimator
from ..sim.scenario import ScenarioConfig, run_filter, simulate


def chi2_band(dof: np.ndarray | int, runs: int, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Band for the average over ``runs`` runs of a chi-square(``dof``) statistic."""
    dof = np.asarray(dof)
    a = (1.0 - confidence) / 2.0
    return chi2.ppf(a, runs * dof) / runs, chi2.ppf(1.0 - a, runs * dof) / runs


@dataclass
class MonteCarloResult:
    """Per time step (IMU rate): run-averaged NEES (n,); per camera frame: run-averaged NIS (m,)
    of all accepted markers and its average dof (m,); the share of steps inside each band."""

    t: np.ndarray
    nees: np.ndarray
    nees_band: tuple[np.ndarray, np.ndarray]
    t_nis: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    nis_band: tuple[np.ndarray, np.ndarray]
    errors: np.ndarray             # (runs, n, 15)
    runs: int

    @property
    def nees_inside(self) -> float:
        lo, hi = self.nees_band
        return float(np.mean((self.nees >= lo) & (self.nees <= hi)))

    @property
    def nis_inside(self) -> float:
        lo, hi = self.nis_band
        return float(np.mean((self.nis >= lo) & (self.nis <= hi)))


def monte_carlo(base: ScenarioConfig, runs: int, estimator: EstimatorConfig | None = None,
                confidence: float = 0.95, first_seed: int = 0) -> MonteCarloResult:
    """``runs`` seeded runs of ``base``; each filter starts from x0 ~ N(x_true, P0) at t = 0.

    ``estimator`` (default: the scenario's) is the filter's configuration, which may differ from
    the simulator's truth (e.g. to show that an overconfident filter fails).
    """
    sim_cfg = base.estimator or EstimatorConfig.default()
    filt_cfg = estimator or sim_cfg
    nees, errs, nis_all = [], [], []
    t = None
    for r in range(runs):
        cfg = replace(base, seed=first_seed + r)
        run = simulate(cfg)
        rng = np.random.default_rng(10_000 + first_seed + r)
        P0 = filt_cfg.initial_covariance()
        x0 = run.true_state(0) + np.linalg.cholesky(P0) @ rng.standard_normal(P0.shape[0])
        rec = run_filter(run, FusionEstimator(filt_cfg), x0=x0, P0=P0)
        nees.append(rec.nees())
        errs.append(rec.error)
        nis_all.append(rec.nis)
        t = rec.t
    n_frames = min(len(n) for n in nis_all)
    nis = np.array([[v for _, v, _ in n[:n_frames]] for n in nis_all])
    dof = np.array([[d for _, _, d in n[:n_frames]] for n in nis_all])
    t_nis = np.array([tt for tt, _, _ in nis_all[0][:n_frames]])
    # Runs see different numbers of markers in a frame: the sum over runs of independent
    # chi-square NIS values is chi-square with the summed dof, so the band is exact.
    dof_sum = dof.sum(axis=0)
    a = (1.0 - confidence) / 2.0
    nis_band = (chi2.ppf(a, dof_sum) / runs, chi2.ppf(1.0 - a, dof_sum) / runs)
    return MonteCarloResult(t, np.mean(nees, axis=0), chi2_band(15, runs, confidence), t_nis,
                            nis.sum(axis=0) / runs, dof_sum / runs, nis_band, np.array(errs), runs)
