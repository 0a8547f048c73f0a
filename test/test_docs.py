"""The documentation cannot drift: the generated parameter page, the README and its commands.

* ``docs/parameters.md`` is what ``scripts/param_docs.py`` generates from ``PARAM_SPECS``, and
  ``--check`` fails, naming the parameter, when a description, default or range changed
  without regenerating;
* the README stays a page for users (short lines, the two commands on its first screen, no
  lab notebook), defines L1 / L2 as the code computes them and links to pages that exist;
* every command the README names is an entry point of ``setup.py`` (or a script here) whose
  ``--help`` works, and ``scripts/check_readme.py`` skips what it must, with the reason, runs
  each block in a new shell and fails on a failing command.
"""
from __future__ import annotations

import ast
from concurrent.futures import ThreadPoolExecutor
import dataclasses
import importlib.util
import os
from pathlib import Path
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGE = ROOT / "docs" / "parameters.md"
#: programs a README command may run that are not this package's (shell, coreutils, ROS tools)
SHELL_PROGRAMS = {".", "source", "cd", "cat", "kill", "rm", "mkdir", "ls", "export", "git",
                  "ros2", "colcon", "python", "bash", "torchrun"}
#: entry points without an argparse parser (rclpy parses the node's --ros-args arguments)
NO_HELP = {"calibration_node"}


def _load(name: str):
    """Import ``scripts/<name>.py`` as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def param_docs():
    return _load("param_docs")


@pytest.fixture(scope="module")
def check_readme():
    return _load("check_readme")


def _entry_points() -> dict[str, str]:
    """Return setup.py's console scripts: ``{name: "module:function"}`` (read, not run)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    items = [ast.literal_eval(e) for e in value.elts]
                    return {n.strip(): t.strip() for n, t in (i.split("=", 1) for i in items)}
    raise AssertionError("setup.py: no console_scripts")


# ---------------------------------------------------------------------- parameters.md
def test_parameter_page_is_current():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "param_docs.py"), "--check"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_parameter_page_lists_every_parameter_with_its_default(param_docs):
    from ros2_projfusion.params import PARAM_SPECS
    text = PAGE.read_text(encoding="utf-8")
    for spec in PARAM_SPECS:
        heading = f"### `{spec.name}`"
        assert heading in text, spec.name
        facts = text.split(heading, 1)[1].split("\n\n", 2)[1]
        assert f"default `{param_docs.format_value(spec.default)}`" in facts, spec.name
        assert ("runtime" if spec.runtime else "start-up") in facts, spec.name


@pytest.mark.parametrize("change", [
    ("min_confidence", {"description": "A different meaning."}),
    ("refine.window_size", {"default": 21}),
    ("sync.slop_s", {"bounds": (0.0, 5.0)}),
    ("publish_overlay", {"runtime": False}),
])
def test_check_names_a_parameter_changed_without_regenerating(param_docs, tmp_path, capsys,
                                                              change):
    from ros2_projfusion.params import PARAM_SPECS
    name, fields = change
    modified = [dataclasses.replace(s, **fields) if s.name == name else s for s in PARAM_SPECS]
    assert param_docs.check(PAGE, PARAM_SPECS) == []
    stale = param_docs.check(PAGE, modified)
    assert stale and all(repr(name) in line for line in stale), stale
    # the command line: the page on disk against the changed table fails, naming it ...
    page = tmp_path / "parameters.md"
    page.write_text(PAGE.read_text(encoding="utf-8"), encoding="utf-8")
    assert param_docs.main(["--check", "--out", str(page)], specs=modified) == 1
    assert repr(name) in capsys.readouterr().err
    # ... and passes once regenerated from it
    assert param_docs.main(["--out", str(page)], specs=modified) == 0
    assert param_docs.main(["--check", "--out", str(page)], specs=modified) == 0


def test_check_names_added_and_removed_parameters(param_docs):
    from ros2_projfusion.params import PARAM_SPECS, ParamSpec
    extra = ParamSpec("refine.new_knob", "refine_new_knob", 1.0, "m", "A new knob.")
    assert any("'refine.new_knob'" in s and "missing" in s
               for s in param_docs.check(PAGE, [*PARAM_SPECS, extra]))
    assert any("'steps'" in s and "not in PARAM_SPECS" in s
               for s in param_docs.check(PAGE, [s for s in PARAM_SPECS if s.name != "steps"]))


# ---------------------------------------------------------------------- README
def test_readme_is_a_short_page_for_users():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, len(lines)
    long = [(i, len(line)) for i, line in enumerate(lines, 1) if len(line) > 100]
    assert not long, f"lines over 100 characters: {long}"
    first_screen = "\n".join(lines[:60])
    assert "bash scripts/demo.sh" in first_screen and "bash scripts/test.sh" in first_screen
    history = [line for line in lines
               if re.search(r"this session|\bissue \d+|footnote|(?<!⁻)[¹²³⁴⁵⁶⁷⁸⁹]", line)]
    assert not history, history
    assert ". .venv/bin/activate" in "\n".join(lines), "the README must say to activate .venv"


def test_readme_links_resolve():
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    assert any(t.startswith("docs/") for t in targets)
    missing = [t for t in targets if "://" not in t and not (ROOT / t).exists()]
    assert not missing, missing
    for page in ("parameters", "ros_interface", "evaluation", "data", "tuning", "training"):
        assert f"docs/{page}.md" in targets, page


def test_readme_success_criteria_are_the_codes():
    """L1 / L2 as the README defines them are what calibration_errors computes."""
    from projfusion_core.geometry import calibration_errors
    text = " ".join(README.read_text(encoding="utf-8").split())
    m1 = re.search(r"\*\*L1\*\*: rotation RMSE < ([\d.]+)° and translation RMSE < ([\d.]+) cm",
                   text)
    m2 = re.search(r"\*\*L2\*\*: < ([\d.]+)° and < ([\d.]+) cm", text)
    assert m1 and m2, "the README must define L1 and L2"
    for key, m in (("L1", m1), ("L2", m2)):
        rot_deg, trans_cm = float(m.group(1)), float(m.group(2))
        for drot, dtrans, inside in ((0.99, 0.99, True), (1.01, 0.5, False),
                                     (0.5, 1.01, False)):
            T = np.eye(4)
            a = np.radians(rot_deg * drot)   # about z: the Euler angles are (0, 0, a)
            T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
            T[0, 3] = trans_cm * dtrans / 100.0
            assert bool(calibration_errors(T, np.eye(4))[key][0]) is inside, (key, drot, dtrans)


def _readme_programs(check_readme) -> set[str]:
    text = README.read_text(encoding="utf-8")
    programs = {c.program for c in check_readme.commands(text)}
    programs |= set(re.findall(r"\b(projfusion-[a-z][a-z-]*[a-z])\b", text))
    programs |= set(re.findall(r"`(make_bag|replay|calibration_node)\b", text))
    return programs


def test_readme_commands_exist(check_readme):
    entry_points = _entry_points()
    programs = _readme_programs(check_readme)
    assert {"make_bag", "projfusion-play", "calibration_node", "replay"} <= programs
    unknown = sorted(p for p in programs if p not in entry_points and p not in SHELL_PROGRAMS
                     and not (ROOT / p).is_file())
    assert not unknown, f"README commands that are neither entry points nor files: {unknown}"
    text = README.read_text(encoding="utf-8")
    for script in re.findall(r"\b(scripts/[\w./-]+\.(?:sh|py))\b", text):
        assert (ROOT / script).is_file(), script


def test_readme_command_options_parse(check_readme):
    """Every README command of an entry point with an argparse parser parses (no stale option)."""
    entry_points = _entry_points()
    checked = set()
    for cmd in check_readme.commands(README.read_text(encoding="utf-8")):
        if cmd.program not in entry_points or cmd.program in NO_HELP:
            continue
        module_name = entry_points[cmd.program].split(":")[0]
        module = importlib.import_module(module_name)
        build = getattr(module, "build_parser", None)
        assert build is not None, f"{module_name} has no build_parser to check {cmd.text!r}"
        argv = shlex.split(cmd.text.rstrip("& "))[1:]
        try:
            build().parse_args(argv)
        except SystemExit as exc:
            raise AssertionError(f"README command {cmd.text!r} does not parse: exit {exc}")
        checked.add(cmd.program)
    assert {"make_bag", "replay", "projfusion-play"} <= checked, checked


def test_readme_entry_points_answer_help(check_readme):
    """``--help`` of every entry point the README names: exit 0 and a usage line.

    The venv's binary where it is installed; an entry point added to setup.py since the venv
    was made runs as ``python -c`` of its ``module:function``. The node's ``--help`` prints its
    usage and every parameter instead of starting.
    """
    from ros2_projfusion.params import PARAM_SPECS
    entry_points = _entry_points()
    bindir = Path(sys.executable).parent
    jobs = {}
    for name in sorted(_readme_programs(check_readme) & set(entry_points)):
        module, func = entry_points[name].split(":")
        if (bindir / name).is_file():
            jobs[name] = [str(bindir / name), "--help"]
        else:
            jobs[name] = [sys.executable, "-c", f"import sys; sys.argv = ['{name}', '--help']; "
                          f"from {module} import {func}; sys.exit({func}())"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))

    def run(cmd):
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env,
                              cwd=ROOT)
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = dict(zip(jobs, pool.map(run, jobs.values())))
    for name, proc in results.items():
        out = proc.stdout + proc.stderr
        assert proc.returncode == 0, f"{name} --help: exit {proc.returncode}\n{out[-2000:]}"
        assert "usage:" in out, f"{name} --help printed no usage:\n{out[-2000:]}"
    node = results["calibration_node"].stdout
    assert all(f"  {spec.name} = " in node for spec in PARAM_SPECS), node


# ---------------------------------------------------------------------- check_readme.py
def test_check_readme_plan_skips_with_reasons(check_readme, tmp_path):
    clone = tmp_path / "clone"   # no ../shared beside it
    clone.mkdir()
    cmds = check_readme.commands(README.read_text(encoding="utf-8"))
    steps = {s.command.text: s for s in check_readme.plan(cmds, clone, path="/nonexistent")}
    shared = [s for t, s in steps.items() if "../shared" in t]
    assert shared and all(s.action == "skip" and "../shared" in s.reason for s in shared)
    node = [s for t, s in steps.items() if t.startswith("calibration_node")]
    assert node and all(s.action == "skip" and s.reason for s in node)
    assert steps["bash scripts/demo.sh"].action == "run"
    live = {s.command.text: s for s in check_readme.plan(cmds, clone, live=True)}
    assert all(live[s.command.text].action == "run" for s in node)
    # with ../shared beside the clone the KITTI command runs
    (tmp_path / "shared").mkdir()
    assert all(s.action == "run" for s in check_readme.plan([s.command for s in shared], clone))


def test_check_readme_parses_blocks():
    mod = _load("check_readme")
    text = ("intro\n```bash\n. .venv/bin/activate   # first\nmake_bag out \\\n"
            "    --synthetic 2  # two\n\n# a comment\necho '# not a comment'\n```\n"
            "```text\nnot a command\n```\n```yaml\nkey: 1\n```\n```sh\ntrue\n```\n")
    assert mod.blocks(text) == [[". .venv/bin/activate", "make_bag out --synthetic 2",
                                 "echo '# not a comment'"], ["true"]]


def test_check_readme_runs_blocks_in_new_shells(check_readme, tmp_path, capsys, monkeypatch):
    readme = tmp_path / "README.md"
    monkeypatch.setenv("VIRTUAL_ENV", str(tmp_path / "venv"))   # a new shell has none active
    readme.write_text('```bash\nexport FOO=1\ntest -z "$VIRTUAL_ENV"\necho a > made.txt\n```\n'
                      '```bash\ntest -z "$FOO"   # a new shell\ntest -f made.txt\n```\n')
    assert check_readme.main(["--readme", str(readme), "--clone", str(tmp_path)]) == 0
    readme.write_text("```bash\ntrue\n```\n```bash\necho one\nfalse   # fails\necho never\n```\n")
    assert check_readme.main(["--readme", str(readme), "--clone", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "FAIL [block 2]" in err and ": false" in err
    assert check_readme.main(["--readme", str(readme), "--clone", str(tmp_path),
                              "--skip", "^false"]) == 0
    assert "matches --skip" in capsys.readouterr().out
