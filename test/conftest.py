"""Shared test helpers and the suite's rules.

Where the reference data lives (``../shared`` beside the repository): use the fixture
``shared_dir`` or, in any test module, ``from conftest import require_shared``. When the data is
missing, tests skip with a reason — except under ``CI=true``, where they fail.

Skips under ``CI=true``: a skip whose reason does not match an entry of
:data:`CI_ALLOWED_SKIPS` is turned into a failure (a test, a fixture, a ``skip`` mark, a
module-level ``importorskip``), so that CI cannot pass by not running a test. Locally skips stay
skips; ``scripts/test.sh`` lists their reasons (``-rs``).

Seeds: every test starts with torch's generator seeded, so a random model or input does not
depend on the tests that ran before it in the same process. (Not ``random``'s nor numpy's
global generator: what draws from those — a ROS domain id, a port — must differ between
processes.)
"""
from __future__ import annotations

import os
from pathlib import Path
import re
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

# The fast kernel paths of every Calibrator (projfusion_core.models.fast_paths) are fixed for the
# suite, in this process and the node processes it starts: timed at start-up on a loaded 2-core
# machine, two calibrators of one test could choose differently (results equal only to rounding)
# and every node start would spend up to seconds measuring. test_fast_paths.py removes this
# setting to test the measurement itself.
os.environ.setdefault("PROJFUSION_FAST_PATHS", "default")


def shared_path() -> Path:
    """``<repo>/../shared`` (may not exist)."""
    return REPO_ROOT.parent / "shared"


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() == "true"


#: The skips CI allows, by name: the pattern a skip's reason must match. Each is a test whose
#: premise cannot hold on CI's machine, not a test CI failed to set up.
CI_ALLOWED_SKIPS: dict[str, re.Pattern] = {
    # no wheels of ROS 2's launch / launch_ros: the launch file's paths are checked without them
    "ROS launch not installed": re.compile(
        r"\bROS( 2)? launch\b.*\bnot installed|could not import 'launch(_ros)?'"),
    # the test is of the refusal on a machine without CUDA
    "CUDA present": re.compile(r"^this machine has CUDA\b"),
    # the test is of the message when the nuScenes devkit is missing
    "nuScenes devkit present": re.compile(r"^the nuScenes devkit is installed\b"),
}


def allowed_skip(reason: str) -> str | None:
    """Return the name of the :data:`CI_ALLOWED_SKIPS` entry ``reason`` matches, else None."""
    for name, pattern in CI_ALLOWED_SKIPS.items():
        if pattern.search(reason):
            return name
    return None


def _skip_reason(report) -> str:
    """Return the reason of a skipped test or collection report (without "Skipped: ")."""
    longrepr = report.longrepr
    text = str(longrepr[2]) if isinstance(longrepr, tuple) and len(longrepr) == 3 \
        else str(longrepr)
    return text[len("Skipped: "):] if text.startswith("Skipped: ") else text


def _ci_refusal(reason: str) -> str:
    return (f"CI=true: skipped ({reason}), and that reason is none of the skips CI allows "
            f"(test/conftest.py CI_ALLOWED_SKIPS: {', '.join(CI_ALLOWED_SKIPS)})")


class SkippedUnderCI(pytest.Item):
    """Stand-in for a module whose collection was skipped under ``CI=true``: it fails."""

    def __init__(self, *, reason: str, **kwargs) -> None:
        super().__init__(**kwargs)
        self.reason = reason

    def runtest(self) -> None:
        """Fail with the skip's reason."""
        pytest.fail(_ci_refusal(self.reason), pytrace=False)

    def reportinfo(self):
        """Name the module and the stand-in."""
        return self.path, None, f"{self.name} (the module was skipped)"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under ``CI=true``, turn a test's skip that :data:`CI_ALLOWED_SKIPS` lacks into a failure."""
    outcome = yield
    report = outcome.get_result()
    if _in_ci() and report.skipped and not hasattr(report, "wasxfail"):
        reason = _skip_reason(report)
        if allowed_skip(reason) is None:
            report.outcome = "failed"
            report.longrepr = _ci_refusal(reason)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """Under ``CI=true``, a module skipped at collection yields one failing item instead.

    (A failed collection report would interrupt the whole run; an item fails like a test.)
    """
    outcome = yield
    report = outcome.get_result()
    if _in_ci() and report.skipped and isinstance(collector, pytest.Module):
        reason = _skip_reason(report)
        if allowed_skip(reason) is None:
            report.outcome = "passed"
            report.longrepr = None
            report.result = [SkippedUnderCI.from_parent(collector, name="skipped_under_ci",
                                                        reason=reason)]


@pytest.fixture(autouse=True)
def _seeded_torch():
    """Seed torch's generator (when torch is installed) before each test."""
    try:
        import torch
    except ImportError:
        return
    torch.manual_seed(0)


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


@pytest.fixture
def estimates(monkeypatch):
    """Return the estimates of every frame, as the pipeline returned them."""
    from ros2_projfusion.pipeline import CalibrationPipeline
    seen = []
    real = CalibrationPipeline.process

    def spy(self, frame, T_init=None):
        est = real(self, frame, T_init=T_init)
        seen.append(est)
        return est

    monkeypatch.setattr(CalibrationPipeline, "process", spy)
    return seen
