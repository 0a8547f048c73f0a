"""ament_flake8 over the package's Python files, as an ament_python package's lint test does.

The configuration is ament_flake8's with the project's quote style and line length
(``setup.cfg`` ``[flake8]``). It runs in a process of its own: flake8 forks a worker pool,
and forks of this test process (whose torch, BLAS and rcl threads have run) crashed.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
import subprocess
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
LINTED = ("projfusion_core", "ros2_projfusion", "launch", "scripts", "test", "setup.py")
PLUGINS = ("ament_flake8", "flake8", "flake8_quotes", "flake8_import_order", "flake8_docstrings")


def test_flake8() -> None:
    missing = [m for m in PLUGINS if importlib.util.find_spec(m) is None]
    if missing:
        message = (f"ament_flake8 and its flake8 plugins are not installed (missing: "
                   f"{', '.join(missing)}); pip install -e '.[test]'")
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    run = subprocess.run([sys.executable, "-m", "ament_flake8.main", "--config",
                          str(REPO_ROOT / "setup.cfg"), *LINTED], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=600)
    findings = [line for line in run.stdout.splitlines() if ": " in line and line[:1] != " "]
    assert run.returncode == 0, (f"ament_flake8 exit {run.returncode}:\n"
                                 + "\n".join(findings[:50]) + run.stderr[-2000:])
