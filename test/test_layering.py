"""Layering: the core never imports ROS, and the ROS shell's offline modules need no ROS.

``projfusion_core`` (the network and the geometry) never imports ROS or the ROS shell, and the
ROS shell's offline modules (everything but the node) import without ROS.

Every module is found by walking the packages (so a new module is checked without a new test)
and checked twice:

* at import time, in one fresh interpreter per package: a ``sys.meta_path`` finder refuses
  every forbidden package and records who asked, so an import that is guarded by
  ``try/except ImportError`` or made by another projfusion_core module counts too;
* statically: every ``import`` / ``from ... import`` statement of the module's source, function
  bodies included (a lazy import is still a dependency), and ``importlib.import_module("...")``
  / ``__import__("...")`` calls with a literal name.
"""
from __future__ import annotations

import ast
import json
import os
from pathlib import Path
import pkgutil
import subprocess
import sys

import pytest

import projfusion_core
import ros2_projfusion

#: ROS 2 packages (rosidl_*: the message generators and runtime); plus, for projfusion_core,
#: the ROS shell itself. rosbags / mcap are plain Python libraries and are not forbidden.
ROS_PACKAGES = ("rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "diagnostic_msgs",
                "builtin_interfaces")
ROS_PREFIXES = ("rosidl_",)
CORE_FORBIDDEN = (*ROS_PACKAGES, "ros2_projfusion")

#: Known layering defects of projfusion_core: module → (the forbidden imports it is allowed,
#: why). An entry allows exactly those names (anything else still fails) and must stay true:
#: the test fails when the module no longer makes them, so that the entry is removed.
KNOWN_CORE_EXCEPTIONS = {}

#: The modules of the ROS shell that need ROS: the node and its per-camera channel. All others
#: (found by walking the package: conversions, sync, pipeline/, params, bags/, replay/, bench/,
#: the node's pure node_* modules, make_bag, ...) run offline, without a ROS install.
SHELL_NODE_MODULES = {"ros2_projfusion.calibration_node", "ros2_projfusion.camera_channel"}
#: conversions and sync must not pull OpenCV in at import time either.
NO_CV2_AT_IMPORT = ("ros2_projfusion.conversions", "ros2_projfusion.sync")


def walk(package) -> list[tuple[str, Path]]:
    """List (module name, source file) of ``package`` and all its submodules.

    Without importing them.
    """
    out = [(package.__name__, Path(package.__file__))]

    def visit(paths, prefix):
        for info in pkgutil.iter_modules(paths):
            name = prefix + info.name
            base = Path(info.module_finder.path) / info.name
            if info.ispkg:
                out.append((name, base / "__init__.py"))
                visit([str(base)], name + ".")
            else:
                out.append((name, base.with_suffix(".py")))

    visit(list(package.__path__), package.__name__ + ".")
    return sorted(out)


CORE = walk(projfusion_core)
SHELL = [(n, p) for n, p in walk(ros2_projfusion) if n not in SHELL_NODE_MODULES]


def is_forbidden(name: str, forbidden: tuple[str, ...]) -> bool:
    top = name.split(".")[0]
    return top in forbidden or top.startswith(ROS_PREFIXES)


# ------------------------------------------------------------------------------ import time
_DRIVER = r'''
import importlib, importlib.abc, json, sys

modules, forbidden, prefixes, watched = json.loads(sys.argv[1])


def matches(name, names):
    top = name.split(".")[0]
    return top in names or (names is forbidden and top.startswith(tuple(prefixes)))


def importer():
    """The module whose code asked for the import (the first frame outside importlib)."""
    f = sys._getframe(2)
    while f is not None:
        name = f.f_globals.get("__name__", "")
        if not (name.startswith("importlib") or name.startswith("_frozen_importlib")):
            return name
        f = f.f_back
    return "?"


class Guard(importlib.abc.MetaPathFinder):
    current = None

    def find_spec(self, name, path=None, target=None):
        if matches(name, forbidden):
            attempts.append({"target": self.current, "importer": importer(), "name": name})
            raise ModuleNotFoundError(f"{name} is forbidden here (layering test)", name=name)
        if matches(name, watched):
            attempts.append({"target": self.current, "importer": importer(), "name": name,
                             "watched": True})
        return None


attempts, errors = [], {}
preloaded = sorted(m for m in sys.modules if matches(m, forbidden) or matches(m, watched))
guard = Guard()
sys.meta_path.insert(0, guard)
for mod in modules:
    guard.current = mod
    try:
        importlib.import_module(mod)
    except BaseException as exc:  # noqa: BLE001 - reported per module
        errors[mod] = f"{type(exc).__name__}: {exc}"
print("LAYERING-RESULT " + json.dumps({"attempts": attempts, "errors": errors,
                                       "preloaded": preloaded}))
'''


def import_report(modules, forbidden, watched=()) -> dict:
    """Import ``modules`` in order in a fresh interpreter that refuses ``forbidden`` packages.

    It also records ``watched`` packages; returns the attempts, the import errors and what was
    loaded before the first import.
    """
    roots = [str(Path(projfusion_core.__file__).parents[1]),
             str(Path(ros2_projfusion.__file__).parents[1])]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        roots + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    arg = json.dumps([list(modules), list(forbidden), list(ROS_PREFIXES), list(watched)])
    run = subprocess.run([sys.executable, "-c", _DRIVER, arg], capture_output=True, text=True,
                         env=env, timeout=300, cwd=roots[0])
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("LAYERING-RESULT ")]
    assert run.returncode == 0 and lines, run.stderr[-3000:]
    report = json.loads(lines[-1][len("LAYERING-RESULT "):])
    assert not report["preloaded"], f"loaded before any import: {report['preloaded']}"
    return report


def attempts_of(report, module, watched=False):
    """Forbidden (or watched) imports asked for while importing ``module`` or by its code."""
    return sorted({a["name"] for a in report["attempts"]
                   if (a["target"] == module or a["importer"] == module)
                   and bool(a.get("watched")) == watched})


@pytest.fixture(scope="module")
def core_report():
    return import_report([n for n, _ in CORE], CORE_FORBIDDEN)


@pytest.fixture(scope="module")
def shell_report():
    names = [n for n, _ in SHELL]
    first = [n for n in NO_CV2_AT_IMPORT if n in names]  # cv2 watched: import these first
    return import_report(first + [n for n in names if n not in first], ROS_PACKAGES,
                         watched=("cv2",))


def _ids(mods):
    return [n for n, _ in mods]


@pytest.mark.parametrize("module", _ids(CORE))
def test_core_module_imports_no_ros(core_report, module):
    assert attempts_of(core_report, module) == [], \
        f"{module} imports ROS / the ROS shell when imported"
    assert module not in core_report["errors"], core_report["errors"][module]


@pytest.mark.parametrize("module,path", CORE, ids=_ids(CORE))
def test_core_module_source_has_no_ros_import(module, path):
    found = static_imports(path, module)
    bad = {n for n in found if is_forbidden(n, CORE_FORBIDDEN)}
    allowed, why = KNOWN_CORE_EXCEPTIONS.get(module, (set(), ""))
    assert bad - allowed == set(), f"{module} imports {sorted(bad - allowed)}"
    assert allowed <= bad, (f"{module} no longer imports {sorted(allowed - bad)}: remove its "
                            f"entry from KNOWN_CORE_EXCEPTIONS ({why})")


def test_known_exceptions_name_real_modules():
    assert set(KNOWN_CORE_EXCEPTIONS) <= set(_ids(CORE))
    assert all(why for _, why in KNOWN_CORE_EXCEPTIONS.values())


def test_every_core_module_is_checked():
    # the walk finds the subpackages' modules too (not only the top level)
    names = set(_ids(CORE))
    assert {"projfusion_core.geometry", "projfusion_core.data.dataset",
            "projfusion_core.models.projfusion", "projfusion_core.refine.windowed"} <= names
    files = {p.resolve() for _, p in CORE}
    on_disk = {p.resolve() for p in Path(projfusion_core.__file__).parent.rglob("*.py")}
    assert on_disk <= files, sorted(map(str, on_disk - files))


@pytest.mark.parametrize("module", _ids(SHELL))
def test_shell_offline_module_imports_no_ros(shell_report, module):
    assert attempts_of(shell_report, module) == [], f"{module} imports ROS when imported"
    assert module not in shell_report["errors"], shell_report["errors"][module]


@pytest.mark.parametrize("module", NO_CV2_AT_IMPORT)
def test_conversions_and_sync_do_not_import_cv2(shell_report, module):
    assert attempts_of(shell_report, module, watched=True) == []


def static_imports(path: Path, module: str) -> set[str]:
    """Absolute names of the modules every import in the source of ``module`` names.

    Relative ones resolved.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)  # (``from pkg import sub``: pkg is enough to judge the layer)
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name)
                       and node.func.id in ("__import__", "import_module")))):
            names.add(node.args[0].value)
    return names


def test_static_scan_sees_lazy_guarded_and_dynamic_imports(tmp_path):
    # the scanner itself, on a source with every kind of import it must see
    src = tmp_path / "probe.py"
    src.write_text("import os\n"
                   "from . import sibling\n"
                   "def f():\n"
                   "    from ros2_projfusion.conversions import image_to_rgb\n"
                   "    try:\n"
                   "        import rclpy.node\n"
                   "    except ImportError:\n"
                   "        pass\n"
                   "    importlib.import_module('sensor_msgs.msg')\n"
                   "    __import__('rosidl_runtime_py')\n")
    found = static_imports(src, "projfusion_core.data.probe")
    assert found == {"os", "projfusion_core.data", "ros2_projfusion.conversions", "rclpy.node",
                     "sensor_msgs.msg", "rosidl_runtime_py"}
    assert {n for n in found if is_forbidden(n, CORE_FORBIDDEN)} == {
        "ros2_projfusion.conversions", "rclpy.node", "sensor_msgs.msg", "rosidl_runtime_py"}
