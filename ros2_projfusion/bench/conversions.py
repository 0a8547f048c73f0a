"""The ROS-side conversions' benchmark: one KITTI-sized PointCloud2, Image and its rectification."""
from __future__ import annotations

from .inputs import (camera_info_message, CLOUD_POINTS, image_message, pointcloud2_message,
                     synthetic_cloud, synthetic_image)
from .machine import timed


def bench_conversions(repeats: int, warmup: int) -> dict:
    """ROS-side conversions of one KITTI-sized frame (config independent)."""
    from ..conversions import Rectifier, image_to_rgb, pointcloud2_to_xyzi
    cloud_msg = pointcloud2_message(synthetic_cloud())
    img_msg = image_message(synthetic_image())
    rect = Rectifier(camera_info_message())
    rgb = image_to_rgb(img_msg)
    out = {"pointcloud2_to_xyzi": timed(lambda: pointcloud2_to_xyzi(cloud_msg), repeats, warmup),
           "image_to_rgb": timed(lambda: image_to_rgb(img_msg), repeats, warmup),
           "rectify": timed(lambda: rect.rectify(rgb), repeats, warmup)}
    assert pointcloud2_to_xyzi(cloud_msg).shape == (CLOUD_POINTS, 4)
    return out
