"""The same tree builds with colcon (ament_python).

`ros2 run ros2_projfusion EXE` runs install/ros2_projfusion/lib/ros2_projfusion/EXE, so that path
is what we check.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

from conftest import REPO_ROOT
import pytest

EXECUTABLES = ("calibration_node", "replay", "make_bag", "projfusion-train", "projfusion-eval",
               "projfusion-bench", "projfusion-import-reference")


def _colcon() -> str:
    exe = shutil.which("colcon") or os.path.join(os.path.dirname(sys.executable), "colcon")
    if not os.path.exists(exe):
        if os.environ.get("CI") == "true":
            pytest.fail("colcon is not installed (pip install '.[test]' brings it)")
        pytest.skip("colcon is not installed "
                    "(pip install colcon-core colcon-ros colcon-python-setup-py)")
    return exe


def test_colcon_build_installs_the_ros_layout(tmp_path):
    colcon = _colcon()
    src = tmp_path / "src" / "ros2_projfusion"
    files = subprocess.run(["git", "ls-files"], cwd=REPO_ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    for f in files:
        if f.startswith(("test/", ".ci/")) or f.endswith(".pt"):
            continue
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / f, src / f)
    run = subprocess.run([colcon, "build", "--base-paths", "src"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    # a manifest colcon cannot parse (e.g. an invalid maintainer email) is only a warning
    assert "WARNING:colcon" not in run.stderr, run.stderr[-2000:]
    assert (tmp_path / "install" / "ros2_projfusion" / "share" / "ros2_projfusion"
            / "LICENSE").is_file()
    prefix = tmp_path / "install" / "ros2_projfusion"
    lib = prefix / "lib" / "ros2_projfusion"
    for exe in EXECUTABLES:
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), exe
    share = prefix / "share" / "ros2_projfusion"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "calibration_node.yaml").is_file()
    assert (share / "launch" / "calibration.launch.py").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages"
            / "ros2_projfusion").is_file()
    # What `ros2 run ros2_projfusion make_bag --help` executes.
    out = subprocess.run([str(lib / "make_bag"), "--help"], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0 and "--synthetic" in out.stdout


def test_package_xml_declares_every_ros_package_the_shell_imports():
    """Every ROS package imported by ros2_projfusion or its launch file is an exec_depend.

    Of package.xml; imported by import statements, at any depth, in ros2_projfusion/ (every
    sub-package) and launch/; tf2_ros by its Python package tf2_ros_py; the rosdep key of
    PyTorch is python3-torch (rosdistro has no python3-pytorch).
    """
    import ast
    import xml.etree.ElementTree as ET

    ros_packages = {"rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "std_srvs",
                    "diagnostic_msgs", "builtin_interfaces", "rcl_interfaces", "tf2_ros",
                    "tf2_msgs", "lifecycle_msgs", "launch", "launch_ros", "ament_index_python"}
    imported = set()
    sources = [*(REPO_ROOT / "ros2_projfusion").rglob("*.py"),
               *(REPO_ROOT / "launch").glob("*.py")]
    assert REPO_ROOT / "launch" / "calibration.launch.py" in sources
    for path in sources:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                imported.add(node.module.split(".")[0])
    declared = {e.text for e in ET.parse(REPO_ROOT / "package.xml").getroot()
                if e.tag.endswith("depend")}
    python_package = {"tf2_ros": "tf2_ros_py"}
    assert {"rclpy", "launch", "launch_ros", "ament_index_python"} <= imported, imported
    missing = {python_package.get(p, p) for p in imported & ros_packages} - declared
    assert not missing, f"package.xml lacks {sorted(missing)}"
    assert "python3-torch" in declared and "python3-pytorch" not in declared


def test_the_launch_file_names_what_the_package_installs():
    """The launch file names what the package installs.

    launch/calibration.launch.py (launch is not installed here: its paths are checked): the
    executable it starts is a console script, the params file it defaults to is installed to
    share/<package>/config, and the topics it remaps are the shipped params file's.
    """
    import ast

    import yaml
    path = REPO_ROOT / "launch" / "calibration.launch.py"
    tree = ast.parse(path.read_text())
    consts = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
              and isinstance(n.value, str)}
    assert {"ros2_projfusion", "calibration_node", "config", "calibration_node.yaml"} <= consts
    assert "calibration_node = ros2_projfusion.calibration_node:main" in (
        REPO_ROOT / "setup.py").read_text()
    topics = next(ast.literal_eval(n.value) for n in ast.walk(tree)
                  if isinstance(n, ast.Assign)
                  and getattr(n.targets[0], "id", "") == "INPUT_TOPICS")
    shipped = yaml.safe_load((REPO_ROOT / "config" / "calibration_node.yaml").read_text())
    p = shipped["/**"]["ros__parameters"]
    assert topics == {"image": p["image_topic"], "camera_info": p["camera_info_topic"],
                      "points": p["points_topic"]}


def test_the_launch_file_builds_its_description():
    try:   # (the repository's own launch/ folder is importable as a namespace package)
        from launch import LaunchDescription  # noqa: F401
        import launch_ros  # noqa: F401
    except ImportError:
        pytest.skip("ROS 2 launch / launch_ros are not installed (no wheels of them): the "
                    "launch file's paths are checked by the test above")
    import importlib.util
    path = REPO_ROOT / "launch" / "calibration.launch.py"
    spec = importlib.util.spec_from_file_location("calibration_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.generate_launch_description().entities
