"""Helpers for tests that start nodes: a domain id of its own per test, localhost discovery.

Ids come from a per-session random base plus a counter, within 10..89 (above ~101 Fast DDS ports
reach the ephemeral range). Subprocess environments are set explicitly, never inherited by chance.
"""
from __future__ import annotations

import itertools
import os
import random
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_BASE = random.Random(os.getpid() ^ int.from_bytes(os.urandom(4), "little")).randrange(80)
_COUNTER = itertools.count()


def next_domain_id() -> int:
    return 10 + (_BASE + next(_COUNTER) * 7) % 80


def node_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def start_node(module: str, args: list[str], domain: int, log: Path) -> subprocess.Popen:
    """``python -m module --ros-args ...`` in its own process group, output to ``log``."""
    f = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args", *args], env=node_env(domain),
                            stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(p: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT, then SIGKILL after ``timeout``; returns the exit status."""
    import signal

    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(5)
    return p.returncode
