"""config/estimator.yaml against the declared specs; declaration, validation and the node's exit
status for a bad configuration."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fiducial_ins_ros.core.config import flatten, validate_params
from fiducial_ins_ros.errors import ConfigError
from fiducial_ins_ros.ros.node_params import ALL_ESTIMATOR_NODE_PARAMS, NODE_PARAMS, SIM_PARAMS

from ros_test_helpers import REPO, node_env

YAML_PATH = REPO / "config" / "estimator.yaml"


def test_yaml_keys_are_exactly_the_declared_specs():
    data = yaml.safe_load(YAML_PATH.read_text())
    assert list(data) == ["fiducial_ins"] and list(data["fiducial_ins"]) == ["ros__parameters"]
    keys = flatten(data)
    declared = {s.name for s in ALL_ESTIMATOR_NODE_PARAMS}
    assert set(keys) == declared, (set(keys) ^ declared)
    validate_params(keys, ALL_ESTIMATOR_NODE_PARAMS)      # every value is valid


def test_every_yaml_key_has_a_comment_with_default_and_unit():
    """(The core's keys carry their units in their own words; the node's as [unit].)"""
    lines = YAML_PATH.read_text().splitlines()
    specs = {s.name.rsplit(".", 1)[-1]: s for s in ALL_ESTIMATOR_NODE_PARAMS}
    n_keys = 0
    for i, line in enumerate(lines):
        m = re.match(r"^\s+([a-z_]+): .+$", line)
        if not m or line.strip().startswith("#"):
            continue
        n_keys += 1
        comment = []
        j = i - 1
        while j >= 0 and lines[j].strip().startswith("#"):
            comment.insert(0, lines[j].strip("# "))
            j -= 1
        text = " ".join(comment)
        assert "Default" in text, f"key {m.group(1)} (line {i + 1}) has no comment with its default"
        spec = specs[m.group(1)]
        if spec.unit and spec.name in {s.name for s in NODE_PARAMS}:
            assert f"[{spec.unit}]" in text, f"key {m.group(1)} lacks its unit"
    assert n_keys == len(ALL_ESTIMATOR_NODE_PARAMS)


def test_every_node_parameter_is_used_somewhere():
    """No declared-but-unused parameter: each node key is read outside its declaration."""
    code = "".join(p.read_text() for p in (REPO / "fiducial_ins_ros").rglob("*.py")
                   if p.name != "node_params.py")
    for spec in NODE_PARAMS + SIM_PARAMS:
        assert f'"{spec.name}"' in code, f"parameter {spec.name} is declared but never read"


def test_node_declares_descriptors_with_ranges(rclpy_context):
    from rclpy.parameter import Parameter

    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    node = EstimatorNode(context=rclpy_context,
                         parameter_overrides=[Parameter("frames.world", value="odom")])
    try:
        assert node.values["frames.world"] == "odom"
        d = node.describe_parameter("imu.gyro_noise_density")
        assert "seed 3" in d.description and "[rad/s/sqrt(Hz)]" in d.description
        assert d.floating_point_range[0].from_value == pytest.approx(1e-7)
        assert not d.read_only and "settable at runtime" in d.description   # LIVE_PARAMS
        d = node.describe_parameter("image.queue_size")
        assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 100)
        assert d.read_only and "read-only: fixed at start-up" in d.description
    finally:
        node.stop()
        node.destroy_node()


@pytest.mark.parametrize("name, value, match", [
    ("imu.gyro_noise_density", -1.0, "imu.gyro_noise_density"),
    ("image.queue_size", 0, "image.queue_size"),
    ("update.mode", "batch", "update.mode"),
    ("frames.world", 3, "frames.world"),
])
def test_invalid_values_name_the_key(rclpy_context, name, value, match):
    from rclpy.parameter import Parameter

    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    with pytest.raises(ConfigError, match=re.escape(match)):
        EstimatorNode(context=rclpy_context, parameter_overrides=[Parameter(name, value=value)])


def _run_node(tmp_path: Path, domain_id: int, params_text: str) -> subprocess.CompletedProcess:
    params = tmp_path / "p.yaml"
    params.write_text(params_text)
    return subprocess.run([sys.executable, "-m", "fiducial_ins_ros.ros.estimator_node",
                           "--ros-args", "--params-file", str(params)],
                          env=node_env(domain_id), capture_output=True, text=True, timeout=60)


def test_node_exits_nonzero_on_unknown_key(tmp_path, domain_id):
    r = _run_node(tmp_path, domain_id,
                  "fiducial_ins:\n  ros__parameters:\n    imu:\n      gyro_noise_densty: 0.1\n")
    assert r.returncode == 2, r.stderr
    assert "imu.gyro_noise_densty" in r.stderr and "unknown parameter" in r.stderr


def test_node_exits_nonzero_on_bad_marker_map(tmp_path, domain_id):
    bad = tmp_path / "map.yaml"
    bad.write_text("dictionary: DICT_APRILTAG_36h11\nmarkers:\n  3: {position: [0, 0]}\n")
    r = _run_node(tmp_path, domain_id,
                  f"fiducial_ins:\n  ros__parameters:\n    marker_map: {bad}\n")
    assert r.returncode == 2, r.stderr
    assert "marker 3" in r.stderr and "position" in r.stderr


def test_node_exits_nonzero_on_wrong_type(tmp_path, domain_id):
    r = _run_node(tmp_path, domain_id,
                  "fiducial_ins:\n  ros__parameters:\n    diagnostics:\n      warn_after: fast\n")
    assert r.returncode == 2, r.stderr
    assert "diagnostics.warn_after" in r.stderr


@pytest.mark.parametrize("text, match", [
    ("fiducial_ins:\n  ros__parameters:\n    imu: [unclosed\n", "is not valid YAML"),
    (None, "cannot read parameters file"),
])
def test_node_exits_nonzero_on_a_params_file_it_cannot_parse(tmp_path, domain_id, text, match):
    """Malformed YAML or a missing file: named, with the line, without a traceback (rcl alone
    would raise a bare RCLError out of rclpy.init)."""
    params = tmp_path / "p.yaml"
    if text is not None:
        params.write_text(text)
    r = subprocess.run([sys.executable, "-m", "fiducial_ins_ros.ros.estimator_node",
                        "--ros-args", "--params-file", str(params)],
                       env=node_env(domain_id), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert match in r.stderr and str(params) in r.stderr and "Traceback" not in r.stderr
    if text is not None:
        assert "line 3" in r.stderr
