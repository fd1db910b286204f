"""The params reader (core.config.read_yaml_file / load_yaml) types every value as ROS 2's own
params parser (rcl_yaml_param_parser) does: checked against rcl itself, through a node that
declares whatever a params file holds (issue 14 part 5: ``4e-3`` was rejected)."""
from __future__ import annotations

import math

import pytest

from fiducial_ins_ros.core.config import EstimatorConfig, load_yaml, read_yaml_file, ros_scalar

FORMS = ["4e-3", "1e5", ".5", "+1.0", "-2.5", "5.", "1.5e+3", "1E-2", "0.0", "7", "+7", "-5",
         "0", "017", "0x1F", "-0x10", "9223372036854775807", "9223372036854775808", "1e999",
         "1_000", "inf", "-Infinity", "nan", ".inf", "-.Inf", ".NaN", "0x1p3", "true", "False",
         "yes", "Off", "y", "N", "abc", "2026-12-17", "1e", ".", "'4e-3'", '"true"']


def _rcl_values(path) -> dict:
    import rclpy
    from rclpy.parameter import Parameter

    ctx = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=ctx)
    try:
        node = rclpy.create_node("forms", context=ctx, start_parameter_services=False,
                                 automatically_declare_parameters_from_overrides=True)
        try:
            out = {}
            for name, p in node._parameters.items():
                if name.startswith("v") and p.type_ != Parameter.Type.NOT_SET:
                    out[name] = p.value
            return out
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


def test_every_form_is_typed_as_rcl_types_it(tmp_path, domain_id):
    f = tmp_path / "forms.yaml"
    f.write_text("forms:\n  ros__parameters:\n" +
                 "".join(f"    v{i}: {text}\n" for i, text in enumerate(FORMS)))
    ours = load_yaml(f)
    theirs = _rcl_values(f)
    assert set(theirs) == set(ours) == {f"v{i}" for i in range(len(FORMS))}
    wrong = {FORMS[int(k[1:])]: (ours[k], theirs[k]) for k in ours if not _same(ours[k], theirs[k])}
    assert not wrong, wrong


def test_the_config_accepts_what_ros_accepts(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("fiducial_ins:\n  ros__parameters:\n    imu:\n      gyro_noise_density: 4e-4\n"
                 "      accel_noise_density: .002\n    gate:\n      probability: +0.99\n")
    c = EstimatorConfig.from_params(load_yaml(f))
    assert c.gyro_noise_density == 4e-4 and c.accel_noise_density == 0.002
    assert c.gate_probability == 0.99


def test_keys_stay_strings_and_marker_ids_stay_numbers(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("y: 1\nno: 2\nmarkers:\n  17: {position: [1e-1, 2, .3]}\nbase: &b {a: 1}\n"
                 "merged: {<<: *b, c: 2}\n")
    data = read_yaml_file(f, "test file")
    assert data["y"] == 1 and data["no"] == 2
    assert data["markers"][17]["position"] == [0.1, 2, 0.3]
    assert data["merged"] == {"a": 1, "c": 2}


@pytest.mark.parametrize("text, value", [("4e-3", 4e-3), ("1_000", "1_000"), ("017", 15),
                                         ("1e-400", "1e-400"), ("0e5", 0.0), ("Y", True)])
def test_ros_scalar(text, value):
    assert _same(ros_scalar(text), value)
