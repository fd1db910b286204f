"""Parameters at runtime (issue 14 part 5), in-process with rclpy: the live ones are validated
with the start-up tables and applied to the running pipeline (the EKF then behaves exactly as
one built with the new values); the others are read-only, with the reason in their description.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from fiducial_ins_ros.core.ekf import Ekf
from fiducial_ins_ros.core.measurements import ImuSample
from fiducial_ins_ros.pipeline import PipelineConfig
from fiducial_ins_ros.ros.node_params import ALL_ESTIMATOR_NODE_PARAMS, LIVE_PARAMS

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def node(domain_id):
    import rclpy
    from rclpy.parameter import Parameter

    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    rclpy.init()
    n = EstimatorNode(parameter_overrides=[Parameter("warm_up", value=False)])
    try:
        yield n
    finally:
        n.stop()
        n.destroy_node()
        rclpy.try_shutdown()


def _set(node, **values):
    from rclpy.parameter import Parameter

    params = [Parameter(k.replace("__", "."), value=v) for k, v in values.items()]
    return node.set_parameters(params)


def _predicted_P(ekf: Ekf) -> np.ndarray:
    x0 = np.zeros(15)
    x0[2] = 1.0
    ekf.initialize(10.0, x0, np.eye(15) * 1e-4,
                   ImuSample(10.0, np.array([0.1, 0.0, 9.8]), np.array([0.0, 0.01, 0.02])))
    for k in range(1, 5):
        ekf.predict(ImuSample(10.0 + 0.005 * k, np.array([0.1, 0.0, 9.8]),
                              np.array([0.0, 0.01, 0.02])))
    return ekf.P


def test_the_live_set_is_declared_settable_and_the_rest_read_only(node):
    names = {s.name for s in ALL_ESTIMATOR_NODE_PARAMS}
    assert LIVE_PARAMS <= names
    for name in names:
        d = node.describe_parameter(name)
        assert d.read_only == (name not in LIVE_PARAMS), name
        assert ("read-only: fixed at start-up" in d.description) == d.read_only, d.description
    (r,) = _set(node, frames__world="odom")
    assert not r.successful and "read-only" in r.reason
    assert node.get_parameter("frames.world").value == "map"


def test_noise_and_gate_changes_reach_the_running_filter(node):
    before = node.pipe.fusion.ekf
    old_cfg = node.pipe.config
    (r1, r2) = _set(node, imu__accel_noise_density=4e-3, gate__probability=0.99)
    assert r1.successful and r2.successful, (r1.reason, r2.reason)
    pipe = node.pipe
    assert pipe.fusion.ekf is before                     # the same filter, its state kept
    assert pipe.config.accel_noise_density == 4e-3 and pipe.config.gate_probability == 0.99
    assert pipe.fusion.config is pipe.config and pipe.fusion.ekf.config is pipe.config
    expected = PipelineConfig.from_params(node.values).estimator
    assert node.values["imu.accel_noise_density"] == 4e-3
    # the running filter now predicts exactly as a fresh one with the new values, not the old
    P_live = _predicted_P(pipe.fusion.ekf)
    np.testing.assert_array_equal(P_live, _predicted_P(Ekf(expected)))
    assert not np.allclose(P_live, _predicted_P(Ekf(old_cfg)))
    assert pipe.fusion.ekf.config.gate_nis == pytest.approx(11.3448667, rel=1e-6)


def test_bad_values_are_rejected_with_the_reason_and_change_nothing(node):
    (r,) = _set(node, gate__probability=1.5)
    assert not r.successful and "gate.probability" in r.reason
    (r,) = _set(node, imu__gyro_noise_density="loud")
    assert not r.successful
    (r,) = _set(node, diagnostics__warn_after=5.0)          # > diagnostics.error_after (2 s)
    assert not r.successful and "diagnostics.error_after" in r.reason
    assert node.get_parameter("gate.probability").value == 0.999
    assert node.pipe.config.gate_probability == 0.999 and node.values["gate.probability"] == 0.999


def test_vision_diagnostics_and_path_changes_are_applied(node):
    pid = node._detector.pid
    results = _set(node, vision__max_range=5.0, diagnostics__warn_after=0.25,
                   diagnostics__error_after=1.0, path__max_length=10, path__period=0.5)
    assert all(r.successful for r in results), [r.reason for r in results]
    assert node.pipe.settings.measurement.max_range_m == 5.0
    t_end = time.monotonic() + 60.0            # the result thread restarts the worker
    while node._detector.pid == pid and time.monotonic() < t_end:
        time.sleep(0.05)
    assert node._detector.pid != pid and node._detector.config.max_range_m == 5.0
    assert node._detector.alive()
    assert node.pipe.settings.warn_after_s == 0.25 and node.pipe.settings.error_after_s == 1.0
    assert node._path.maxlen == 10 and node._path_period_ns == 500_000_000
