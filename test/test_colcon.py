"""The same tree builds with colcon (ament_python): `ros2 run ros2_projfusion EXE` runs
install/ros2_projfusion/lib/ros2_projfusion/EXE, so that path is what we check."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

EXECUTABLES = ("calibration_node", "replay", "make_bag", "projfusion-train", "projfusion-eval",
               "projfusion-bench", "projfusion-import-reference")


def _colcon() -> str:
    exe = shutil.which("colcon") or os.path.join(os.path.dirname(sys.executable), "colcon")
    if not os.path.exists(exe):
        if os.environ.get("CI") == "true":
            pytest.fail("colcon is not installed (pip install '.[test]' brings it)")
        pytest.skip("colcon is not installed (pip install colcon-core colcon-ros colcon-python-setup-py)")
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
    prefix = tmp_path / "install" / "ros2_projfusion"
    lib = prefix / "lib" / "ros2_projfusion"
    for exe in EXECUTABLES:
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), exe
    share = prefix / "share" / "ros2_projfusion"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "calibration_node.yaml").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "ros2_projfusion").is_file()
    # What `ros2 run ros2_projfusion make_bag --help` executes.
    out = subprocess.run([str(lib / "make_bag"), "--help"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == 0 and "--synthetic" in out.stdout
