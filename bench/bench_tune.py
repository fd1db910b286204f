"""``fiducial_ins tune`` on simulated bags with known noise: what it recovers, from the package's
defaults, and what that does to NIS and NEES; the same search on a Dask LocalCluster.

Bags: `fiducial_ins simulate`'s ideal profile (ADIS16448 densities), still for 3 s, images
stamped 20 ms late (the true ``camera.time_offset`` is -0.02). The tuner starts from the defaults
of config/estimator.yaml (densities 20x, a corner prior for real cameras, 3 mm map sigma, no time
offset) and writes nothing.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

from fiducial_ins_ros.eval import tune as T
from fiducial_ins_ros.offline import load_params_file, simulate_bag
from fiducial_ins_ros.ros.sim_source import SimSettings
from fiducial_ins_ros.sim.imu import ImuNoiseModel

DELAY = 0.02
BAGS = (("figure8", 20.0), ("aggressive", 10.0))


def _row(name: str, dur: float, r: T.TuneResult, wall: float) -> str:
    n = ImuNoiseModel()
    a = r.after
    err = lambda v, t: f"{100 * (v / t - 1):+.0f} %"  # noqa: E731
    e0, e1 = r.eval_before, r.eval_after
    return (f"| {name}, {dur:g} s (3 s still) | {a['imu.gyro_noise_density']:.3g} "
            f"({err(a['imu.gyro_noise_density'], n.gyro_noise_density)}) "
            f"| {a['imu.accel_noise_density']:.3g} "
            f"({err(a['imu.accel_noise_density'], n.accel_noise_density)}) "
            f"| {1e3 * a['camera.time_offset']:.2f} "
            f"({1e3 * (a['camera.time_offset'] + DELAY):+.2f}) "
            f"| {a['vision.sigma_px']:.3g} + {a['vision.sigma_edge_px']:.3g}/e "
            f"| {e0.nis_per_dof:.2f} -> {e1.nis_per_dof:.2f} | {e0.nees:.0f} -> {e1.nees:.1f} "
            f"| {r.search.evaluations} in {wall:.0f} s |")


def main() -> str:
    values = load_params_file(None)
    rows, extra = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name, dur in BAGS:
            bag = Path(tmp) / f"{name}.mcap"
            simulate_bag(bag, SimSettings(scenario=name, duration_s=dur, still_s=3.0,
                                          camera_delay_s=DELAY, seed=4), progress=False)
            data = T.measure_bag(bag, values)
            t0 = time.perf_counter()
            r = T.tune(bag, values, workers=2, data=data, log=lambda s: None)
            wall = time.perf_counter() - t0
            rows.append(_row(name, dur, r, wall))
            if name == "aggressive":
                from distributed import LocalCluster

                with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as c:
                    t0 = time.perf_counter()
                    rd = T.tune(bag, values, scheduler=c.scheduler_address, data=data,
                                log=lambda s: None)
                    wd = time.perf_counter() - t0
                same = rd.after == r.after and rd.search.objective == r.search.objective
                extra.append(f"The aggressive bag's search on a Dask LocalCluster (2 worker "
                             f"processes): {rd.search.evaluations} runs in {wd:.0f} s against "
                             f"{wall:.0f} s in 2 local processes; the same answer to the last "
                             f"bit: {'yes' if same else 'NO'}.")
    head = ("| bag | gyro density [rad/s/sqrt(Hz)] (truth 1.7e-4) | accel density [m/s^2/sqrt(Hz)] "
            "(truth 2.0e-3) | time offset [ms] (truth -20) | corner model [px] | NIS per dof "
            "before -> after | position NEES (3) before -> after | filter runs |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|")
    return "\n".join([head, *rows, "", *extra, ""])


if __name__ == "__main__":
    print(main())
