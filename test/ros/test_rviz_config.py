"""config/fiducial_ins.rviz (issue 14 part 7): valid YAML in RViz2's layout, and every topic it
shows is one the nodes publish, with the message type its display expects."""
from __future__ import annotations

import re

import yaml

from ros_test_helpers import REPO

DISPLAY_TYPES = {  # RViz2 display class -> the message type it subscribes
    "rviz_default_plugins/Path": "Path",
    "rviz_default_plugins/MarkerArray": "MarkerArray",
    "rviz_default_plugins/Odometry": "Odometry",
}


def _published() -> dict[str, str]:
    """topic -> message type, from the nodes' create_publisher calls and sim_source's table."""
    src = (REPO / "fiducial_ins_ros" / "ros" / "estimator_node.py").read_text()
    out = dict((t, ty) for ty, t in re.findall(r'create_publisher\((\w+), "(/[\w/]+)"', src))
    from fiducial_ins_ros.ros.sim_source import SIM_TOPICS

    out.update({t: ty.rsplit("/", 1)[-1] for t, ty in SIM_TOPICS.items()})
    return out


def test_rviz_config_parses_and_shows_the_published_topics():
    cfg = yaml.safe_load((REPO / "config" / "fiducial_ins.rviz").read_text())
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "map"        # frames.world's default
    displays = {d["Class"]: d for d in vm["Displays"]}
    assert {"rviz_default_plugins/Path", "rviz_default_plugins/MarkerArray",
            "rviz_default_plugins/Odometry", "rviz_default_plugins/TF"} <= set(displays)
    published = _published()
    assert published["/fiducial_ins/odom"] == "Odometry"
    shown = set()
    for d in vm["Displays"]:
        if d["Class"] in DISPLAY_TYPES:
            topic = d["Topic"]["Value"]
            assert published.get(topic) == DISPLAY_TYPES[d["Class"]], (d["Name"], topic)
            shown.add(topic)
    assert {"/fiducial_ins/odom", "/fiducial_ins/path", "/fiducial_ins/markers"} <= shown
    odom = next(d for d in vm["Displays"]
                if d.get("Topic", {}).get("Value") == "/fiducial_ins/odom")
    assert odom["Covariance"]["Value"] and odom["Covariance"]["Position"]["Value"]
    # the marker namespaces are those conversions.marker_array draws
    src = (REPO / "fiducial_ins_ros" / "ros" / "conversions.py").read_text()
    ns = set(re.findall(r'frame_id, "(\w+)", ', src))
    assert set(displays["rviz_default_plugins/MarkerArray"]["Namespaces"]) == ns == \
        {"map", "seen", "used"}
