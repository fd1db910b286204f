"""``fiducial_ins tune`` on simulated bags with known noise: what it recovers, from the package's
defaults, and what that does to NIS and NEES; the same search on a Dask LocalCluster.

Bags: `fiducial_ins simulate`'s ideal profile (ADIS16448 densities) and one realistic-profile
bag, still for 3 s, images stamped 20 ms late (the true ``camera.time_offset`` is -0.02). The tuner starts from the defaults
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

DELAY = 0.02
SEED = 4
BAGS = (("figure8", 20.0, "ideal"), ("aggressive", 10.0, "ideal"), ("aggressive", 10.0, "realistic"),
        ("figure8", 20.0, "realistic"))


def _row(name: str, dur: float, profile: str, r: T.TuneResult, wall: float) -> str:
    from fiducial_ins_ros.sim.profiles import get_profile

    n = get_profile(profile).draw(SEED).imu_noise
    a = r.after
    e0, e1 = r.eval_before, r.eval_after
    still = f"{r.allan.gyro:.3g} / {r.allan.accel:.3g}" if r.allan is not None else "none"
    return (f"| {name}, {profile}, {dur:g} s (3 s still) | {still} "
            f"| {a['imu.gyro_noise_density']:.3g} ({n.gyro_noise_density:.3g}) "
            f"| {a['imu.accel_noise_density']:.3g} ({n.accel_noise_density:.3g}) "
            f"| {1e3 * a['camera.time_offset']:.2f}, " + (
                f"online (prior sigma {1e3 * a['camera.time_offset_sigma']:.1f})"
                if a["camera.estimate_time_offset"] else "held") + " "
            f"| {a['vision.sigma_px']:.3g} + {a['vision.sigma_edge_px']:.3g}/e "
            f"| {1e3 * a['map.position_sigma']:.3g} "
            f"| {e0.nis_per_dof:.2f} -> {e1.nis_per_dof:.2f} | {e0.nees:.0f} -> {e1.nees:.1f} "
            f"| {r.search.evaluations} in {wall:.0f} s |")


def main() -> str:
    values = load_params_file(None)
    rows, extra = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name, dur, profile in BAGS:
            bag = Path(tmp) / f"{name}_{profile}.mcap"
            simulate_bag(bag, SimSettings(scenario=name, duration_s=dur, still_s=3.0,
                                          camera_delay_s=DELAY, seed=SEED, profile=profile),
                         progress=False)
            data = T.measure_bag(bag, values)
            t0 = time.perf_counter()
            r = T.tune(bag, values, workers=2, data=data, log=lambda s: None)
            wall = time.perf_counter() - t0
            rows.append(_row(name, dur, profile, r, wall))
            if name == "aggressive" and profile == "ideal":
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
    head = ("| bag | Allan, still: gyro / accel | gyro density [rad/s/sqrt(Hz)] (truth, white) "
            "| accel density [m/s^2/sqrt(Hz)] (truth, white) | time offset [ms] (truth -20), "
            "how the file has the filter treat it "
            "| corner model [px] | map sigma [mm] (truth: ideal 0, realistic 2) "
            "| NIS per dof before -> after | position NEES (3) before -> after | filter runs |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    extra.append("The realistic profile adds vibration (seed 4: 0.015 rad/s and 0.30 m/s^2 RMS, "
                 "also while still) to the white noise: noise plus vibration are white-equivalent "
                 "to about 2.3e-3 and 0.039 at 200 Hz, which the search raises the still values "
                 "toward.")
    return "\n".join([head, *rows, "", *extra, ""])


if __name__ == "__main__":
    print(main())
