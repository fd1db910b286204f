"""``colcon build`` of a copy of the package yields the three executables, and they start.

Runs the venv's colcon (colcon-common-extensions, ament_package) on the tracked files copied into
a fresh workspace; about 10 s.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_test_helpers import REPO, node_env

COLCON = Path(sys.executable).parent / "colcon"


@pytest.mark.skipif(not COLCON.exists(), reason="colcon is not installed in this Python environment")
@pytest.mark.timeout(480)
def test_colcon_build_gives_executables_that_start(tmp_path, domain_id):
    src = tmp_path / "ws" / "src" / "fiducial_ins_ros"
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                           check=True).stdout.split()
    for f in files:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    env = node_env(domain_id)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env["PATH"]
    env.pop("PYTHONPATH", None)              # the build must not see the source tree
    r = subprocess.run([str(COLCON), "build"], cwd=tmp_path / "ws", env=env, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    prefix = tmp_path / "ws" / "install" / "fiducial_ins_ros"
    bindir = prefix / "lib" / "fiducial_ins_ros"
    assert {p.name for p in bindir.iterdir()} >= {"estimator_node", "sim_node", "fiducial_ins"}
    share = prefix / "share" / "fiducial_ins_ros"
    assert {p.name for p in (share / "launch").iterdir()} >= {
        "estimator.launch.py", "demo.launch.py", "replay.launch.py"}
    assert (share / "config" / "fiducial_ins.rviz").is_file()
    site = next(prefix.glob("lib/python*/site-packages"))
    env["PYTHONPATH"] = str(site)            # what sourcing install/setup.bash would add
    # the fresh install has no numba cache: compiling it would take this start-up test 20 s
    # on a quiet machine and minutes on a busy one (test_first_run.py covers the compiling);
    # with the JIT off the same steps run as Python
    env["NUMBA_DISABLE_JIT"] = "1"
    r = subprocess.run([str(bindir / "fiducial_ins"), "--help"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "simulate" in r.stdout
    for exe, ready in (("estimator_node", "waiting for data"), ("sim_node", "configuration:")):
        log = tmp_path / f"{exe}.log"
        with open(log, "wb") as f:
            # warm_up:=false: uncompiled, the warm-up would take a while (see NUMBA_DISABLE_JIT)
            p = subprocess.Popen([str(bindir / exe), "--ros-args", "-p", "use_sim_time:=true",
                                  "-p", "warm_up:=false"]
                                 if exe == "estimator_node" else
                                 [str(bindir / exe), "--ros-args", "-p", "duration:=0.5"],
                                 env=env, stdout=f, stderr=subprocess.STDOUT)
        try:
            t_end = time.monotonic() + 180          # generous: a busy machine is slow
            while ready not in log.read_text() and p.poll() is None and time.monotonic() < t_end:
                time.sleep(0.1)
            assert ready in log.read_text(), log.read_text()[-2000:]
            if exe == "sim_node":
                assert p.wait(30) == 0, log.read_text()[-2000:]
                assert "done:" in log.read_text()
        finally:
            if p.poll() is None:
                p.send_signal(2)
                p.wait(10)
        assert p.returncode == 0, log.read_text()[-2000:]
