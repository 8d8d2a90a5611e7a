"""doe_ros: a Doe-1 style driving world model as a ROS 2 Jazzy (ament_python) package."""

import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "doe_ros"


def share(subdir: str, pattern: str) -> tuple[str, list[str]]:
    """One data_files entry installing files of the repo under share/doe_ros/<subdir>."""
    return (f"share/{PACKAGE}/{subdir}", sorted(glob(pattern)))


def share_tree(top: str) -> list[tuple[str, list[str]]]:
    """data_files entries installing every file below `top` (bags, models) with its folder structure.

    Training work folders (`*_work`, git-ignored) stay out of the install.
    """
    entries = []
    files_below = [p for p in glob(f"{top}/**/*", recursive=True) if os.path.isfile(p) and "_work" not in p]
    for folder in sorted({os.path.dirname(p) for p in files_below}):
        files = sorted(p for p in glob(f"{folder}/*") if os.path.isfile(p))
        entries.append((f"share/{PACKAGE}/{folder}", files))
    return entries


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        share("launch", "launch/*_launch.py"),
        share("config", "config/*.yaml"),
        share("bench", "bench/*.py"),
        *share_tree("bags"),
        *share_tree("models"),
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
        "pycocoevalcap==1.2",  # caption metrics (BLEU/ROUGE-L/CIDEr-D, METEOR jar when java exists)
    ],
    extras_require={
        # PyPI ROS wheels for a pip/venv install; a ROS 2 Jazzy install brings rclpy itself.
        "wheels": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "test": [
            "pytest",
            "pytest-timeout",
            "transformers>=4.44",  # HF Chameleon parity tests only; it does not pull torch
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
            "perception = doe_ros.ros.perception:main",
            "planner = doe_ros.ros.planner:main",
            "predictor = doe_ros.ros.predictor:main",
            "bringup = doe_ros.ros.bringup:main",
        ],
    },
)
