"""The launch file performed as far as the node it starts: name, namespace, remaps, params file.

``launch/calibration.launch.py`` is loaded with stand-ins of the few ``launch``, ``launch_ros``
and ``ament_index_python`` classes it uses (those packages come with ROS, not as pip wheels),
put in ``sys.modules`` for this test only. Its description is generated, the launch arguments
are set as ``ros2 launch ... name:=value`` sets them (over the declared defaults), and its
``OpaqueFunction`` is performed: the ``Node`` action it returns is checked against what the
arguments asked for. (``test_colcon.py`` builds the description with the real packages where
they are installed.)
"""
from __future__ import annotations

import importlib.util
import inspect
import sys
import types

from conftest import REPO_ROOT
import pytest

LAUNCH_FILE = REPO_ROOT / "launch" / "calibration.launch.py"
SHARE = "/opt/ros_test/share/ros2_projfusion"


class LaunchDescription:
    """``launch.LaunchDescription``: its entities."""

    def __init__(self, initial_entities=None):
        self.entities = list(initial_entities or [])


class DeclareLaunchArgument:
    """``launch.actions.DeclareLaunchArgument``."""

    def __init__(self, name, *, default_value=None, description="", choices=None):
        self.name, self.default_value, self.description = name, default_value, description


class OpaqueFunction:
    """``launch.actions.OpaqueFunction``."""

    def __init__(self, *, function, args=None, kwargs=None):
        self.function, self.args, self.kwargs = function, args or [], kwargs or {}

    def execute(self, context):
        """Call the function as launch does: ``function(context, *args, **kwargs)``."""
        return self.function(context, *self.args, **self.kwargs)


class LaunchConfiguration:
    """``launch.substitutions.LaunchConfiguration``."""

    def __init__(self, variable_name, default=None):
        self.name, self.default = variable_name, default

    def perform(self, context):
        if self.name not in context.launch_configurations:
            raise KeyError(f"launch configuration {self.name!r} is not set")
        return context.launch_configurations[self.name]


class Node:
    """``launch_ros.actions.Node``: only the keyword arguments it takes (a typo is a TypeError)."""

    def __init__(self, *, executable, package=None, name=None, namespace=None, exec_name=None,
                 parameters=None, remappings=None, ros_arguments=None, arguments=None,
                 output="log", emulate_tty=False):
        self.options = {k: v for k, v in locals().items() if k != "self"}


class Context:
    """``launch.LaunchContext``: the launch configurations."""

    def __init__(self, configurations):
        self.launch_configurations = dict(configurations)


def get_package_share_directory(package):
    if package != "ros2_projfusion":
        raise LookupError(f"package {package!r} not found")
    return SHARE


def _module(name, **attrs):
    mod = types.ModuleType(name)
    mod.__dict__.update(attrs)
    return mod


@pytest.fixture
def launch_file(monkeypatch):
    """Return the launch file as a module, imported with the stand-ins."""
    stand_ins = {
        "launch": _module("launch", LaunchDescription=LaunchDescription),
        "launch.actions": _module("launch.actions", DeclareLaunchArgument=DeclareLaunchArgument,
                                  OpaqueFunction=OpaqueFunction),
        "launch.substitutions": _module("launch.substitutions",
                                        LaunchConfiguration=LaunchConfiguration),
        "launch_ros": _module("launch_ros"),
        "launch_ros.actions": _module("launch_ros.actions", Node=Node),
        "ament_index_python": _module("ament_index_python"),
        "ament_index_python.packages": _module(
            "ament_index_python.packages",
            get_package_share_directory=get_package_share_directory),
    }
    for name, mod in stand_ins.items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("calibration_launch_under_test", LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def launch(mod, **arguments):
    """Perform the description with ``arguments`` (``name:=value``); return its Node actions.

    The declared defaults first, then the given arguments; an undeclared one is an error, as
    in ``ros2 launch``.
    """
    desc = mod.generate_launch_description()
    declared = {e.name: e.default_value for e in desc.entities
                if isinstance(e, DeclareLaunchArgument)}
    unknown = set(arguments) - set(declared)
    assert not unknown, f"not declared by the launch file: {sorted(unknown)}"
    context = Context({**declared, **arguments})
    opaque = [e for e in desc.entities if isinstance(e, OpaqueFunction)]
    assert len(opaque) == 1, desc.entities
    nodes = opaque[0].execute(context)
    assert all(isinstance(n, Node) for n in nodes), nodes
    return nodes


def test_the_default_launch_starts_the_node_with_the_installed_params_file(launch_file):
    (node,) = launch(launch_file)
    o = node.options
    assert (o["package"], o["executable"]) == ("ros2_projfusion", "calibration_node")
    assert (o["name"], o["namespace"]) == ("projfusion_calibrator", "")
    assert o["parameters"] == [f"{SHARE}/config/calibration_node.yaml"]
    assert o["remappings"] == []          # the params file's topics
    assert o["output"] == "screen"


def test_the_arguments_name_place_remap_and_configure_the_node(launch_file):
    (node,) = launch(launch_file, namespace="/sensing/front", node_name="cal_front",
                     params_file="/etc/projfusion/front.yaml", image="/front/image_raw",
                     points="/lidar_top/points")
    o = node.options
    assert (o["name"], o["namespace"]) == ("cal_front", "/sensing/front")
    assert o["parameters"] == ["/etc/projfusion/front.yaml"]
    # from the topic the node subscribes (the shipped params file's) to the one asked for;
    # camera_info not given: not remapped
    assert sorted(o["remappings"]) == [("/camera/image_raw", "/front/image_raw"),
                                       ("/lidar/points", "/lidar_top/points")]
    (node,) = launch(launch_file, camera_info="/front/camera_info")
    assert node.options["remappings"] == [("/camera/camera_info", "/front/camera_info")]


def test_every_declared_argument_reaches_the_node(launch_file):
    """Each declared argument is read by the node's options (none declared for nothing)."""
    desc = launch_file.generate_launch_description()
    declared = [e.name for e in desc.entities if isinstance(e, DeclareLaunchArgument)]
    assert sorted(declared) == sorted(launch_file.ARGUMENTS)
    base = launch(launch_file)[0].options
    for name in declared:
        changed = launch(launch_file, **{name: "/x_" + name})[0].options
        assert changed != base, f"argument {name!r} changes nothing"
    assert set(inspect.signature(launch_file.node_options).parameters) == {"values"}
