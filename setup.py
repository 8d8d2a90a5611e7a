"""doe_ros: a Doe-1 style driving world model as a ROS 2 Jazzy (ament_python) package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "doe_ros"


def share(subdir: str, pattern: str) -> tuple[str, list[str]]:
    """One data_files entry installing files of the repo under share/doe_ros/<subdir>."""
    return (f"share/{PACKAGE}/{subdir}", sorted(glob(pattern)))


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        share("launch", "launch/*_launch.py"),
        share("config", "config/*.yaml"),
        share("bags", "bags/README.md"),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.24",
        "torch>=2.4",
        "opencv-python-headless>=4.8",
        "rosbags>=0.11",
        "tokenizers>=0.19",
        "safetensors>=0.4",
        "highway-env==1.12.1",
        "pyyaml",
        "tqdm",
        "matplotlib",
    ],
    extras_require={
        # PyPI ROS wheels for a pip/venv install; a ROS 2 Jazzy install brings rclpy itself.
        "wheels": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "test": [
            "pytest",
            "pytest-timeout",
            "transformers>=4.44",
            "pycocoevalcap==1.2",
            "colcon-core",
            "colcon-ros",
            "colcon-python-setup-py",
            "catkin_pkg",
            "setuptools<80",
        ],
    },
    zip_safe=True,
    maintainer="Mira Castellanos",
    maintainer_email="mira.castellanos@doe-ros.dev",
    description="Doe-1 closed-loop driving world model: perception, planner and predictor nodes for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "doe-ros = doe_ros.cli:main",
        ],
    },
)
