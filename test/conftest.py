"""Project-wide test set-up.

DDS must never leave this machine: every test process (and every node a test starts, which
inherits this environment) uses localhost-only discovery and a domain id of its own.
"""
from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 80))
