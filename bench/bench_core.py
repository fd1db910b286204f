"""Core benchmark: filter step timings (against filterpy on identical matrices) and accuracy.

Run: ``make bench`` (all benchmarks) or ``.venv/bin/python bench/bench_core.py``. Prints
markdown tables; the timings are medians over many calls in one run (the machine is shared and
noisy: compare the ratios, which are measured side by side).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.core.config import EstimatorConfig  # noqa: E402
from fiducial_ins_ros.core.ekf import Ekf  # noqa: E402
from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame, MarkerObservation  # noqa: E402
from fiducial_ins_ros.core.model import (F_matrix, h_markers, half_process_noise,  # noqa: E402
                                         linearize_markers, propagate_mean, transition_matrix)
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate  # noqa: E402


def _median_us(fn, n: int, setup=None) -> float:
    times = np.empty(n)
    for i in range(n):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def _started(cfg: EstimatorConfig, converged: bool = False) -> Ekf:
    """A running filter; ``converged``: with the covariance of steady tracking (one second of
    IMU and 4-marker frames), so that an update is a steady-state one, not the first big one."""
    ekf = Ekf(cfg)
    x0 = np.zeros(15)
    x0[0:3] = [0.3, -0.2, 1.5]
    x0[6:9] = [0.1, -0.05, 0.7]
    ekf.initialize(0.0, x0)
    if converged:
        rng = np.random.default_rng(1)
        for k in range(1, 201):
            ekf.predict(ImuSample(0.005 * k, np.array([0.0, 0.0, 9.80665]), np.zeros(3)))
            if k % 6 == 0:
                ekf.update(_frame(ekf, 4, rng))
    return ekf


def _frame(ekf: Ekf, q: int, rng) -> MarkerFrame:
    r_G = np.c_[rng.uniform(-1.5, 1.5, (q, 2)) + ekf.x[0:2], np.zeros(q)]
    y = h_markers(ekf.x, r_G, ekf.config.D_CB, ekf.config.r_B_CB)
    R = np.diag([1e-6, 1e-6, 1e-4])
    return MarkerFrame(ekf.t, tuple(MarkerObservation(i, y[i] + rng.normal(0, 1e-3, 3), R, r_G[i])
                                    for i in range(q)))


def applied_frame_us(seconds: float = 20.0) -> float:
    """Median time [us] of one image's ``FusionEstimator.add_markers`` with the defaults of a
    real platform (corners, process-noise adaptation, recovery monitor), 7 markers per image,
    each image two IMU samples late: roll back, the corners update, adaptation and monitor,
    replay. The run is test/core/test_pinned_run.py's (its numbers are pinned there)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test" / "core"))
    from test_pinned_run import run

    run(1.0)                                       # compiled code loaded, caches warm
    times: list[float] = []
    run(seconds, times)
    return float(np.median(times) * 1e6)


def timing_table(n: int = 20000) -> str:
    from filterpy.kalman import ExtendedKalmanFilter

    cfg = EstimatorConfig.default()
    rng = np.random.default_rng(0)
    acc = np.array([0.1, -0.2, 9.81]) + rng.normal(0, 0.1, (n, 3))
    gyr = rng.normal(0, 0.2, (n, 3))
    samples = [ImuSample(0.005 * (k + 1), acc[k], gyr[k]) for k in range(n)]

    ours = _started(cfg)
    t_pred = _median_us(lambda i: ours.predict(samples[i]), n)

    # filterpy on identical matrices: Phi, Qd from the model functions the filter runs, mean by
    # its integrator
    fp = ExtendedKalmanFilter(dim_x=15, dim_z=12)
    ref = _started(cfg)
    fp.x, fp.P = ref.x.copy(), ref.P.copy()
    state = {"u0": None}

    def fp_predict(i):
        s = samples[i]
        u1 = np.r_[s.accel, s.gyro]
        u0 = u1 if state["u0"] is None else state["u0"]
        x = fp.x
        Phi = transition_matrix(F_matrix(x, 0.5 * (u0 + u1)), 0.005)
        Qh = half_process_noise(ref._Qc_const, x, ref._q_gyr, 0.005)
        fp.F, fp.Q = Phi, Phi @ Qh @ Phi.T + Qh         # Qd = (Phi Qc Phi^T + Qc) dt / 2
        fp.predict_x = lambda u, x=x, u0=u0, u1=u1: setattr(
            fp, "x", propagate_mean(x, u0, u1, 0.005, cfg.gravity))
        fp.predict()
        state["u0"] = u1

    t_fp_pred = _median_us(fp_predict, n)

    rows = [("predict (one IMU sample)", t_pred, t_fp_pred)]
    upd = {}
    for q in (1, 4, 16):
        ekf = _started(cfg, converged=True)
        frames = [_frame(ekf, q, rng) for _ in range(200)]
        snap = ekf.snapshot()
        upd[q] = _median_us(lambda i: ekf.update(frames[i % 200]), 5000,
                            setup=lambda: ekf.restore(snap))
    # filterpy 4-marker update, same H, h, R
    ekf = _started(cfg, converged=True)
    frames = [_frame(ekf, 4, rng) for _ in range(200)]
    x0, P0 = ekf.x.copy(), ekf.P.copy()

    def fp_setup():
        fp.x, fp.P = x0.copy(), P0.copy()

    def fp_update(i):
        f = frames[i % 200]
        z = np.concatenate([o.r_C_iC for o in f.observations])
        r_G = np.array([o.r_G_iG for o in f.observations])
        R = np.zeros((12, 12))
        for j, o in enumerate(f.observations):
            R[3 * j:3 * j + 3, 3 * j:3 * j + 3] = o.R_C
        lin = {}

        def jacobian(x):          # one linearisation serves both of filterpy's callbacks
            lin["h"], H = linearize_markers(x, r_G, cfg.D_CB, cfg.r_B_CB)
            return H
        fp.update(z, jacobian, lambda x: lin["h"].ravel(), R)

    t_fp_upd = _median_us(fp_update, 5000, setup=fp_setup)

    # the same, with H and h(x) computed before the clock starts: filterpy's update alone
    pre = {}
    for i in range(200):
        f = frames[i]
        r_G = np.array([o.r_C_iC for o in f.observations]), np.array([o.r_G_iG for o in f.observations])
        h, H = linearize_markers(x0, r_G[1], cfg.D_CB, cfg.r_B_CB)
        R = np.zeros((12, 12))
        for j, o in enumerate(f.observations):
            R[3 * j:3 * j + 3, 3 * j:3 * j + 3] = o.R_C
        pre[i] = (r_G[0].ravel(), H, h.ravel(), R)

    def fp_update_pre(i):
        z, H, h, R = pre[i % 200]
        fp.update(z, lambda x: H, lambda x: h, R)

    t_fp_pre = _median_us(fp_update_pre, 5000, setup=fp_setup)
    rows += [("update, 1 marker", upd[1], None), ("update, 4 markers", upd[4], t_fp_upd),
             ("update, 4 markers; filterpy given H, h(x) precomputed", upd[4], t_fp_pre),
             ("update, 16 markers", upd[16], None),
             ("applied frame, corners default, 7 markers", applied_frame_us(), None)]
    targets = {"predict (one IMU sample)": 30.0, "update, 4 markers": 60.0}
    from fiducial_ins_ros.core import jit
    out = ["| step | fiducial_ins [us] | filterpy EKF [us] | filterpy / ours | target [us] |",
           "|---|---:|---:|---:|---:|"]
    for name, ours_us, fp_us in rows:
        ratio = f"{fp_us / ours_us:.2f}x" if fp_us else "-"
        fps = f"{fp_us:.1f}" if fp_us else "-"
        tgt = f"<= {targets[name]:.0f}" if name in targets else "-"
        out.append(f"| {name} | {ours_us:.1f} | {fps} | {ratio} | {tgt} |")
    out.append("")
    out.append(f"Medians of {n} predicts and 5000 updates (each from the same steady-state prior). "
               "The applied frame: the median over the 20 s run of test/core/test_pinned_run.py "
               "(corners, adaptation and recovery on, each image applied two IMU samples late: "
               "roll back, update, adaptation, monitor, replay of two samples). "
               "filterpy runs the same Phi, Qd, H, h(x) and R, computed by this package's model "
               "functions (one linearisation per update serving both its HJacobian and Hx), and the "
               "same mean integrator; "
               "ours also checks and gates every marker, builds its per-marker results and runs "
               "the iterated-EKF test. "
               + ("Ours runs its steps compiled (numba: core/predict_kernel.py and "
                  "core/update_kernel.py, linearisation included); filterpy's callbacks are this "
                  "package's model functions, so the third row gives filterpy H and h(x) for free "
                  "to compare the update steps alone."
                  if jit.AVAILABLE else
                  "numba is not in use here: ours runs the same steps uncompiled."))
    return "\n".join(out)


def accuracy_table(seeds=(0, 1, 2, 3, 4), duration: float = 60.0) -> str:
    out = ["| seed | pos RMSE [mm] | vel RMSE [mm/s] | vel RMSE t>2s [mm/s] | att RMSE [deg] | "
           "accel bias err [m/s^2] | gyro bias err [rad/s] | mean NEES (15) | markers/frame |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    agg = []
    for seed in seeds:
        run = simulate(ScenarioConfig(trajectory="figure8", duration=duration, seed=seed))
        rec = run_filter(run)
        e = rec.error
        late = rec.t > 2.0
        pos = np.sqrt(np.mean(np.sum(e[:, 0:3] ** 2, axis=1)))
        vel = np.sqrt(np.mean(np.sum(e[:, 3:6] ** 2, axis=1)))
        vel_late = np.sqrt(np.mean(np.sum(e[late, 3:6] ** 2, axis=1)))
        att = np.degrees(np.sqrt(np.mean(np.sum(e[:, 6:9] ** 2, axis=1))))
        ba = np.linalg.norm(e[-1, 9:12])
        bg = np.linalg.norm(e[-1, 12:15])
        nees = float(np.mean(rec.nees()))
        mpf = np.mean([len(f.observations) for f in run.frames])
        agg.append((pos, vel, vel_late, att, ba, bg, nees))
        out.append(f"| {seed} | {pos * 1e3:.2f} | {vel * 1e3:.1f} | {vel_late * 1e3:.1f} | {att:.4f} | "
                   f"{ba:.4f} | {bg:.2e} | {nees:.1f} | {mpf:.1f} |")
    m = np.mean(agg, axis=0)
    out.append(f"| mean | {m[0] * 1e3:.2f} | {m[1] * 1e3:.1f} | {m[2] * 1e3:.1f} | {m[3]:.4f} | "
               f"{m[4]:.4f} | {m[5]:.2e} | {m[6]:.1f} | |")
    out.append("")
    out.append(f"Default {duration:.0f} s figure-eight (1 m/s, 1.5 m altitude, +-20 deg), 200 Hz "
               "ADIS16448-class IMU, 30 Hz signal-level marker positions (0.2 m tags 1 m apart), "
               "filter initialised from the first two frames (velocity from their difference). Bias errors "
               "are the norms at the end. Targets: position RMSE <= 10 mm, attitude <= 0.3 deg, "
               "velocity <= 30 mm/s.")
    return "\n".join(out)


def main() -> str:
    text = ("### Filter core: time per step\n\n" + timing_table()
            + "\n\n### Filter core: accuracy (signal level)\n\n" + accuracy_table())
    return text


if __name__ == "__main__":
    print(main())
