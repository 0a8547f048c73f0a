"""Adverse conditions of a synthetic frame: ``clear``, ``fog`` and ``night``.

A :class:`Condition` changes how the sensors see the same scene (the scene, its rig and the
rays are those of ``clear``):

* ``fog`` — LiDAR: every return beyond 30 m is lost (the beam is scattered before it comes
  back), and 2 % of all rays return from droplets near the sensor instead: a range of
  ``min_range`` + an exponential of mean 3 m (at most 12 m), intensity uniform in 0..0.08.
  Camera: meteorological visibility 50 m (contrast e^(−3·d/50): 5 % left at 50 m), blended
  towards a fog grey (0.70, 0.71, 0.73); the sky is that grey; a further 15 % of every pixel
  is the grey (global loss of contrast).
* ``night`` — camera: the scene lit at 8 % (sun and ambient), the sky at 3 %, sensor noise
  std 6 (0..255 units, instead of the config's 2): a dark image of low contrast and high
  noise. LiDAR unchanged (an active sensor).
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Condition", "CONDITIONS", "condition"]


@dataclass(frozen=True)
class Condition:
    """How a condition changes the sensors (see the module docstring); ``clear`` changes none.

    LiDAR: ``lidar_range_m`` (returns beyond are dropped, metres; None: the config's range),
    ``clutter_fraction`` (share of rays returning from near clutter), ``clutter_mean_m`` and
    ``clutter_max_m`` (its range beyond ``lidar_min_range``, metres), ``clutter_intensity``
    (upper end of its intensity). Camera: ``visibility_m`` (metres; None: the scene's own
    aerial perspective), ``fog_rgb`` (0..1), ``haze`` (global blend towards ``fog_rgb``),
    ``light_gain`` (scene lighting factor), ``sky_gain``, ``image_noise_std`` (0..255 units;
    None: the config's).
    """

    name: str
    lidar_range_m: float | None = None
    clutter_fraction: float = 0.0
    clutter_mean_m: float = 3.0
    clutter_max_m: float = 12.0
    clutter_intensity: float = 0.08
    visibility_m: float | None = None
    fog_rgb: tuple[float, float, float] = (0.70, 0.71, 0.73)
    haze: float = 0.0
    light_gain: float = 1.0
    sky_gain: float = 1.0
    image_noise_std: float | None = None


CONDITIONS = {
    "clear": Condition("clear"),
    "fog": Condition("fog", lidar_range_m=30.0, clutter_fraction=0.02, visibility_m=50.0,
                     haze=0.15),
    "night": Condition("night", light_gain=0.08, sky_gain=0.03, image_noise_std=6.0),
}


def condition(name: str) -> Condition:
    """Return the :class:`Condition` called ``name`` (clear, fog, night); ValueError else."""
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; use one of {', '.join(CONDITIONS)}")
    return CONDITIONS[name]
