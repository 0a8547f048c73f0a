"""Launch the ProjFusion calibration node.

    ros2 launch ros2_projfusion calibration.launch.py \
        namespace:=/sensing/front params_file:=/path/to/params.yaml \
        image:=/front/image_raw camera_info:=/front/camera_info points:=/lidar/points

Arguments: ``params_file`` (default: the package's ``config/calibration_node.yaml``, whose
``/**`` section applies under any name and namespace), ``namespace`` (default none),
``node_name`` (default ``projfusion_calibrator``), and ``image`` / ``camera_info`` / ``points``:
remappings of the node's input topics (default: the topics of the params file).
"""
import os
from typing import Any

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "ros2_projfusion"
#: the node's input topics as the shipped params file names them (remapped by the arguments)
INPUT_TOPICS = {"image": "/camera/image_raw", "camera_info": "/camera/camera_info",
                "points": "/lidar/points"}
#: the launch arguments the node is made from
ARGUMENTS = ("params_file", "namespace", "node_name", *INPUT_TOPICS)


def default_params_file() -> str:
    """Return the installed ``share/ros2_projfusion/config/calibration_node.yaml``."""
    return os.path.join(get_package_share_directory(PACKAGE), "config", "calibration_node.yaml")


def node_options(values: dict[str, str]) -> dict[str, Any]:
    """Return the keyword arguments of the node's ``launch_ros.actions.Node``.

    ``values``: the launch arguments (``ARGUMENTS``) as text; an empty topic argument keeps the
    params file's topic (no remapping).
    """
    remaps = [(topic, values[arg]) for arg, topic in INPUT_TOPICS.items() if values.get(arg)]
    return {"package": PACKAGE, "executable": "calibration_node", "name": values["node_name"],
            "namespace": values["namespace"], "parameters": [values["params_file"]],
            "remappings": remaps, "output": "screen", "emulate_tty": True}


def _node(context: Any, *_: Any, **__: Any) -> list:
    values = {arg: LaunchConfiguration(arg).perform(context) for arg in ARGUMENTS}
    return [Node(**node_options(values))]


def generate_launch_description() -> LaunchDescription:
    """Return the description: the arguments, and the node made from them when launched."""
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params_file(),
                              description="the node's params file"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
        DeclareLaunchArgument("node_name", default_value="projfusion_calibrator",
                              description="node name"),
        *(DeclareLaunchArgument(arg, default_value="",
                                description=f"remap the {arg} input ({topic}) to this topic")
          for arg, topic in INPUT_TOPICS.items()),
        OpaqueFunction(function=_node),
    ])
