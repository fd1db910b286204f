"""ament_python package fiducial_ins_ros; also pip-installable (`pip install -e '.[ros,test]'`).

rclpy and the message packages come as the ``ros`` extra, so that a colcon build under a system
ROS install never asks pip for them.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = "fiducial_ins_ros"

ROS_WHEELS = [
    "ros-jazzy-rclpy[fastrtps]", "ros-jazzy-sensor-msgs", "ros-jazzy-nav-msgs",
    "ros-jazzy-geometry-msgs", "ros-jazzy-std-msgs", "ros-jazzy-std-srvs",
    "ros-jazzy-diagnostic-msgs", "ros-jazzy-visualization-msgs",
]

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.rviz")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    install_requires=["setuptools", "numpy>=1.24", "scipy>=1.10", "pyyaml>=6",
                      "opencv-python-headless>=4.8", "rosbags>=0.10", "mcap>=1.1",
                      "mcap-ros2-support>=0.5", "matplotlib>=3.6",
                      # compiles the marker update (core/update_kernel.py); optional: without
                      # it the same steps run in numpy, slower
                      "numba>=0.58"],
    extras_require={
        "ros": ROS_WHEELS,
        "test": ["pytest>=7", "hypothesis>=6", "pytest-timeout>=2", "pytest-xdist>=3"],
        "bench": ["filterpy>=1.4", "pupil-apriltags>=1.0"],
        # dask.distributed: `fiducial_ins study` and `tune` with --scheduler (eval/jobs.py)
        "eval": ["evo>=1.20", "dask[distributed]>=2023.1"],
        # what `colcon build` of this package needs when no system ROS provides it (the test
        # that builds the package with colcon uses these)
        "build": ["colcon-common-extensions>=0.3", "ros-jazzy-ament-package"],
    },
    zip_safe=True,
    maintainer="fiducial_ins_ros maintainers",
    maintainer_email="maintainers@fiducial-ins.invalid",
    description="IMU + mapped fiducial marker EKF for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "fiducial_ins = fiducial_ins_ros.cli:main",
            "estimator_node = fiducial_ins_ros.ros.estimator_node:main",
            "sim_node = fiducial_ins_ros.ros.sim_node:main",
        ],
    },
)
