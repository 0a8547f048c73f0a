"""The calibration node's handling of its ROS parameters, as pure functions.

What the node declares (:func:`parameter_description`, :func:`parameter_range`,
:func:`out_of_range_message`), which overrides it ignores (:func:`unknown_overrides`), and how a
``ros2 param set`` reaches the cameras: :func:`split_name` (``front.min_confidence`` → camera
``front``), :func:`changes_by_channel` (which channel a change reaches), :func:`refuse_change`
(why a change is refused, "" when it is not) and :func:`changed_line` (what is logged).

The parameters themselves (names, defaults, checks) are :mod:`ros2_projfusion.params`'. No
rclpy here.
"""
from __future__ import annotations

from typing import Any, Callable, Collection, Iterable, Mapping

from .params import CAMERA_PARAMS, PARAM_SPECS, ParamSpec, PipelineParams, RUNTIME_PARAMS

__all__ = ["SPECS", "ROS_PARAMS", "parameter_description", "parameter_range",
           "out_of_range_message", "unknown_overrides", "unknown_parameter_warning",
           "split_name", "changes_by_channel", "refuse_change", "changed_line"]

#: the node's parameter specifications by ROS name
SPECS = {s.name: s for s in PARAM_SPECS}
#: parameters rclpy itself declares on every node
ROS_PARAMS = frozenset({"use_sim_time", "start_type_description_service"})


def parameter_description(spec: ParamSpec) -> str:
    """Return the description of a parameter's descriptor: its text, unit, when it is read."""
    unit = f" Unit: {spec.unit}." if spec.unit and spec.unit != "-" else ""
    when = "" if spec.runtime else " Read at start-up only."
    return spec.description + unit + when


def parameter_range(spec: ParamSpec) -> tuple[type, float, float] | None:
    """Return the descriptor's range: (int or float, lowest, highest), None when unbounded.

    An integer range for a parameter whose default is an int (not a bool), else a floating
    point one.
    """
    if spec.bounds is None:
        return None
    low, high = spec.bounds
    if isinstance(spec.default, int) and not isinstance(spec.default, bool):
        return int, int(low), int(high)
    return float, float(low), float(high)


def out_of_range_message(name: str, spec: ParamSpec, value: Any) -> str:
    """Return the start-up error of a parameter ``name`` given ``value`` outside its bounds."""
    low, high = spec.bounds
    return f"parameter {name!r}: expected a value in [{low:g}, {high:g}], got {value!r}"


def unknown_overrides(names: Iterable[str], cameras: Collection[str]) -> list[str]:
    """Return the given parameter names the node does not know, sorted.

    Known: the node's parameters, rclpy's own, ``<camera>.<name>`` of every camera.
    """
    known = set(SPECS) | ROS_PARAMS | {f"{c}.{n}" for c in cameras for n in CAMERA_PARAMS}
    return sorted(set(names) - known)


def unknown_parameter_warning(name: str) -> str:
    """Return the warning of an unknown parameter override (it lists the known ones)."""
    return (f"ignoring unknown parameter {name!r} (known: "
            f"{', '.join(s.name for s in PARAM_SPECS)})")


def split_name(name: str, cameras: Collection[str]) -> tuple[str | None, str]:
    """Split a parameter name into its camera and its parameter.

    ``"front.min_confidence"`` → ``("front", "min_confidence")``; a top-level one →
    ``(None, name)``.
    """
    head, _, rest = name.partition(".")
    if head in cameras and rest in CAMERA_PARAMS:
        return head, rest
    return None, name


def changes_by_channel(changes: Iterable[tuple[str, Any]], cameras: Collection[str],
                       channels: Iterable[str],
                       overrides: Callable[[str, str], bool]) -> dict[str, dict[str, Any]]:
    """Sort runtime changes ((ROS name, value) pairs) by the channel they reach.

    A camera's own (``<camera>.<name>``), and top-level ones it does not override
    (``overrides(camera, name)`` false); a top-level change to None reaches none. ``cameras``:
    the names in ``cameras``; ``channels``: the channel keys (``""`` for the single camera).
    Parameters the node does not own (``use_sim_time``) are skipped. ValueError for a
    start-up-only parameter.
    """
    channels = list(channels)
    out: dict[str, dict[str, Any]] = {}
    for full, value in changes:
        camera, name = split_name(full, cameras)
        if name not in SPECS:
            continue  # e.g. use_sim_time: rclpy handles it
        if name not in RUNTIME_PARAMS:
            raise ValueError(f"parameter {full!r} cannot be changed while the node "
                             f"runs (only {', '.join(sorted(RUNTIME_PARAMS))} can); "
                             "restart the node")
        for key in channels:
            mine = camera == key or (camera is None and not overrides(key, name))
            if mine and (camera is not None or value is not None):
                out.setdefault(key, {})[name] = value
    return out


def refuse_change(camera: str, params: PipelineParams, change: Mapping[str, Any],
                  network_missing: bool) -> str:
    """Return why a running channel refuses ``change`` (ROS names → values), "" if it takes it.

    ``params``: the channel's current parameters; ``network_missing``: its refinement runs
    without a network (the node started with ``refine.network: never``, no model loaded).
    """
    if any(v is None for v in change.values()):
        return (f"camera {camera!r}: a per-camera parameter cannot be unset while the node "
                "runs")
    try:
        new = params.replace(**change)
    except ValueError as exc:
        where = f"camera {camera!r}: " if camera else ""
        return where + str(exc)
    if network_missing and new.refine_network != "never" and "refine.network" in change:
        return ("refine.network: the node was started with 'never', so no model is loaded; "
                "restart it with refine.network auto or always")
    return ""


def changed_line(change: Mapping[str, Any]) -> str:
    """Return the log line of a channel's applied changes."""
    return "parameters changed: " + ", ".join(f"{k}={v!r}" for k, v in change.items())
