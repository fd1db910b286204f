"""The filter core imports numpy/scipy only: it must import and run with rclpy and cv2 blocked."""
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_core_imports_with_rclpy_and_cv2_blocked():
    code = textwrap.dedent("""
        import importlib.abc, sys
        BLOCKED = ("rclpy", "cv2", "sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs")
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import pkgutil, importlib
        import fiducial_ins_ros.core as core
        for m in pkgutil.iter_modules(core.__path__):
            importlib.import_module("fiducial_ins_ros.core." + m.name)
        from fiducial_ins_ros.core.fusion import FusionEstimator
        import numpy as np
        from fiducial_ins_ros.core.measurements import ImuSample
        est = FusionEstimator()
        est.start(0.0, np.zeros(15), est.config.initial_covariance())
        est.add_imu(ImuSample(0.0, np.zeros(3), np.zeros(3)))
        out = est.add_imu(ImuSample(0.01, np.array([0, 0, 9.8]), np.zeros(3)))
        assert out is not None
        assert not [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        print("core ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "core ok" in r.stdout
