"""ament_flake8 over the package's Python files, as an ament_python package's lint test does.

The configuration is ament_flake8's with the project's quote style and line length
(``setup.cfg`` ``[flake8]``).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
LINTED = ("projfusion_core", "ros2_projfusion", "launch", "scripts", "test", "setup.py")


def test_flake8() -> None:
    try:
        from ament_flake8.main import main_with_errors
        import flake8  # noqa: F401 - ament_flake8 runs it
        import flake8_quotes  # noqa: F401 - the plugins ament_flake8 expects
        import flake8_import_order  # noqa: F401
        import flake8_docstrings  # noqa: F401
    except ImportError as exc:
        if os.environ.get("CI") == "true":
            raise
        pytest.skip(f"ament_flake8 and its flake8 plugins are not installed ({exc}); "
                    "pip install -e '.[test]'")
    rc, errors = main_with_errors(argv=["--config", str(REPO_ROOT / "setup.cfg"),
                                        *(str(REPO_ROOT / p) for p in LINTED)])
    assert rc == 0, f"{len(errors)} flake8 finding(s):\n" + "\n".join(errors[:50])
