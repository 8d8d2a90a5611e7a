"""The repo is an ament_python package: `colcon build` installs what `ros2 run doe_ros <exe>` needs.

Builds a copy of the package files in a temporary workspace with the environment's colcon (never writing
build/ install/ log/ into the repo), then checks the ament index marker, share/doe_ros/package.xml, that
every console script named in setup.py is an executable in lib/doe_ros/ that runs from the install, and
that the installed `lib/doe_ros/planner` publishes /doe/plan for a bag replayed into it.
"""

from __future__ import annotations

import ast
import configparser
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "doe_ros"
PACKAGE_FILES = ["package.xml", "setup.py", "setup.cfg", "resource", "doe_ros", "launch", "config", "bags"]


def console_scripts_in_setup_py() -> list[str]:
    """Executable names from setup.py's entry_points['console_scripts'] (read with ast, not run)."""
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "entry_points":
            entry_points = ast.literal_eval(node.value)
            return sorted(spec.split("=")[0].strip() for spec in entry_points.get("console_scripts", []))
    raise AssertionError("setup.py has no entry_points")


def console_scripts_in_egg(install: Path) -> list[str]:
    (entry_points,) = install.glob(f"{PACKAGE}/lib/python*/site-packages/{PACKAGE}-*-info/entry_points.txt")
    parser = configparser.ConfigParser()
    parser.read(entry_points)
    return sorted(parser["console_scripts"]) if parser.has_section("console_scripts") else []


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """A colcon install of a copy of the package; returns the install base."""
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.skip("colcon is not installed in this environment (pip install '.[test]')")
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / PACKAGE
    src.mkdir(parents=True)
    for name in PACKAGE_FILES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif path.exists():
            shutil.copy2(path, src / name)
    cmd = [str(colcon), "--log-base", str(ws / "log"), "build", "--base-paths", str(ws / "src"),
           "--build-base", str(ws / "build"), "--install-base", str(ws / "install")]
    proc = subprocess.run(cmd, cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # a manifest catkin_pkg rejects only shows up as a warning: the package then builds as plain Python
    log = (ws / "log" / "latest_build" / "logger_all.log").read_text()
    assert "Failed to parse ROS package manifest" not in log
    return ws / "install"


def test_colcon_build_installs_index_manifest_and_executables(built):
    prefix = built / PACKAGE
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (prefix / "share" / PACKAGE / "package.xml").is_file()
    assert (prefix / "share" / "colcon-core" / "packages" / PACKAGE).is_file()

    names = console_scripts_in_setup_py()
    assert "doe-ros" in names
    assert console_scripts_in_egg(built) == names
    for name in names:  # what ros2 run looks for: executables under <prefix>/lib/<package>/
        exe = prefix / "lib" / PACKAGE / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    assert not (prefix / "bin").exists()  # setup.cfg's install_scripts sends them to lib/doe_ros


def test_installed_executable_runs_from_the_install(built, tmp_path):
    exe = built / PACKAGE / "lib" / PACKAGE / "doe-ros"
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH")}
    script = (
        f'. "{built}/setup.sh" && "{exe}" --help && '
        f'"{sys.executable}" -c "import doe_ros, ament_index_python as a; '
        f"print(doe_ros.__file__); print(a.get_package_prefix('{PACKAGE}'))\""
    )
    proc = subprocess.run(["sh", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "usage: doe-ros" in proc.stdout
    module_file, prefix = proc.stdout.strip().splitlines()[-2:]
    assert Path(module_file).is_relative_to(built), module_file  # the installed copy, not the repo
    assert Path(prefix) == built / PACKAGE


def test_colcon_built_planner_publishes_plans_for_a_replayed_bag(built, ros, wait_for, tmp_path):
    """`lib/doe_ros/planner --ros-args -p model_path:=...` from the install answers a replayed episode."""
    from nav_msgs.msg import Path as PathMsg

    from doe_ros.data.bag import read_episode, write_episode
    from doe_ros.data.schema import from_world
    from doe_ros.model.config import DoeConfig
    from doe_ros.model.world_model import DoeWorldModel
    from doe_ros.ros.bag_play import BagPlayer
    from doe_ros.ros.camera_node import OUTPUT_QOS
    from doe_ros.world.episode import generate_episode

    model = DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path / "tiny")
    bag = write_episode(from_world(generate_episode("highway", 11, {"frames": 4})), tmp_path / "episode")
    image_stamps = {s.stamp_ns for s in read_episode(bag).samples}

    listener = ros.node("plan_listener")
    plans: list = []
    listener.create_subscription(PathMsg, "/doe/plan", plans.append, OUTPUT_QOS)
    exe = built / PACKAGE / "lib" / PACKAGE / "planner"
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH")}
    planner = subprocess.Popen(["sh", "-c", f'. "{built}/setup.sh" && exec "{exe}" --ros-args -p model_path:={model}'],
                               cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_for(lambda: listener.count_publishers("/doe/plan") > 0 or planner.poll() is not None, 120)
        assert planner.poll() is None, planner.communicate()[0]
        player = BagPlayer(bag, listener).prepare()
        # the planner's camera subscription must see our publisher before the first frame goes out
        assert wait_for(lambda: listener.count_subscribers("/camera/front/image_raw") > 0, 60)
        player.play(timeout=60)
        assert wait_for(lambda: len(plans) >= 1, 120), "no /doe/plan from the colcon-built planner"
    finally:
        planner.send_signal(signal.SIGINT)
        out = planner.communicate(timeout=60)[0]
    assert planner.returncode == 0, out
    for path in plans:
        stamp = path.header.stamp.sec * 1_000_000_000 + path.header.stamp.nanosec
        assert stamp in image_stamps and path.header.frame_id == "base_link" and len(path.poses) == 6
