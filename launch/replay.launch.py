"""A rosbag2 mcap replayed by sim_node (``mode:=replay``, with /clock from its log times) into
the estimator on sim time (``estimator.launch.py``):

    ros2 launch fiducial_ins_ros replay.launch.py bag:=sim.mcap rate:=1.0

For odometry equal to ``fiducial_ins run`` on the same bag, give a params file with
``image.max_wait_for_detection: 1.0``. The input topic arguments of ``estimator.launch.py``
(``imu_topic:=...``) are passed on. The launch ends when the bag is played.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription, Shutdown
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "fiducial_ins_ros"
TOPIC_ARGUMENTS = ("imu_topic", "image_topic", "compressed_image_topic", "camera_info_topic")
ESTIMATOR_TOPICS = ("/imu/data", "/camera/image_raw", "/camera/image_raw/compressed",
                    "/camera/camera_info")


def generate_launch_description():
    share = FindPackageShare(PACKAGE)
    args = [
        DeclareLaunchArgument("bag", description="the rosbag2 mcap (file or directory) to play"),
        DeclareLaunchArgument("rate", default_value="1.0",
                              description="playback speed as a multiple of real time"),
        DeclareLaunchArgument(
            "params_file", default_value=PathJoinSubstitution([share, "config", "estimator.yaml"]),
            description="estimator parameters"),
    ]
    args += [DeclareLaunchArgument(name, default_value=topic,
                                   description="the bag's topic for the estimator's " + topic)
             for name, topic in zip(TOPIC_ARGUMENTS, ESTIMATOR_TOPICS)]
    estimator = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(PathJoinSubstitution([share, "launch",
                                                            "estimator.launch.py"])),
        launch_arguments=[("use_sim_time", "true"),
                          ("params_file", LaunchConfiguration("params_file"))]
        + [(name, LaunchConfiguration(name)) for name in TOPIC_ARGUMENTS])
    sim = Node(
        package=PACKAGE,
        executable="sim_node",
        name="sim_node",
        output="screen",
        emulate_tty=True,
        parameters=[{
            "mode": "replay",
            "bag": LaunchConfiguration("bag"),
            "rate": ParameterValue(LaunchConfiguration("rate"), value_type=float),
            "wait_for_subscribers": 1,
            # the bag's IMU topic, which the estimator subscribes (remapped) once it is ready
            "wait_for_topics": LaunchConfiguration("imu_topic"),
        }],
        on_exit=Shutdown(reason="the bag is played"),
    )
    return LaunchDescription(args + [estimator, sim])
