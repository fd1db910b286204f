"""The estimator's numbers on one fixed run with the defaults of a real platform (corners, the
process-noise adaptation and the recovery monitor on), pinned: a change that only makes the
filter faster (issue 15: compiled kernels, precomputed indices, fewer copies) must leave them
as they were to rounding (1e-9 relative).

The run is built here from the core's own models (no simulator, so that work on sim/ cannot
move it): 4 s over a grid of markers at 1.5 m, moving at constant velocity and turning slowly,
with IMU noise, the corners and positions measured with noise, every frame delivered two IMU
samples late (roll back, update, replay). The pinned values were computed by this file's
:func:`run` on main 263a2f2 (before the per-frame speed-ups of session 7).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.corners import linearize_corners
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation
from fiducial_ins_ros.core.model import h_markers
from fiducial_ins_ros.core.state import ATT, N_STATE, POS, VEL

DT = 0.005
FRAME_EVERY = 7                     # IMU samples per image (about 28.6 Hz)
SIZE = 0.2
GRID = np.array([[x, y, 0.0] for x in np.arange(-2.0, 3.01, 0.5) for y in np.arange(-2.0, 2.01, 0.5)])


def _truth(t: float) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[POS] = [-0.6 + 0.3 * t, -0.2 + 0.1 * t, 1.5]
    x[VEL] = [0.3, 0.1, 0.0]
    x[ATT] = [0.0, 0.0, 0.1 + 0.2 * t]
    return x


def _frame(t: float, cfg: EstimatorConfig, rng) -> MarkerFrame:
    """The markers in view of the true state at t (at most 7), corners and position noisy."""
    x = _truth(t)
    near = GRID[np.argsort(np.linalg.norm(GRID[:, :2] - x[:2], axis=1))[:7]]
    R_GM = np.repeat(np.eye(3)[None], len(near), axis=0)
    h, _, _ = linearize_corners(x, near, R_GM, np.full(len(near), SIZE), cfg.D_CB, cfg.r_B_CB)
    p = h_markers(x, near, cfg.D_CB, cfg.r_B_CB)
    sigma_n, R_C = 1e-3, np.diag([1e-3, 1e-3, 3e-3]) ** 2
    obs = []
    for i in range(len(near)):
        y = h[i] + rng.normal(0.0, sigma_n, 8)
        obs.append(MarkerObservation(i, p[i] + rng.normal(0.0, 1.0, 3) * np.sqrt(np.diag(R_C)),
                                     R_C, near[i], R_GM=np.eye(3), corners_n=y.reshape(4, 2),
                                     corners_cov=np.eye(8) * sigma_n ** 2, size=SIZE))
    return MarkerFrame(t, tuple(obs))


def run(seconds: float = 4.0, frame_times: list | None = None):
    """``(estimator, recorded x (n, 15), recorded sqrt(diag P) (n, 15))`` of the run;
    ``frame_times`` gets the time [s] of every ``add_markers`` (bench/bench_core.py's row)."""
    cfg = replace(EstimatorConfig.default(), adapt_process_noise=True, adapt_settle=0.5)
    assert cfg.update_measurement == "corners"
    rng = np.random.default_rng(7)
    est = FusionEstimator(cfg)
    n = int(round(seconds / DT))
    xs, sig = [], []
    late = []
    for k in range(n + 1):
        t = k * DT
        accel = np.array([0.0, 0.0, cfg.gravity]) + rng.normal(0.0, 0.05, 3)
        gyro = np.array([0.0, 0.0, 0.2]) + rng.normal(0.0, 0.005, 3)
        sample = ImuSample(t, accel, gyro)
        if k == 0:
            est.add_imu(sample)
            x0 = _truth(0.0) + np.r_[[0.01, -0.01, 0.005], [0.02] * 3, [0.005] * 3, [0.0] * 6]
            est.start(0.0, x0, cfg.initial_covariance())
            continue
        out = est.add_imu(sample)
        xs.append(out.x.copy())
        sig.append(np.sqrt(np.diag(out.P)))
        if k % FRAME_EVERY == 0:
            late.append(_frame(t, cfg, rng))
        if late and k % FRAME_EVERY == 2:           # two samples after its stamp
            t0 = time.perf_counter()
            est.add_markers(late.pop(0))
            if frame_times is not None:
                frame_times.append(time.perf_counter() - t0)
    return est, np.array(xs), np.array(sig)


#: the state at the end (15,)
PINNED_X_END = np.array([
    0.601897864530391, 0.19856315068886876, 1.5005500840952426,
    0.304740243635202, 0.09886832943855522, -0.0013091281928451744,
    0.0009763347014130864, 0.0009589265412164457, 0.9003674711299099,
    -0.0026924147330877153, 0.00030312213871558493, 0.002863986380526559,
    -0.0005648296384333476, -0.0006328182009678639, -2.3737915801034257e-05])
#: sqrt(diag P) at the end (15,)
PINNED_SIGMA_END = np.array([
    0.0030581805775155265, 0.0030956680262283743, 0.0019589705505888844,
    0.015797855995822004, 0.015808860022730426, 0.014892178860969827,
    0.0017229031702561087, 0.0016898799331881392, 0.0010106953844200386,
    0.020186363302750737, 0.020182623457303393, 0.019658754148427368,
    0.001682524727861155, 0.0016812304174458842, 0.0015887646784348854])
#: the recorded states summed over the run (15,)
PINNED_X_SUM = np.array([
    0.5904460980581632, 0.2471077601486425, 1200.01254447723,
    243.39494276735238, 80.8167401682715, 0.5238375081075674,
    -0.042786221456309906, -0.02342886352945477, 400.4573813779334,
    -5.767868551729401, 1.850930569734229, 4.883037536868073,
    -1.1109599452217214, -2.3469433978898073, 0.16795167047730528])
#: sqrt(diag P) summed over the run (15,)
PINNED_SIGMA_SUM = np.array([
    4.158666833476818, 4.159118915144098, 2.9308578263666907,
    46.13077281091231, 46.18000446995249, 43.745072068665074,
    1.9833959637691438, 1.9835162805271949, 1.187882436332436,
    33.96097707167319, 33.95781999580919, 33.64377041534182,
    5.5207240158548005, 5.468419673943069, 4.061085574599159])
#: the adaptation's PSD scale at the end
PINNED_SCALE = 0.6325107505571804


def test_the_run_is_what_it_was_before_the_speed_ups():
    est, xs, sig = run()
    counters = est.all_counters()
    assert est.adapter.updates > 0                   # the adaptation acted
    assert counters["resets"] == 0 and counters["recoveries"] == 0
    np.testing.assert_allclose(xs[-1], PINNED_X_END, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sig[-1], PINNED_SIGMA_END, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(xs.sum(axis=0), PINNED_X_SUM, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sig.sum(axis=0), PINNED_SIGMA_SUM, rtol=1e-9, atol=1e-13)
    assert abs(est.adapter.scale / PINNED_SCALE - 1.0) < 1e-9


def test_the_plain_path_gives_the_same_numbers():
    """One source for both paths (core/jit.py): the same run with numba disabled, in a fresh
    process (the switch is read at import), equals the pinned numbers the compiled path gives."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, numpy as np, test_pinned_run as t\n"
            "from fiducial_ins_ros.core import jit\n"
            "assert not jit.AVAILABLE\n"
            "est, xs, sig = t.run()\n"
            "np.testing.assert_allclose(xs[-1], t.PINNED_X_END, rtol=1e-9, atol=1e-12)\n"
            "np.testing.assert_allclose(sig[-1], t.PINNED_SIGMA_END, rtol=1e-9, atol=1e-15)\n"
            "np.testing.assert_allclose(xs.sum(axis=0), t.PINNED_X_SUM, rtol=1e-9, atol=1e-10)\n"
            "np.testing.assert_allclose(sig.sum(axis=0), t.PINNED_SIGMA_SUM, rtol=1e-9, "
            "atol=1e-13)\n"
            "assert abs(est.adapter.scale / t.PINNED_SCALE - 1.0) < 1e-9\n"
            "print('plain path ok')\n")
    here = Path(__file__).resolve().parent
    env = dict(os.environ, NUMBA_DISABLE_JIT="1",
               PYTHONPATH=os.pathsep.join([str(here), str(here.parents[1]),
                                           os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", code], cwd=here, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "plain path ok" in r.stdout
