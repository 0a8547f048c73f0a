"""The calibration node as a child process on loopback: for tests, the fuzzer and the soak run.

``ros_env`` keeps ROS traffic on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in
one ``ROS_DOMAIN_ID``; :class:`NodeProcess` runs ``python -m ros2_projfusion.calibration_node``
with a params file, its output in a log file, and stops it with SIGINT.
"""
from __future__ import annotations

import itertools
import os
from pathlib import Path
import random
import signal
import subprocess
import sys

__all__ = ["REPO_ROOT", "ros_env", "domain_id_range", "in_domain_range", "pick_domain_id",
           "NodeProcess"]

#: The source tree this module belongs to (put first on the child's PYTHONPATH).
REPO_ROOT = Path(__file__).resolve().parents[1]


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment of a ROS child process.

    This domain, loopback only, this tree importable, unbuffered output, one OpenMP thread.
    """
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("ROS_STATIC_PEERS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get(
        "PYTHONPATH", "").split(os.pathsep) if p])
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    env["OMP_NUM_THREADS"] = "1"
    return env


#: Environment variable ``LO-HI``: the ROS domain ids :func:`pick_domain_id` draws from (default
#: 1-101, the ids whose DDS ports stay clear of Linux's ephemeral ports). Parallel test workers
#: get disjoint ranges, so their nodes never share a domain.
DOMAIN_RANGE_ENV = "PROJFUSION_DOMAIN_IDS"
DEFAULT_DOMAIN_RANGE = (1, 101)
_picks = itertools.count(random.SystemRandom().randrange(1 << 16))


def domain_id_range() -> tuple[int, int]:
    """Return the inclusive range of ROS domain ids to draw from (``PROJFUSION_DOMAIN_IDS``)."""
    text = os.environ.get(DOMAIN_RANGE_ENV, "").strip()
    if not text:
        return DEFAULT_DOMAIN_RANGE
    try:
        lo, hi = (int(v) for v in text.split("-"))
    except ValueError:
        raise ValueError(f"{DOMAIN_RANGE_ENV}={text!r}: expected LO-HI, e.g. 1-100") from None
    if not 0 <= lo <= hi <= 232:
        raise ValueError(f"{DOMAIN_RANGE_ENV}={text!r}: expected 0 <= LO <= HI <= 232")
    return lo, hi


def in_domain_range(n: int) -> int:
    """Map any integer ``n`` into :func:`domain_id_range` (reproducible choices stay so)."""
    lo, hi = domain_id_range()
    return lo + int(n) % (hi - lo + 1)


def pick_domain_id() -> int:
    """Pick a ROS_DOMAIN_ID in :func:`domain_id_range`.

    One after another from a random start: the picks of one process never repeat before the
    range is used up (a module's long-lived test node and its later tests), and two processes
    rarely start on the same id.
    """
    return in_domain_range(next(_picks))


class NodeProcess:
    """The calibration node run as a child process.

    ``python -m ros2_projfusion.calibration_node --ros-args --params-file <yaml>``, its output in
    ``log_path``; ``stop()`` sends SIGINT and waits (then kills).
    """

    def __init__(self, params_file: Path, domain_id: int, log_path: Path,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "wb")
        cmd = [sys.executable, "-m", "ros2_projfusion.calibration_node", "--ros-args",
               "--params-file", str(params_file), *extra_args]
        self.proc = subprocess.Popen(cmd, cwd=str(REPO_ROOT), env=ros_env(domain_id),
                                     stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode
