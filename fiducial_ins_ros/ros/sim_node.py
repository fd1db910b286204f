"""``sim_node``: the synthetic sensors, or a rosbag2 mcap played back, over DDS.

``mode:=synthetic`` publishes :func:`~fiducial_ins_ros.ros.sim_source.sim_messages`: ``/imu/data``
(200 Hz default), ``/camera/image_raw`` + ``/camera/camera_info`` (30 Hz), ``/ground_truth/odom``
and ``/clock``, paced at ``rate`` times real time. ``mode:=replay bag:=FILE.mcap`` plays a bag as
``ros2 bag play`` would: every topic with its recorded type, at its log time scaled by ``rate``,
with ``/clock`` from the log times. A damaged bag is played up to the damage, then the node says
what was wrong and exits with status 1.

Pacing runs in its own thread against the monotonic clock (a late message is sent at once and
the schedule is kept, not shifted).

The camera topics (``/camera/...``) are published by a second node, ``<name>_camera``, in a DDS
participant of its own, as a separate camera driver would: Fast DDS gives each participant one
shared-memory segment (512 KB) for all it sends, and a 307 KB image still held by a slow
reader leaves too little room for the IMU samples sent meanwhile, which are then lost in the
publisher (the bench publisher lost bursts of them at 1 kHz before it was split the same way).
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any, Iterator

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg

from ..errors import BagError, FiducialInsError
from .conversions import ns_to_stamp
from .node_params import SIM_PARAMS, declare_and_read, init_rclpy

__all__ = ["SimNode", "main"]


def _qos(topic: str) -> QoSProfile:
    depth = 50 if "image" in topic else 1000
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


class SimNode(Node):
    """Publishes the synthetic stream or a bag (module docstring)."""

    def __init__(self, camera_context: Any = None, camera_args: list[str] | None = None,
                 **kwargs: Any) -> None:
        """``camera_context``: an initialised rclpy Context for the camera topics' own node
        (module docstring; None: this node publishes everything); ``camera_args``: that
        node's ROS arguments (the command line's, see :func:`camera_node_args`)."""
        super().__init__("sim_node", **kwargs)
        self._camera_node = None
        if camera_context is not None:
            self._camera_node = rclpy.create_node(
                f"{self.get_name()}_camera", namespace=self.get_namespace(),
                context=camera_context, cli_args=camera_args, use_global_arguments=False,
                start_parameter_services=False)
        self.values = v = declare_and_read(self, SIM_PARAMS)
        self.get_logger().info("configuration: " + ", ".join(f"{k}={x}" for k, x in sorted(v.items())))
        self._topic_pubs: dict[str, Any] = {}
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", _qos("/clock")) \
            if v["publish_clock"] else None
        self.exit_code: int | None = None
        self.done = threading.Event()
        if v["mode"] == "replay":
            if not v["bag"]:
                raise FiducialInsError("parameter 'bag' is required in replay mode: bag:=FILE.mcap")
            from ..io.bag import BagReader

            self._reader = BagReader(v["bag"])       # BagError if it cannot be opened
            topics = {t: ty for t, ty in self._reader.topics().items() if t != "/clock"}
            self._stream = self._replay_stream()
        else:
            from .sim_source import SIM_TOPICS

            topics = {t: ty for t, ty in SIM_TOPICS.items()
                      if v["compressed"] or not t.endswith("/compressed")}
            self._stream = self._synthetic_stream()
        from ..io.bag import message_class

        for topic, msgtype in topics.items():     # all publishers up front, in this thread
            owner = self._camera_node if self._camera_node is not None and \
                topic.startswith("/camera/") else self
            self._topic_pubs[topic] = owner.create_publisher(message_class(msgtype), topic,
                                                             _qos(topic))
        self.sent = 0
        self._thread = threading.Thread(target=self._run, name="sim", daemon=True)
        self._stop = threading.Event()
        self._thread.start()

    # ---- sources ---------------------------------------------------------------------------------
    def _synthetic_stream(self) -> Iterator[tuple[int, str, Any]]:
        from ..pipeline import package_config_file
        from ..vision.markers import MarkerMap
        from .sim_source import SimSettings, sim_messages

        v = self.values
        marker_map = MarkerMap.load(v["marker_map"] or package_config_file("markers.yaml"))
        settings = SimSettings(scenario=v["scenario"], duration_s=v["duration"],
                               imu_rate_hz=v["imu_rate"], camera_rate_hz=v["camera_rate"],
                               seed=v["seed"], start_ns=int(round(v["start_time"] * 1e9)),
                               marker_map=marker_map, compressed=v["compressed"],
                               profile=v["profile"],
                               camera_outage_s=(v["camera_outage_start"],
                                                v["camera_outage_duration"]))
        for ns, topic, msg in sim_messages(settings):
            yield ns, topic, msg

    def _replay_stream(self) -> Iterator[tuple[int, str, Any]]:
        for m in self._reader.messages():
            if m.topic in self._topic_pubs:
                yield m.log_time_ns, m.topic, m.data   # raw CDR bytes, published as they are

    # ---- pacing ----------------------------------------------------------------------------------
    def _run(self) -> None:
        v = self.values
        rate = float(v["rate"])
        topics = [t.strip() for t in v["wait_for_topics"].split(",") if t.strip()]
        self._wait_for_subscribers(int(v["wait_for_subscribers"]), topics,
                                   float(v["wait_for_subscribers_timeout"]))
        time.sleep(float(v["start_delay"]))
        t0_wall = None
        t0_ns = None
        last_clock = -1
        try:
            for ns, topic, msg in self._stream:
                if self._stop.is_set():
                    break
                if t0_ns is None:
                    t0_ns, t0_wall = ns, time.monotonic()
                due = t0_wall + (ns - t0_ns) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    if self._stop.wait(delay):
                        break
                if self._clock_pub is not None and ns != last_clock:
                    self._clock_pub.publish(ClockMsg(clock=ns_to_stamp(ns)))
                    last_clock = ns
                self._topic_pubs[topic].publish(msg)
                self.sent += 1
            self.exit_code = 0
            self.get_logger().info(f"done: {self.sent} messages published")
        except BagError as e:
            self.get_logger().error(f"replay stopped: {e}")
            self.exit_code = 1
        except Exception as e:   # report, do not hang: the main thread exits with status 1
            self.get_logger().error(f"sim stopped: {type(e).__name__}: {e}")
            self.exit_code = 1
        finally:
            self.done.set()

    def _wait_for_subscribers(self, n: int, topics: list[str], timeout: float) -> None:
        # by default the sensor topics and the ground truth: a recorder or evaluator of the truth
        # (the demo, the tests) must not miss its first messages any more than the estimator its
        # first IMU; the estimator subscribes only once it is ready (warmed up), so this also
        # waits for that
        pubs = [p for t, p in self._topic_pubs.items() if t in topics]
        t_end = time.monotonic() + timeout
        while n > 0 and any(p.get_subscription_count() < n for p in pubs):
            if time.monotonic() > t_end or self._stop.wait(0.05):
                self.get_logger().warning(f"starting without {n} subscriber(s) on each of "
                                          f"{topics} (waited {timeout:.0f} s)")
                return
        if n > 0:
            self.get_logger().info(f"{n} subscriber(s) on each of {topics}")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def destroy_node(self) -> None:
        if self._camera_node is not None:
            self._camera_node.destroy_node()
            self._camera_node = None
        super().destroy_node()


def camera_node_args(args: list[str]) -> list[str]:
    """The ROS arguments of the command line ``args`` for the camera topics' node: its topic
    remappings (so that ``-r /camera/image_raw:=...`` applies to it), with a node prefix
    (``sim_node:/camera/...:=``) dropped, since the two nodes are one sim node; not a node-name
    remapping (``__node:=``, which would give both one name), nor parameters."""
    rules: list[str] = []
    in_ros = False
    it = iter(args)
    for a in it:
        if a == "--ros-args":
            in_ros = True
        elif a == "--":
            in_ros = False
        elif in_ros and a in ("-r", "--remap"):
            rule = next(it, "")
            lhs, sep, rhs = rule.partition(":=")
            name = lhs.rsplit(":", 1)[-1]
            if sep and name not in ("__node", "__name"):
                rules += ["-r", f"{name}:={rhs}"]
    return ["--ros-args", *rules] if rules else []


def main(args: list[str] | None = None) -> int:
    """``sim_node [--ros-args -p mode:=synthetic|replay -p bag:=FILE.mcap -p rate:=1.0 ...]``."""
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    if not init_rclpy(args, "sim_node"):
        return 2
    camera_ctx = rclpy.Context()
    rclpy.init(args=[], context=camera_ctx)
    try:
        node = SimNode(camera_context=camera_ctx,
                       camera_args=camera_node_args(sys.argv if args is None else args))
    except FiducialInsError as e:
        rclpy.logging.get_logger("sim_node").fatal(str(e))
        rclpy.try_shutdown()
        camera_ctx.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    code = 0
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if node.done.is_set() and node.values["exit_when_done"]:
                time.sleep(0.5)       # let the last messages leave
                code = node.exit_code or 0
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.stop()
        node.destroy_node()
        rclpy.try_shutdown()
        camera_ctx.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
