"""camera.time_offset: a camera stamped late costs accuracy; the right offset undoes it exactly."""
from dataclasses import replace

import numpy as np
import pytest

from fiducial_ins_ros.core.config import ConfigError, EstimatorConfig
from fiducial_ins_ros.core.fusion import FusionEstimator
from fiducial_ins_ros.sim.profiles import matched_config
from fiducial_ins_ros.sim.scenario import ScenarioConfig, run_filter, simulate


def pos_rmse(rec):
    return float(np.sqrt(np.mean(np.sum(rec.error[:, 0:3] ** 2, axis=1))))


def _run(run):
    """The filter's real-time outputs and, per applied image, its stamp and the markers' NIS."""
    est = FusionEstimator(run.estimator)
    nis = []
    est.on_frame_update = lambda fu: nis.append((fu.t, [r.nis for r in fu.results]))
    return run_filter(run, est), nis


def test_a_late_camera_costs_accuracy_and_the_offset_parameter_restores_it():
    base = ScenarioConfig(trajectory="figure8", duration=12.0, seed=4, estimator=matched_config())
    delay = 0.02
    late = simulate(replace(base, camera_delay=delay))
    on_time = simulate(base)
    assert np.allclose([f.t for f in late.frames], [f.t + delay for f in on_time.frames])
    rec0, nis0 = _run(on_time)
    rec_late, _ = _run(late)
    rec_fixed, nis_fixed = _run(replace(late, estimator=replace(late.estimator,
                                                                camera_time_offset=-delay)))
    # with the offset every update is the on-time one: same stamps, same NIS, marker by marker
    assert len(nis_fixed) == len(nis0)
    for (t0, a), (t1, b) in zip(nis0, nis_fixed):
        assert t1 == pytest.approx(t0, abs=1e-9) and np.allclose(a, b, rtol=1e-8, atol=1e-9)
    # the real-time outputs still wait 20 ms for each image (the replay fixes the past only),
    # so they are a little worse than on time; without the offset they are centimetres off
    assert pos_rmse(rec_late) > 10e-3 and pos_rmse(rec_late) > 4 * pos_rmse(rec_fixed)
    assert pos_rmse(rec_fixed) < 2 * pos_rmse(rec0)


def test_time_offset_is_a_validated_parameter():
    assert EstimatorConfig.default().camera_time_offset == 0.0
    assert EstimatorConfig.from_params({"camera.time_offset": -0.02}).camera_time_offset == -0.02
    with pytest.raises(ConfigError, match="camera.time_offset"):
        EstimatorConfig.from_params({"camera.time_offset": 2.0})
