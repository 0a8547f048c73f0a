"""The suite's skip rule (test/conftest.py): under ``CI=true`` a skip CI does not allow fails.

A small suite in a temporary folder, run by pytest in a fresh process with this folder's
conftest as a plugin, once as a developer runs it and once under ``CI=true``: every kind of skip
(in a test, in a fixture, a ``skip`` mark, ``importorskip`` in a test and at module level) and an
allowed one ("ROS launch not installed"); the outcomes are read from its JUnit XML.
"""
from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

from conftest import allowed_skip, CI_ALLOWED_SKIPS
import pytest

HERE = Path(__file__).resolve().parent

SUITE = {
    "test_kinds.py": """
        import pytest

        def test_passes():
            pass

        def test_launch_missing():
            pytest.skip("ROS 2 launch / launch_ros are not installed (no wheels of them)")

        def test_no_module():
            pytest.importorskip("projfusion_no_such_module")

        @pytest.mark.skip(reason="not today")
        def test_marked():
            pass

        @pytest.fixture
        def data():
            pytest.skip("reference data not found")

        def test_needs_data(data):
            pass

        @pytest.mark.xfail(reason="a known bug", strict=True)
        def test_known_bug():
            assert False
        """,
    "test_module_skip.py": """
        import pytest

        pytest.importorskip("projfusion_no_such_module")

        def test_never_collected():
            pass
        """,
}


def run_suite(tmp_path: Path, ci: bool) -> tuple[dict[str, str], subprocess.CompletedProcess]:
    """Run SUITE with this folder's conftest; return each test's outcome by name, and the run."""
    for name, text in SUITE.items():
        (tmp_path / name).write_text(textwrap.dedent(text))
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS")}
    if ci:
        env["CI"] = "true"
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    env["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"   # conftest's hooks need no plugin: ~2 s less a run
    xml = tmp_path / "junit.xml"
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p",
                          "no:cacheprovider", "-rs", f"--junitxml={xml}", "--rootdir",
                          str(tmp_path), *SUITE], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120)
    assert xml.is_file(), run.stdout + run.stderr
    outcomes = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        kinds = [c.tag for c in case if c.tag in ("failure", "error", "skipped")]
        outcome = kinds[0] if kinds else "passed"
        if outcome == "skipped" and "xfail" in (case.find("skipped").get("type") or ""):
            outcome = "xfailed"
        module = case.get("classname").rpartition(".")[2] or "(collection)"  # a module's skip
        outcomes[f"{module}.{case.get('name')}"] = outcome
    return outcomes, run


def test_locally_skips_stay_skips(tmp_path):
    outcomes, run = run_suite(tmp_path, ci=False)
    assert outcomes == {"test_kinds.test_passes": "passed",
                        "test_kinds.test_launch_missing": "skipped",
                        "test_kinds.test_no_module": "skipped",
                        "test_kinds.test_marked": "skipped",
                        "test_kinds.test_needs_data": "skipped",
                        "test_kinds.test_known_bug": "xfailed",
                        "(collection).test_module_skip": "skipped"}, run.stdout
    assert run.returncode == 0, run.stdout


def test_under_ci_only_the_allowed_skip_remains(tmp_path):
    outcomes, run = run_suite(tmp_path, ci=True)
    assert outcomes == {"test_kinds.test_passes": "passed",
                        "test_kinds.test_launch_missing": "skipped",
                        "test_kinds.test_no_module": "failure",
                        "test_kinds.test_marked": "error",          # marks act at setup
                        "test_kinds.test_needs_data": "error",      # in its fixture's setup
                        "test_kinds.test_known_bug": "xfailed",
                        "test_module_skip.skipped_under_ci": "failure"}, run.stdout
    assert run.returncode == 1, run.stdout
    # each failure says why: the skip's reason and the allowed ones
    assert "CI=true: skipped (could not import 'projfusion_no_such_module'" in run.stdout
    assert "CI=true: skipped (not today)" in run.stdout
    assert "ROS launch not installed" in run.stdout
    # -rs still lists the allowed skip with its reason
    assert "SKIPPED [1] test_kinds.py" in run.stdout and "launch_ros are not installed" \
        in run.stdout


@pytest.mark.parametrize("reason, name", [
    ("ROS 2 launch / launch_ros are not installed (no wheels of them): the launch file's paths "
     "are checked by the test above", "ROS launch not installed"),
    ("ROS launch not installed", "ROS launch not installed"),
    ("could not import 'launch_ros': No module named 'launch_ros'", "ROS launch not installed"),
    ("this machine has CUDA: the refusal is for machines without it", "CUDA present"),
    ("the nuScenes devkit is installed here", "nuScenes devkit present"),
    ("colcon is not installed (pip install colcon-core)", None),
    ("could not import 'cv2': No module named 'cv2'", None),
    ("reference data not found: ../shared", None),
    ("the node tests need ROS 2 (rclpy)", None),
])
def test_the_allow_list_is_short_and_named(reason, name):
    assert len(CI_ALLOWED_SKIPS) <= 3
    assert allowed_skip(reason) == name
