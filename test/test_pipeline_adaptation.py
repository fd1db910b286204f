"""adapt.process_noise through the pipeline: the factor in /diagnostics (status()), applied to
the filter's Q and to the published gyro variance, and in the run summary."""
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.measurements import MarkerFrame
from fiducial_ins_ros.offline import RunSummary
from fiducial_ins_ros.pipeline import Pipeline
from fiducial_ins_ros.sim.scenario import ScenarioConfig, simulate
from fiducial_ins_ros.vision.markers import MarkerMap


def test_the_adapted_factor_is_reported_and_applied():
    run = simulate(ScenarioConfig(trajectory="figure8", duration=8.0, seed=2, profile="realistic"))
    cfg = replace(run.estimator, adapt_process_noise=True,
                  gyro_noise_density=0.1 * run.estimator.gyro_noise_density,
                  accel_noise_density=0.1 * run.estimator.accel_noise_density)
    pipe = Pipeline(cfg, MarkerMap.grid())
    gyro_var = []
    for item in run.events():
        if isinstance(item, MarkerFrame):
            pipe.add_frame(item)
            continue
        out = pipe.add_imu(item)
        if out is not None:          # the odometry's gyro variance: the adapted one
            q = pipe.fusion.ekf.process_noise_scale
            gyro_var.append((out.gyro_var, cfg.gyro_noise_density ** 2 * q / pipe._last_dt))
    _, _, values = pipe.status()
    scale = values["adapt.noise_density_scale"]
    assert scale > 1.5 and values["adapt.updates"] > 0       # 10x too quiet: up it goes
    assert np.isfinite(values["adapt.window_ratio"])
    assert pipe.fusion.ekf.process_noise_scale == pytest.approx(scale ** 2, rel=1e-12)
    assert np.allclose(*zip(*gyro_var), rtol=1e-12)
    # off (the default): nothing reported
    assert "adapt.noise_density_scale" not in Pipeline(run.estimator, MarkerMap.grid()).status()[2]
    text = RunSummary(noise_density_scale=scale).text()
    assert f"noise densities x {scale:.3g}" in text
    assert "process-noise adaptation" not in RunSummary().text()
