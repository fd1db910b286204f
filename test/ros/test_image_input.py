"""The node's image subscription: its depth (``image_queue_depth``) and the images lost before
the executor took them, counted from gaps in the publication sequence numbers."""
from __future__ import annotations


def test_images_lost_before_the_take_are_counted_and_the_depth_is_the_parameter(rclpy_context):
    from rclpy.parameter import Parameter
    from rclpy.subscription import Subscription
    from sensor_msgs.msg import Image

    from fiducial_ins_ros.ros.estimator_node import EstimatorNode

    node = EstimatorNode(context=rclpy_context,
                         parameter_overrides=[Parameter("image_queue_depth", value=40),
                                              Parameter("warm_up", value=False)])
    try:
        sub = next(s for s in node.subscriptions if s.topic_name == "/camera/image_raw")
        # rclpy hands a two-argument callback the rmw message info (its sequence numbers)
        assert sub._callback_type is Subscription.CallbackType.WithMessageInfo
        assert sub.qos_profile.depth == 40
        empty = Image()                   # rejected by the conversion: the count comes first
        for seq in (1, 2, 5, 6, 9):
            node._on_image(empty, {"publication_sequence_number": seq})
        node._on_image(empty, {})         # no sequence number: nothing to count
        _, _, values = node.pipe.status()
        assert values["image_lost_before_take"] == 2 + 2
    finally:
        node.stop()
        node.destroy_node()
