"""Issue 11 at the pipeline: a recovery from divergence is counted in /diagnostics, which says
WARN with the reason for a while and then OK again."""
import numpy as np

from fiducial_ins_ros.core.measurements import MarkerFrame
from fiducial_ins_ros.core.state import ATT
from fiducial_ins_ros.pipeline import OK, RECOVERY_WARN_S, WARN, Pipeline
from fiducial_ins_ros.sim.scenario import ScenarioConfig, simulate
from fiducial_ins_ros.vision.markers import MarkerMap


def test_a_recovery_is_counted_and_warned_then_ok():
    run = simulate(ScenarioConfig(trajectory="figure8", duration=12.0, seed=4, profile="realistic"))
    pipe = Pipeline(run.estimator, MarkerMap.grid())
    rows = []
    injected = False
    for item in run.events():
        if isinstance(item, MarkerFrame):
            pipe.add_frame(item)
            continue
        out = pipe.add_imu(item)
        if out is None:
            continue
        f = pipe.fusion
        if not injected and item.t >= 3.0:          # a 20 deg yaw error in the running filter
            x = f.ekf.x.copy()
            x[ATT.start + 2] += np.radians(20.0)
            f.start(item.t, x, f.ekf.P)
            injected = True
        level, message, values = pipe.status()
        rows.append((item.t, level, message, values.get("filter.recoveries", 0)))
    t = np.array([r[0] for r in rows])
    level = np.array([r[1] for r in rows])
    n_rec = np.array([r[3] for r in rows])
    assert n_rec[-1] == 1 and np.all(n_rec[t < 3.0] == 0)
    t_rec = t[np.argmax(n_rec == 1)]
    assert 3.0 < t_rec < 3.5
    after = (t > t_rec + 0.01) & (t < t_rec + RECOVERY_WARN_S - 0.01)
    assert np.all(level[after] == WARN)
    assert all("recovered from divergence" in r[2] for r, a in zip(rows, after) if a)
    assert np.all(level[t > t_rec + RECOVERY_WARN_S + 0.1] == OK)
    assert np.all(level[(t > 1.0) & (t < 3.0)] == OK)
