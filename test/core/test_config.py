"""Configuration: one typed object, validated with errors that name the key."""
from pathlib import Path

import numpy as np
import pytest

from fiducial_ins_ros.core.config import ESTIMATOR_PARAMS, EstimatorConfig, load_yaml
from fiducial_ins_ros.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def test_defaults_file_documents_every_core_key_with_its_default():
    values = load_yaml(ROOT / "config" / "estimator.yaml")
    text = (ROOT / "config" / "estimator.yaml").read_text()
    for spec in ESTIMATOR_PARAMS:
        assert spec.name in values, f"{spec.name} missing from config/estimator.yaml"
        default = spec.validate(spec.default)
        assert spec.validate(values[spec.name]) == default, spec.name
        leaf = spec.name.split(".")[-1]
        # the key is preceded by a comment line
        lines = text.splitlines()
        idx = next(i for i, l in enumerate(lines) if l.strip().startswith(leaf + ":"))
        assert lines[idx - 1].strip().startswith("#"), f"{spec.name} has no comment"
    core = {s.name for s in ESTIMATOR_PARAMS}        # the node's own keys are checked in test/ros
    EstimatorConfig.from_params({k: v for k, v in values.items() if k in core})


def test_default_mounting_looks_down():
    cfg = EstimatorConfig.default()
    np.testing.assert_allclose(cfg.D_CB, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(cfg.D_BI, np.eye(3))


@pytest.mark.parametrize("key,value,words", [
    ("imu.gyro_noise_density", -1.0, ["imu.gyro_noise_density", ">="]),
    ("imu.gyro_noise_density", "x", ["imu.gyro_noise_density", "number"]),
    ("gate.probability", 1.5, ["gate.probability", "<="]),
    ("update.mode", "batch", ["update.mode", "stacked"]),
    ("camera.position_in_body", [0, 0], ["camera.position_in_body", "3 elements"]),
    ("imu.orientation_in_body_xyzw", [0, 0, 0, 0], ["imu.orientation_in_body_xyzw", "zero"]),
    ("imu.gyro_nosie_density", 1e-4, ["unknown", "imu.gyro_nosie_density"]),
    ("update.max_iterations", 2.5, ["update.max_iterations", "whole"]),
])
def test_invalid_values_name_the_key_and_the_reason(key, value, words):
    with pytest.raises(ConfigError) as e:
        EstimatorConfig.from_params({key: value})
    for w in words:
        assert w in str(e.value)


def test_nested_and_ros_wrapped_dicts_are_accepted():
    cfg = EstimatorConfig.from_params({"imu": {"gyro_noise_density": 2e-4}})
    assert cfg.gyro_noise_density == 2e-4
    from fiducial_ins_ros.core.config import flatten
    assert flatten({"node": {"ros__parameters": {"a": {"b": 1}}}}) == {"a.b": 1}


def test_malformed_yaml_file_is_a_config_error(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("imu: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_yaml(tmp_path / "missing.yaml")


@pytest.mark.parametrize("p", [0.5, 0.9, 0.95, 0.99, 0.999, 0.9999, 1 - 1e-6, 1 - 1e-9,
                               1 - 1e-12])
def test_chi2_quantile_for_three_dof_is_scipys(p):
    from scipy.stats import chi2

    from fiducial_ins_ros.core.config import chi2_quantile

    assert chi2_quantile(p, 3) == pytest.approx(chi2.ppf(p, 3), rel=1e-14)


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 8, 16, 24])
@pytest.mark.parametrize("p", [0.01, 0.5, 0.95, 0.999, 1 - 1e-9])
def test_chi2_quantile_for_any_dof_is_scipys(p, dof):
    from scipy.stats import chi2

    from fiducial_ins_ros.core.config import chi2_quantile

    assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-13)
    with pytest.raises(ValueError, match="dof must be"):
        chi2_quantile(p, 0)


def test_chi2_quantile_rejects_p_outside_0_1():
    from fiducial_ins_ros.core.config import chi2_quantile

    for p in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="must be in"):
            chi2_quantile(p, 3)


def test_the_filter_does_not_import_scipy_stats_at_start():
    """scipy.stats costs about 0.4 s of every start (node, CLI); the gate needs one quantile."""
    import subprocess
    import sys

    code = ("import sys, fiducial_ins_ros.pipeline, fiducial_ins_ros.offline; "
            "print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_typed_defaults_are_the_tables():
    """EstimatorConfig's and RecoverySettings' own defaults (a bare ``EstimatorConfig(...)`` or
    ``RecoverySettings()``) are those of ESTIMATOR_PARAMS, so the two cannot drift apart."""
    from dataclasses import fields

    from fiducial_ins_ros.core.config import RecoverySettings

    built = EstimatorConfig.default()
    assert RecoverySettings() == built.recovery
    for f in fields(EstimatorConfig):
        if f.name in ("history_s", "history_extra_samples", "init_min_markers",
                      "init_single_marker", "still_window_s", "still_gyro_std",
                      "still_accel_std", "still_max_age_s", "still_at_start_s", "up_window_s",
                      "start_accel_allowance", "max_backward_jump_s", "max_imu_gap_s",
                      "adapt_min_frames", "adapt_settle"):
            assert f.default == getattr(built, f.name), f.name
