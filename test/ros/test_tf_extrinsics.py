"""Extrinsics from TF (issue 14 part 2): the TransformStamped -> mounting parameters conversion
(pure, in conversions.py), and the node's ``extrinsics_from_tf`` with and without tf2_ros.

tf2_ros is not installable here (not on PyPI) and neither is tf2_msgs (so /tf_static cannot be
read without tf2_ros). The node's tf2_ros path is run against a small test double of tf2_ros's
Buffer / TransformListener (lookup_transform answering from a table), which checks what the node
asks for and what it does with the answers; without tf2_ros the node falls back and says so.
"""
from __future__ import annotations

import math
import sys
import types

import numpy as np
import pytest

from fiducial_ins_ros.core.config import EstimatorConfig
from fiducial_ins_ros.core.rotations import matrix_from_quat
from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.ros.conversions import (extrinsics_params, transform_stamped,
                                              transform_to_mounting)

from ros_test_helpers import start_node, stop_node, wait_for_log


def _tf(parent, child, q, t=(0.0, 0.0, 0.0)):
    return transform_stamped(0, t, q, parent, child)


def test_transform_to_mounting_normalises_and_checks_frames():
    q, pos = transform_to_mounting(_tf("base_link", "cam", [0.0, 0.0, 0.0, 2.0], (0.1, 0, -0.2)),
                                   "base_link", "cam")
    assert q == [0.0, 0.0, 0.0, 1.0] and pos == [0.1, 0.0, -0.2]
    assert transform_to_mounting(_tf("/base_link", "cam", [0, 0, 0, 1]), "base_link", "cam")
    with pytest.raises(ConfigError, match="expected base_link -> cam"):
        transform_to_mounting(_tf("cam", "base_link", [0, 0, 0, 1]), "base_link", "cam")
    with pytest.raises(ConfigError, match="not finite"):
        transform_to_mounting(_tf("base_link", "cam", [0, 0, 0, 1], (math.nan, 0, 0)),
                              "base_link", "cam")
    with pytest.raises(ConfigError, match="zero quaternion"):
        transform_to_mounting(_tf("base_link", "cam", [0, 0, 0, 0]), "base_link", "cam")


def test_extrinsics_params_give_the_seeds_D_CB_and_r_B_CB():
    """TF body -> camera_optical rotates camera vectors into body axes: D^{C/B} of seed (9) is
    its transpose, r_B^{C/B} its translation; body -> imu gives D_BI itself."""
    # the default downward camera: camera x = body x, camera z = -body z
    p = extrinsics_params(None, _tf("base_link", "camera_optical_frame", [1.0, 0, 0, 0]),
                          "base_link", "imu_link", "camera_optical_frame")
    assert set(p) == {"camera.orientation_in_body_xyzw", "camera.position_in_body"}
    np.testing.assert_allclose(EstimatorConfig.from_params(p).D_CB,
                               EstimatorConfig.default().D_CB, atol=1e-15)
    # a tilted camera 5 cm ahead, an IMU turned 90 deg about z
    s = math.sqrt(0.5)
    q_cam = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    p = extrinsics_params(_tf("base_link", "imu_link", [0, 0, s, s], (0.3, 0, 0)),
                          _tf("base_link", "camera_optical_frame", q_cam, (0.05, 0, -0.1)),
                          "base_link", "imu_link", "camera_optical_frame")
    c = EstimatorConfig.from_params(p)
    R_BC = matrix_from_quat(q_cam)
    v_C = np.array([0.3, -0.2, 1.0])
    np.testing.assert_allclose(c.D_CB @ (R_BC @ v_C), v_C, atol=1e-12)
    np.testing.assert_allclose(c.r_B_CB, [0.05, 0.0, -0.1])
    np.testing.assert_allclose(c.D_BI @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)  # IMU x = body y
    assert "imu.position_in_body" not in p          # the model has the IMU at the body origin


def test_without_tf2_ros_the_node_uses_the_parameters_and_says_so(tmp_path, domain_id):
    pytest.importorskip("rclpy")
    if "tf2_ros" in sys.modules or _importable("tf2_ros"):
        pytest.skip("tf2_ros is importable here")
    log = tmp_path / "est.log"
    est = start_node("fiducial_ins_ros.ros.estimator_node",
                     ["-p", "extrinsics_from_tf:=true", "-p", "warm_up:=false"], domain_id, log)
    try:
        wait_for_log(log, "ready; waiting for data", timeout=120.0)
    finally:
        code = stop_node(est)
    text = log.read_text()
    assert code == 0, text[-2000:]
    assert "tf2_ros is not importable here, so /tf_static cannot be read; the IMU and camera " \
           "mountings come from the parameters" in text


def _importable(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


class _TransformException(Exception):
    pass


def _tf2_double(table: dict, asked: list, listeners: list) -> types.ModuleType:
    """The part of tf2_ros's API the node uses, answering lookup_transform from ``table``."""
    mod = types.ModuleType("tf2_ros")

    class Buffer:
        def lookup_transform(self, target, source, time, timeout=None):
            asked.append((target, source, timeout.nanoseconds))
            if (target, source) not in table:
                raise _TransformException(f'"{source}" passed to lookupTransform does not exist')
            return table[(target, source)]

    class TransformListener:
        def __init__(self, buffer, node, spin_thread=False):
            assert isinstance(buffer, Buffer) and spin_thread
            self.registered = True
            listeners.append(self)

        def unregister(self):
            self.registered = False

    mod.Buffer, mod.TransformListener, mod.TransformException = \
        Buffer, TransformListener, _TransformException
    return mod


def test_with_tf2_ros_the_node_takes_what_tf_has_and_falls_back_for_the_rest(domain_id,
                                                                            monkeypatch):
    import rclpy
    from rclpy.parameter import Parameter

    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    q_cam = [0.9, 0.1, -0.3, 0.2]
    table = {("base", "cam_opt"): _tf("base", "cam_opt", q_cam, (0.05, 0.0, -0.1))}
    asked, listeners = [], []
    monkeypatch.setitem(sys.modules, "tf2_ros", _tf2_double(table, asked, listeners))
    rclpy.init()
    try:
        node = EstimatorNode(parameter_overrides=[
            Parameter("warm_up", value=False), Parameter("publish_tf", value=False),
            Parameter("extrinsics_from_tf", value=True), Parameter("frames.body", value="base"),
            Parameter("frames.camera", value="cam_opt"), Parameter("frames.imu", value="imu"),
            Parameter("extrinsics_tf_timeout", value=0.5),
            Parameter("imu.orientation_in_body_xyzw", value=[0.0, 0.0, 1.0, 0.0])])
        try:
            c = node.pipe.config
            np.testing.assert_allclose(c.D_CB, matrix_from_quat(q_cam).T, atol=1e-12)
            np.testing.assert_allclose(c.r_B_CB, [0.05, 0.0, -0.1])
            # no body -> imu transform: the parameter's mounting (180 deg about z) stays
            np.testing.assert_allclose(c.D_BI, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
            assert node.values["camera.position_in_body"] == [0.05, 0.0, -0.1]
        finally:
            node.stop()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    assert sorted(asked) == [("base", "cam_opt", 500_000_000), ("base", "imu", 500_000_000)]
    assert len(listeners) == 1 and not listeners[0].registered
