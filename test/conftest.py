"""Shared test helpers: where the reference data lives (``../shared`` beside the repository).

Use the fixture ``shared_dir`` or, in any test module, ``from conftest import require_shared``.
When the data is missing, tests skip with a reason — except under ``CI=true``, where they fail.
"""
from __future__ import annotations

import os
from pathlib import Path
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # import projfusion_core without installing it
    sys.path.insert(0, str(REPO_ROOT))


def _worker_domain_range() -> None:
    """Give each pytest-xdist worker (``gw0``, ``gw1``, ...) its own ROS domain ids.

    Nodes of tests that run at the same time in two workers must not share a domain (they
    publish the same topic names); ``ros2_projfusion.node_process.pick_domain_id`` draws from
    ``PROJFUSION_DOMAIN_IDS`` (set by the user, or its default), which each worker gets a part
    of. Without xdist nothing changes.
    """
    from ros2_projfusion.node_process import DOMAIN_RANGE_ENV, domain_id_range

    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if worker.startswith("gw") and worker[2:].isdigit() and count > 1:
        lo, hi = domain_id_range()          # the user's range (or the default), split
        span = (hi - lo + 1) // count
        if span < 1:
            raise RuntimeError(f"{count} test workers cannot share ROS domain ids {lo}-{hi}")
        k = int(worker[2:])
        os.environ[DOMAIN_RANGE_ENV] = f"{lo + k * span}-{lo + (k + 1) * span - 1}"


_worker_domain_range()


def shared_path() -> Path:
    """``<repo>/../shared`` (may not exist)."""
    return REPO_ROOT.parent / "shared"


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() == "true"


def require_shared(relpath: str | os.PathLike = "") -> Path:
    """Return the path of ``../shared/<relpath>``; skip or fail when it is missing.

    Skips the calling test (or module) when it is missing, or fails it when the environment
    variable ``CI`` is ``true``.
    """
    p = shared_path() / relpath
    if not p.exists():
        msg = f"reference data not found: {p} (expected ../shared beside the repository)"
        if _in_ci():
            pytest.fail(msg + "; CI=true, so missing data is an error", pytrace=False)
        pytest.skip(msg, allow_module_level=True)
    return p


@pytest.fixture(scope="session")
def real_frames():
    """Load the 11 real frames of ../shared/data/real (KITTI, nuScenes, OpenCalib), once."""
    from projfusion_core.data.real import load_real_frames

    frames = load_real_frames(require_shared("data/real"))
    assert len(frames) == 11
    return frames


@pytest.fixture
def shared_dir() -> Path:
    """Return the ``../shared`` directory (skip-or-fail like :func:`require_shared` if absent)."""
    return require_shared()
