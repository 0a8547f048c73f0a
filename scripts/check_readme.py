"""Run the README's shell commands as a new user would, and say which fail.

Every fenced ``bash`` (or ``sh``) block of the README is run in a NEW ``bash`` (``set -e``)
from a clone of the repository, as a user pasting it into a new terminal: no virtual
environment active, the working directory the clone. Commands are skipped, with the reason
printed, when they

* need ``../shared`` (the reference data) and the clone has none beside it;
* need a ROS install (``ros2``, ``colcon``) that is not on the PATH;
* run until stopped (the node, ``projfusion-play``, ``ros2 run`` / ``launch``): these and the
  rest of their block are skipped unless ``--live``, which runs each for ``--live-seconds``
  and then stops it with SIGINT (a background one is stopped after the block);
* match a ``--skip`` pattern.

Run::

    python scripts/check_readme.py                       # this checkout
    python scripts/check_readme.py --clone /tmp/fresh    # a fresh clone (git clone . /tmp/fresh)
    python scripts/check_readme.py --live --live-seconds 90
    python scripts/check_readme.py --list                # what would run or be skipped, and why
    python scripts/check_readme.py --verbose             # also the output of the blocks that pass

The ROS commands get a ROS domain of their own (``ROS_DOMAIN_ID``, from ``--domain-id`` or
drawn in 180–230) and discovery on this host only. Exit codes: 0 every command that ran
passed, 1 a command failed (named, with the tail of its output), 2 bad arguments or no
commands in the README.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
import os
from pathlib import Path
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from typing import Iterable, Sequence

ROOT = Path(__file__).resolve().parents[1]
#: commands that run until they are stopped
LONG_RUNNING = ("calibration_node", "projfusion-play")
LONG_RUNNING_ROS = ("run", "launch")   # ros2 run / ros2 launch
#: tools a ROS install brings (the pip wheels do not)
ROS_TOOLS = ("ros2", "colcon")
_FENCE = re.compile(r"^```(\w*)\s*$")


@dataclass(frozen=True)
class Command:
    """One shell command of the README: its block (1-based), its text, its first word."""

    block: int
    text: str

    @property
    def background(self) -> bool:
        """Tell whether it ends with ``&`` (runs in the background)."""
        return self.text.rstrip().endswith("&") and not self.text.rstrip().endswith("&&")

    @property
    def words(self) -> list[str]:
        """Return its words, leading ``NAME=value`` assignments left out."""
        words = self.text.replace("&", " ").replace(";", " ; ").split()
        while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S*", words[0]):
            words.pop(0)
        return words

    @property
    def program(self) -> str:
        """Return the program it runs (the first word), "" for none."""
        words = self.words
        return words[0] if words else ""


@dataclass(frozen=True)
class Step:
    """A command and what is done with it: ``run`` or ``skip`` (with the reason)."""

    command: Command
    action: str
    reason: str = ""


def strip_comment(line: str) -> str:
    """Return ``line`` without its trailing comment (a ``#`` outside quotes, after a space)."""
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def blocks(text: str, languages: Iterable[str] = ("bash", "sh")) -> list[list[str]]:
    r"""Return the fenced shell blocks of a Markdown text, each as its commands.

    Continued lines (ending with ``\``) are joined; comments and blank lines are dropped;
    blocks of other languages (``text``, ``yaml``, ...) are left out.
    """
    out: list[list[str]] = []
    fence_lang: str | None = None      # the open fence's language; None outside a fence
    current: list[str] = []
    pending = ""
    for line in text.splitlines():
        fence = _FENCE.match(line.strip())
        if fence_lang is None:
            if fence:
                fence_lang, current, pending = fence.group(1), [], ""
            continue
        if line.strip() == "```":
            if fence_lang in languages:
                if pending.strip():
                    current.append(re.sub(r"\s+", " ", pending.strip()))
                out.append(current)
            fence_lang = None
            continue
        if fence_lang not in languages:
            continue
        code = strip_comment(line)
        if code.endswith("\\"):
            pending += code[:-1] + " "
            continue
        code = (pending + code).strip()
        pending = ""
        if code:
            current.append(re.sub(r"\s+", " ", code))
    return out


def commands(text: str) -> list[Command]:
    """Return every command of the README's shell blocks, in order."""
    return [Command(i, c) for i, block in enumerate(blocks(text), 1) for c in block]


def is_long_running(cmd: Command) -> bool:
    """Tell whether ``cmd`` runs until stopped (the node, the player, ros2 run / launch)."""
    words = cmd.words
    if not words:
        return False
    name = os.path.basename(words[0])
    if name in LONG_RUNNING:
        return True
    return name == "ros2" and len(words) > 1 and words[1] in LONG_RUNNING_ROS


def plan(cmds: Sequence[Command], clone: Path, live: bool = False,
         skip_patterns: Sequence[str] = (), path: str | None = None) -> list[Step]:
    """Decide, for every command, whether it runs or why it is skipped.

    ``clone``: the folder the commands run in (``../shared`` is looked for beside it);
    ``path``: the PATH the ROS tools are looked for on (default: this process's).
    """
    shared = (Path(clone) / ".." / "shared").resolve()
    has_shared = shared.is_dir()
    steps: list[Step] = []
    stopped_block: dict[int, str] = {}   # block -> the long-running command skipped in it
    for cmd in cmds:
        if cmd.block in stopped_block:
            steps.append(Step(cmd, "skip", f"after the skipped long-running command "
                                           f"{stopped_block[cmd.block]!r} of this block"))
            continue
        pattern = next((p for p in skip_patterns if re.search(p, cmd.text)), None)
        if pattern is not None:
            steps.append(Step(cmd, "skip", f"matches --skip {pattern!r}"))
        elif "../shared" in cmd.text and not has_shared:
            steps.append(Step(cmd, "skip", f"needs ../shared (the reference data, "
                                           f"docs/data.md): {shared} is absent"))
        elif cmd.program in ROS_TOOLS and shutil.which(cmd.program, path=path) is None:
            steps.append(Step(cmd, "skip", f"needs a ROS 2 install: {cmd.program!r} is not "
                                           "on the PATH"))
        elif is_long_running(cmd) and not live:
            stopped_block[cmd.block] = cmd.program
            steps.append(Step(cmd, "skip", "long-running (runs until stopped); --live runs "
                                           "it for --live-seconds"))
        else:
            steps.append(Step(cmd, "run"))
    return steps


def _live(cmd: Command, seconds: float) -> str:
    """Return ``cmd`` stopped with SIGINT after ``seconds`` (its 124 counts as success)."""
    text = cmd.text.rstrip()
    if cmd.background:
        return f"timeout -s INT {seconds + 15:g} {text[:-1].rstrip()} &"
    return f"{{ timeout -s INT {seconds:g} {text} || [ $? -eq 124 ]; }}"


def block_script(steps: Sequence[Step], marks: Path, live_seconds: float) -> str:
    """Return the bash script of one block's commands that run; each writes its index first."""
    lines = ["set -e"]
    for i, step in enumerate(steps):
        if step.action != "run":
            continue
        text = _live(step.command, live_seconds) if is_long_running(step.command) \
            else step.command.text
        lines += [f"echo {i} > '{marks}'", text]
    return "\n".join(lines) + "\n"


def new_shell_env(domain_id: int) -> dict[str, str]:
    """Return the environment of a new terminal: no virtual environment active.

    The ROS commands get ``domain_id`` and discovery on this host only.
    """
    env = dict(os.environ)
    venv = env.pop("VIRTUAL_ENV", "")
    env.pop("PYTHONHOME", None)
    parts = [p for p in env.get("PATH", "").split(os.pathsep)
             if p and not (venv and Path(p) == Path(venv) / "bin")]
    env["PATH"] = os.pathsep.join(parts)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_LOCALHOST_ONLY"] = "1"
    env.pop("PS1", None)
    return env


def _stop_group(proc: subprocess.Popen) -> None:
    """Stop what the block left running (its background jobs): SIGINT, then SIGKILL."""
    try:
        pgid = os.getpgid(proc.pid)
    except ProcessLookupError:
        return
    for sig, wait_s in ((signal.SIGINT, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue


def run_block(steps: Sequence[Step], clone: Path, env: dict[str, str], timeout_s: float,
              live_seconds: float) -> tuple[int, Step | None, str]:
    """Run one block's commands in a new bash; return (exit code, failed step, output tail)."""
    with tempfile.TemporaryDirectory(prefix="check_readme_") as tmp:
        marks = Path(tmp) / "mark"
        script = block_script(steps, marks, live_seconds)
        log = Path(tmp) / "log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(["bash", "-c", script], cwd=clone, env=env, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True)
            try:
                rc = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                rc = 124
            finally:
                _stop_group(proc)
        tail = log.read_text(errors="replace")[-6000:]
        if rc == 0:
            return 0, None, tail
        try:
            failed = steps[int(marks.read_text().strip())]
        except (OSError, ValueError, IndexError):
            failed = None
        return rc, failed, tail


def main(argv: Sequence[str] | None = None) -> int:
    """Check the README's commands; return the exit code."""
    p = argparse.ArgumentParser(prog="check_readme.py", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--readme", type=Path, default=None,
                   help="the Markdown file (default: README.md of the clone)")
    p.add_argument("--clone", type=Path, default=ROOT,
                   help="the clone the commands run in (a fresh one: git clone . DIR)")
    p.add_argument("--live", action="store_true",
                   help="also run the long-running commands, each for --live-seconds")
    p.add_argument("--live-seconds", type=float, default=60.0, metavar="S",
                   help="how long a long-running command runs before SIGINT")
    p.add_argument("--skip", action="append", default=[], metavar="REGEX",
                   help="skip the commands this regular expression finds (repeatable)")
    p.add_argument("--timeout", type=float, default=1800.0, metavar="S",
                   help="the most seconds one block may run")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID of the commands (default: drawn in 180-230)")
    p.add_argument("--list", action="store_true", help="print the plan; run nothing")
    p.add_argument("--verbose", action="store_true",
                   help="print the tail of every block's output, not only of a failing one")
    args = p.parse_args(argv)
    clone = args.clone.resolve()
    readme = args.readme or clone / "README.md"
    if not clone.is_dir():
        print(f"check_readme: --clone {clone}: not a folder", file=sys.stderr)
        return 2
    try:
        cmds = commands(readme.read_text(encoding="utf-8"))
    except OSError as exc:
        print(f"check_readme: cannot read {readme}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for pattern in args.skip:
        try:
            re.compile(pattern)
        except re.error as exc:
            print(f"check_readme: --skip {pattern!r}: {exc}", file=sys.stderr)
            return 2
    if not cmds:
        print(f"check_readme: no bash blocks in {readme}", file=sys.stderr)
        return 2
    env = new_shell_env(args.domain_id if args.domain_id is not None
                        else random.randint(180, 230))
    steps = plan(cmds, clone, args.live, args.skip, path=env["PATH"])
    ran = skipped = 0
    for block in sorted({s.command.block for s in steps}):
        mine = [s for s in steps if s.command.block == block]
        for s in mine:
            if s.action == "skip":
                skipped += 1
                print(f"SKIP [block {block}] {s.command.text}\n     reason: {s.reason}")
            else:
                print(f"RUN  [block {block}] {s.command.text}")
        if args.list or not any(s.action == "run" for s in mine):
            continue
        rc, failed, tail = run_block(mine, clone, env, args.timeout, args.live_seconds)
        ran += sum(1 for s in mine if s.action == "run")
        if rc != 0:
            what = failed.command.text if failed is not None else "(the block)"
            print(f"FAIL [block {block}] exit {rc}: {what}\n--- output (tail) ---\n{tail}",
                  file=sys.stderr)
            return 1
        print(f"ok   [block {block}]")
        if args.verbose:
            print(f"--- output (tail) ---\n{tail}")
    if args.list:
        print(f"{len(steps) - skipped} to run, {skipped} to skip")
    else:
        print(f"check_readme: {ran} commands passed, {skipped} skipped (reasons above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
