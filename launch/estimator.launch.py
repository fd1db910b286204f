"""The estimator (node ``fiducial_ins``) with its params file, its input topics remapped and
use_sim_time, as launch arguments:

    ros2 launch fiducial_ins_ros estimator.launch.py imu_topic:=/mavros/imu/data \\
        image_topic:=/camera/color/image_raw camera_info_topic:=/camera/color/camera_info

Outputs keep their names (``/fiducial_ins/odom``, ``/fiducial_ins/path``,
``/fiducial_ins/markers``, ``/diagnostics``, ``/tf``).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "fiducial_ins_ros"

#: (launch argument, the estimator's own topic name, what it is)
TOPIC_ARGUMENTS = (
    ("imu_topic", "/imu/data", "sensor_msgs/Imu input"),
    ("image_topic", "/camera/image_raw", "sensor_msgs/Image input"),
    ("compressed_image_topic", "/camera/image_raw/compressed",
     "sensor_msgs/CompressedImage input (with image.compressed: true in the params file)"),
    ("camera_info_topic", "/camera/camera_info", "sensor_msgs/CameraInfo input"),
)


def generate_launch_description():
    args = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config",
                                                "estimator.yaml"]),
            description="estimator parameters (ROS params file; every key documented there)"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="take the time from /clock (a simulator or a bag)"),
        DeclareLaunchArgument("log_level", default_value="info",
                              description="the node's log level (debug, info, warn, error)"),
    ]
    args += [DeclareLaunchArgument(name, default_value=topic, description=f"{what} topic")
             for name, topic, what in TOPIC_ARGUMENTS]
    estimator = Node(
        package=PACKAGE,
        executable="estimator_node",
        name="fiducial_ins",
        output="screen",
        emulate_tty=True,
        parameters=[LaunchConfiguration("params_file"),
                    {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                                    value_type=bool)}],
        remappings=[(topic, LaunchConfiguration(name)) for name, topic, _ in TOPIC_ARGUMENTS],
        arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level")],
    )
    return LaunchDescription(args + [estimator])
