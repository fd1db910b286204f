"""Project-wide test set-up.

DDS must never leave this machine: every test process (and every node a test starts, which
inherits this environment) uses localhost-only discovery and a domain id of its own.
"""
from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two pytest-xdist workers: each gets a domain of its own for whatever it
    # starts without the domain_id fixture, inside its own share of ids (test/ros/ros_test_helpers)
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "ros"))
    from ros_test_helpers import worker_domain_range

    _ids = worker_domain_range()
    os.environ["ROS_DOMAIN_ID"] = str(_ids[os.getpid() % len(_ids)])
else:
    os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 80))
