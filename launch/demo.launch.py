"""The demo under ``ros2 launch``: sim_node's synthetic sensors and ground truth, and the
estimator on sim time (``estimator.launch.py``), optionally RViz2 with
``config/fiducial_ins.rviz``:

    ros2 launch fiducial_ins_ros demo.launch.py scenario:=figure8 duration:=60 rviz:=true

sim_node starts once the estimator subscribes to its sensors (the estimator subscribes when it
has warmed up); the launch ends when sim_node is done.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription, Shutdown
from launch.conditions import IfCondition
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "fiducial_ins_ros"


def generate_launch_description():
    share = FindPackageShare(PACKAGE)
    args = [
        DeclareLaunchArgument("scenario", default_value="figure8",
                              description="trajectory: hover, figure8 or aggressive"),
        DeclareLaunchArgument("duration", default_value="60.0", description="sim time [s]"),
        DeclareLaunchArgument("rate", default_value="1.0",
                              description="sim speed as a multiple of real time"),
        DeclareLaunchArgument(
            "params_file", default_value=PathJoinSubstitution([share, "config", "estimator.yaml"]),
            description="estimator parameters"),
        DeclareLaunchArgument("rviz", default_value="false",
                              description="also start rviz2 with config/fiducial_ins.rviz"),
    ]
    estimator = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(PathJoinSubstitution([share, "launch",
                                                            "estimator.launch.py"])),
        launch_arguments={"use_sim_time": "true",
                          "params_file": LaunchConfiguration("params_file")}.items())
    sim = Node(
        package=PACKAGE,
        executable="sim_node",
        name="sim_node",
        output="screen",
        emulate_tty=True,
        parameters=[{
            "mode": "synthetic",
            "scenario": LaunchConfiguration("scenario"),
            "duration": ParameterValue(LaunchConfiguration("duration"), value_type=float),
            "rate": ParameterValue(LaunchConfiguration("rate"), value_type=float),
            # the estimator's inputs only: nobody subscribes to the ground truth here
            "wait_for_subscribers": 1,
            "wait_for_topics": "/imu/data,/camera/image_raw",
        }],
        on_exit=Shutdown(reason="sim_node is done"),
    )
    rviz = Node(
        package="rviz2",
        executable="rviz2",
        name="rviz2",
        arguments=["-d", PathJoinSubstitution([share, "config", "fiducial_ins.rviz"])],
        parameters=[{"use_sim_time": True}],
        condition=IfCondition(LaunchConfiguration("rviz")),
    )
    return LaunchDescription(args + [estimator, sim, rviz])
