"""The metrics and the report's maths import numpy/scipy only: no rclpy, cv2, message types or
matplotlib (the report imports matplotlib lazily, when it draws)."""
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_metrics_and_report_import_without_ros_cv2_matplotlib():
    code = textwrap.dedent("""
        import importlib.abc, sys
        BLOCKED = ("rclpy", "cv2", "sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs",
                   "matplotlib", "evo")
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        from fiducial_ins_ros.eval import metrics, report
        gt = metrics.PoseTrajectory.from_euler(np.arange(50) * 0.1, np.zeros((50, 3)),
                                               np.zeros((50, 3)))
        est = metrics.PoseTrajectory(gt.t, gt.r_G + 0.01, gt.quat_xyzw)
        ev = report.evaluate(est, gt)
        assert abs(ev.metrics.ate - 0.01 * 3 ** 0.5) < 1e-12
        assert "ATE" in report.metrics_table(ev)
        print("eval ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "eval ok" in r.stdout
