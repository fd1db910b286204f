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


#: The files that take longest, slowest first (seconds of one xdist worker, `pytest --durations`,
#: 2026-12-21, session 8, quiet machine). `make test` hands whole files to two workers in
#: collection order (--dist loadfile --no-loadscope-reorder): long files first, so that both
#: workers end together; xdist's own order (by number of tests) handed test_first_run.py (one
#: test, most of a minute) out last, to run alone at the end.
SLOW_FILES_FIRST = (
    "test/ros/test_end_to_end.py",                # 89
    "test/ros/test_first_run.py",                 # 51
    "test/sim/test_adaptation_statistics.py",     # 43
    "test/sim/test_consistency.py",               # 36
    "test/vision/test_detector.py",               # 27
    "test/eval/test_tune.py",                     # 26
    "test/sim/test_render.py",                    # 19
    "test/sim/test_full_chain.py",                # 18
    "test/test_pipeline.py",                      # 16
    "test/ros/test_detect_worker.py",             # 12
    "test/test_pipeline_records.py",              # 11
    "test/ros/test_colcon_build.py",              # 10
    "test/ros/test_sim_node.py",                  # 8
    "test/vision/test_batch.py",                  # 7
    "test/eval/test_cli_eval.py",                 # 6
)


def pytest_collection_modifyitems(session, config, items):
    """Slow files first (:data:`SLOW_FILES_FIRST`), the rest in their order (a stable sort)."""
    rank = {f: i for i, f in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))
