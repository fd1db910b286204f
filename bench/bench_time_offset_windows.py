"""Where a late camera's position error comes from with t_d estimated (issue 12 part 4): one
realistic run of a study case (``StudyCase(trajectory, 30 Hz, map, delay)``, the same data as
``bench_profiles.py``'s seed), the EKF started from the markers, its position error RMS over
time windows, t_d's estimate at the end, the recoveries and bias inflations.

Run: ``.venv/bin/python bench/bench_time_offset_windows.py TRAJECTORY MAP SEED DELAY [JSON]``,
JSON estimator parameters over the defaults, e.g.
``figure8 dense 0 0.02 '{"camera.estimate_time_offset": true}'``. Two experiment keys that are
not parameters: ``"_wait": S`` (a frame waits S s for the IMU instead of the rate window) and
``"_trail": W`` (t_d's gyro mean over the past W s instead of the centred window).
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fiducial_ins_ros.core.config import ESTIMATOR_PARAMS  # noqa: E402
from fiducial_ins_ros.core.fusion import FusionEstimator  # noqa: E402
from fiducial_ins_ros.eval.study import StudyCase  # noqa: E402
from fiducial_ins_ros.sim.scenario import run_filter, simulate  # noqa: E402

WINDOWS = ((3.0, 6.0), (6.0, 10.0), (10.0, 20.0), (20.0, 31.0))


def main(tr: str, mp: str, seed: int, delay: float, extra: dict) -> str:
    hack = {k: extra.pop(k) for k in list(extra) if k.startswith("_")}
    params = {s.name: s.default for s in ESTIMATOR_PARAMS}
    params.update(extra)
    run = simulate(StudyCase(tr, 30.0, mp, delay).scenario(seed, 30.0, "realistic", params))
    est = FusionEstimator(run.estimator)
    if "_wait" in hack:
        est._wait = hack["_wait"]
    if "_trail" in hack:
        h, w = est.history, hack["_trail"]

        def trailing(t, half, D_BI):
            _, gyro, _ = h.body_imu(t - w, t, D_BI)
            if gyro.shape[0]:
                return gyro.mean(axis=0)
            return D_BI @ np.asarray(h.reading_at(t, hold_last=True).gyro, float)
        h.mean_body_rate = trailing
    rec = run_filter(run, est)
    t0 = rec.t[0] + 1.0
    e2 = np.sum(rec.error[:, 0:3] ** 2, axis=1)

    def rms(a, b):
        k = (rec.t >= a) & (rec.t < b)
        return 1e3 * float(np.sqrt(np.mean(e2[k])))
    td = est.ekf.time_offset
    c = est.all_counters()
    recoveries = [round(ev.t, 2) for ev in est.events if ev.kind == "recovery"]
    return (f"{tr} {mp} seed {seed} delay {delay}: from 1 s {rms(t0, 31.0):.2f} mm | "
            f"1-3 s {rms(t0, 3.0):.2f} | "
            + " | ".join(f"{a:.0f}-{b:.0f} s {rms(a, b):.2f}" for a, b in WINDOWS)
            + ("" if td is None else f" | t_d {1e3 * td.mean:.2f} +- {1e3 * td.var ** 0.5:.2f} ms")
            + f" | recoveries at {recoveries}, bias inflations {c['bias_inflations']}")


if __name__ == "__main__":
    a = sys.argv[1:]
    print(main(a[0], a[1], int(a[2]), float(a[3]), json.loads(a[4]) if len(a) > 4 else {}))
