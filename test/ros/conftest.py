"""Fixtures for tests that start nodes (helpers in ros_test_helpers.py)."""
from __future__ import annotations

import os

import pytest

from ros_test_helpers import Probe, next_domain_id


@pytest.fixture
def domain_id() -> int:
    """A fresh domain id for this test; also set in this process for in-process nodes."""
    d = next_domain_id()
    old = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(d)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield d
    if old is not None:
        os.environ["ROS_DOMAIN_ID"] = old


@pytest.fixture
def rclpy_context(domain_id):
    """An initialised rclpy context in the test's domain, for in-process nodes."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def probe(domain_id):
    """An in-process node in the test's domain recording odometry, truth, diagnostics, /clock."""
    p = Probe()
    yield p
    p.close()
