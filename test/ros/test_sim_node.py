"""sim_node: the camera topics come from a DDS participant of their own (a node
``<name>_camera``), so that images cannot starve the IMU stream in the publisher; command-line
remappings still apply to them."""
from __future__ import annotations

import time

import pytest

from fiducial_ins_ros.ros.sim_node import camera_node_args
from ros_test_helpers import start_node, stop_node

pytestmark = pytest.mark.timeout(120)

SIM = "fiducial_ins_ros.ros.sim_node"


def test_camera_node_gets_the_topic_remappings_only():
    args = ["sim_node", "--ros-args", "-p", "rate:=2.0", "-r", "__node:=sim2",
            "-r", "/camera/image_raw:=/cam/img", "--remap", "sim_node:/camera/camera_info:=/ci",
            "--remap", "sim_node:__name:=x", "--params-file", "a.yaml", "--", "-r", "a:=b"]
    assert camera_node_args(args) == ["--ros-args", "-r", "/camera/image_raw:=/cam/img",
                                      "-r", "/camera/camera_info:=/ci"]
    assert camera_node_args(["sim_node"]) == []
    assert camera_node_args(["sim_node", "--ros-args", "-r", "__node:=s"]) == []


def _named_publishers(node, topic: str) -> set[str]:
    return {i.node_name for i in node.get_publishers_info_by_topic(topic)} - {
        "_NODE_NAME_UNKNOWN_"}


def test_images_come_from_a_second_participant_and_follow_remaps(tmp_path, domain_id):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image, Imu

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("sim_probe", context=ctx)
    got = {"img": 0, "imu": 0}
    # reliable with room for every message: a probe slowed down by a busy machine loses none
    q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "/cam/img", lambda m: got.__setitem__("img", got["img"] + 1), q)
    node.create_subscription(Imu, "/imu/data", lambda m: got.__setitem__("imu", got["imu"] + 1), q)
    node.create_subscription(Odometry, "/ground_truth/odom", lambda m: None, q)  # sim waits for it
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sim = start_node(SIM, ["-r", "__node:=sim_x", "-r", "/camera/image_raw:=/cam/img",
                           "-p", "duration:=2.0", "-p", "wait_for_subscribers:=1",
                           "-p", "exit_when_done:=true"], domain_id, tmp_path / "sim.log")
    img_nodes: set[str] = set()
    imu_nodes: set[str] = set()
    try:
        t_end = time.monotonic() + 180
        while sim.poll() is None and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
            # every publisher seen while the sim runs (the union: as it exits, its two
            # participants leave the graph one after the other, and a look at that moment saw
            # the camera's but no longer the IMU's); a participant whose node is not discovered
            # yet shows as rmw's _NODE_NAME_UNKNOWN_
            img_nodes |= _named_publishers(node, "/cam/img")
            imu_nodes |= _named_publishers(node, "/imu/data")
        t_end = time.monotonic() + 30                # the last messages in flight
        while (got["imu"], got["img"]) != (401, 60) and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        assert sim.poll() == 0, (tmp_path / "sim.log").read_text()
        assert img_nodes == {"sim_x_camera"} and imu_nodes == {"sim_x"}
        assert got["imu"] == 401 and got["img"] == 60
    finally:
        stop_node(sim)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
