"""The bags of the offline tools (``replay``, ``make_bag``): reading, writing; no ROS install.

* :mod:`.read`: :func:`open_bag` opens a rosbag2 (sqlite3 / MCAP), ROS 1 or plain MCAP bag and
  iterates its typed messages (:class:`BagReader`, :class:`BagMessage`, :func:`bag_kind`);
* :mod:`.write`: :class:`BagWriter`, a rosbag2 bag (MCAP or sqlite3) written with rosbags;
* :mod:`.messages`: the message type names (``IMAGE``, ...), :func:`normalize_msgtype`, the
  Jazzy typestore and the ``build_*`` helpers that make the node's input messages from numpy;
* :mod:`.tf`: :class:`StaticTfBuffer`, the ``/tf_static`` ground truth of a bag, and
  :class:`TfTimeline`, its ``/tf`` over time (the odometry of motion compensation);
* :mod:`.errors`: :class:`BagError`, the one-line error of every problem with a bag.
"""
from .errors import BagError
from .messages import (build_camera_info, build_header, build_image, build_pointcloud2,
                       build_tf_message, CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, jazzy_typestore,
                       normalize_msgtype, POINTCLOUD2, TF_MESSAGE)
from .read import bag_kind, BagMessage, BagReader, open_bag
from .tf import StaticTfBuffer, TfTimeline
from .write import BagWriter, STORAGE_CHOICES

__all__ = [
    "BagError", "BagMessage", "BagReader", "open_bag", "normalize_msgtype", "bag_kind",
    "IMAGE", "COMPRESSED_IMAGE", "CAMERA_INFO", "POINTCLOUD2", "TF_MESSAGE",
    "STORAGE_CHOICES", "BagWriter", "jazzy_typestore", "build_header", "build_image",
    "build_camera_info", "build_pointcloud2", "build_tf_message", "StaticTfBuffer",
    "TfTimeline",
]
