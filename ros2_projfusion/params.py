"""Parameters of the calibration node, shared by the live node and the offline replay runner.

One table (:data:`PARAM_SPECS`) names every parameter with its default, unit, description and
whether it may change while the node runs. The node declares exactly these parameters; the
replay runner reads the same ROS params file with :func:`load_params_file`:

.. code-block:: yaml

    projfusion_calibrator:        # or "/**" (all nodes), or "/<namespace>/projfusion_calibrator"
      ros__parameters:
        steps: 3
        sync:
          slop_s: 0.05

No rclpy import here: this module is pure Python (PyYAML, numpy).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path
import re
from typing import Any, Mapping

import numpy as np

from projfusion_core.hardware import PRECISION_NAMES
from projfusion_core.rotations import matrix_from_quaternion_np

__all__ = ["NODE_NAME", "ParamSpec", "PARAM_SPECS", "RUNTIME_PARAMS", "CAMERA_PARAMS",
           "PipelineParams", "camera_params", "pose_matrix", "load_params_file",
           "load_camera_params_file", "DEFAULT_INITIAL_EXTRINSIC"]

#: The node's name (and the params-file section it reads).
NODE_NAME = "projfusion_calibrator"

#: LiDAR at the camera's origin, axes rotated from a LiDAR/body frame (x forward, y left, z up)
#: to the camera optical frame (x right, y down, z forward): x y z qx qy qz qw.
DEFAULT_INITIAL_EXTRINSIC = (0.0, 0.0, 0.0, 0.5, -0.5, 0.5, 0.5)

#: Parameters a params file may also carry that the pipeline does not use.
_IGNORED_KEYS = frozenset({"use_sim_time", "start_type_description_service"})

QOS_CHOICES = ("best_effort", "reliable")
PRECISION_CHOICES = ("auto", *PRECISION_NAMES)
REFINE_NETWORK_CHOICES = ("auto", "always", "never")
#: the evidence pyramids (``projfusion_core.refine.windowed.PYRAMIDS``)
REFINE_PYRAMID_CHOICES = ("angular", "pixel")
#: motion compensation of a sweeping LiDAR (``projfusion_core.motion``)
MOTION_COMPENSATION_CHOICES = ("off", "registration", "tf")
#: sweep directions (``projfusion_core.motion.DIRECTIONS``)
SWEEP_DIRECTION_CHOICES = ("cw", "ccw")
#: where in its sweep a cloud's header stamp is (``projfusion_core.compensation.STAMP_POSITIONS``)
STAMP_POSITION_CHOICES = ("start", "middle", "end")


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: ROS name (dotted for nested ones), dataclass field, default, docs."""

    name: str
    attr: str
    default: Any
    unit: str
    description: str
    runtime: bool = False  # may be changed while the node runs (ros2 param set)
    #: (lowest, highest) allowed value, inclusive: the ROS descriptor's range and a check here
    bounds: tuple[float, float] | None = None
    #: one value for the whole node (one model, one LiDAR); False: ``<camera>.<name>`` may
    #: override it per camera when ``cameras`` lists several
    node_wide: bool = False
    #: element type of a list parameter
    item_type: type = float


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("cameras", "cameras", [], "",
              "Names of the cameras this node calibrates against the one LiDAR (one model, one "
              "point cloud subscription); each needs <name>.image_topic, "
              "<name>.camera_info_topic and a start (<name>.initial_extrinsic, "
              "<name>.initial_extrinsic_file or <name>.initial_extrinsic_from_tf), and may "
              "override any per-camera parameter as <name>.<parameter>; outputs, services, "
              "diagnostics and the calibration file are per camera (~/<name>/extrinsic, ...). "
              "Empty = one camera given by the top-level parameters.",
              node_wide=True, item_type=str),
    ParamSpec("image_topic", "image_topic", "/camera/image_raw", "",
              "Camera image topic (sensor_msgs/Image; with use_compressed, the CompressedImage "
              "topic, '/compressed' appended when missing)."),
    ParamSpec("camera_info_topic", "camera_info_topic", "/camera/camera_info", "",
              "sensor_msgs/CameraInfo of the image topic (the latest one is used)."),
    ParamSpec("points_topic", "points_topic", "/lidar/points", "",
              "LiDAR sensor_msgs/PointCloud2 (x, y, z FLOAT32/FLOAT64, optional intensity).",
              node_wide=True),
    ParamSpec("use_compressed", "use_compressed", False, "",
              "Subscribe to sensor_msgs/CompressedImage (jpeg/png) instead of Image."),
    ParamSpec("qos_reliability", "qos_reliability", "best_effort", "",
              "Reliability of the three input subscriptions: 'best_effort' (sensor data QoS, "
              "matches every publisher) or 'reliable' (only matches reliable publishers).",
              node_wide=True),
    ParamSpec("checkpoint", "checkpoint", "", "",
              "Path of a ProjFusion checkpoint; empty = the model shipped with the package.",
              node_wide=True),
    ParamSpec("device", "device", "cpu", "",
              "Torch device of the network: 'cpu', 'cuda', 'cuda:1', ...",
              node_wide=True),
    ParamSpec("precision", "precision", "auto", "",
              "Inference precision: 'auto' (bf16 where the device has native bf16 and a matmul "
              "measures faster in it, else fp32; bf16-mixed instead only for a model whose "
              "metadata records agreement with fp32 within 0.02 deg / 0.1 cm on 100 frames; the "
              "choice is logged and in /diagnostics); 'fp32'; 'bf16' (the image encoder in bf16: "
              "shipped model at most 0.010 deg / 0.010 cm off fp32 on 100 frames); 'bf16-mixed' "
              "(also the point encoder and the steps, norms / heads / update in fp32: at most "
              "0.057 deg / 0.93 cm off); 'bf16-all' (every part: 0.17 deg / 8.5 cm) or 'fp16'.",
              node_wide=True),
    ParamSpec("steps", "steps", 3, "",
              "Refinement iterations of the network per frame (>= 1).", runtime=True,
              bounds=(1, 100)),
    ParamSpec("autostart", "autostart", True, "",
              "Configure and activate the (managed) node at start; false: it waits for its "
              "lifecycle transitions (configure loads the model, activate subscribes).",
              node_wide=True),
    ParamSpec("period_s", "period_s", 1.0, "s",
              "Period of the calibration timer: each tick calibrates the newest synchronised "
              "frame (> 0).", runtime=True,
              bounds=(0.001, 3600.0)),
    ParamSpec("stale_after_s", "stale_after_s", 5.0, "s",
              "/diagnostics turns STALE when no image or no point cloud has arrived for this "
              "long (> 0).", runtime=True,
              bounds=(0.01, 3600.0)),
    ParamSpec("log_every_n_estimates", "log_every_n_estimates", 20, "",
              "Log one INFO summary line every this many estimates (accepted, refused and why; "
              "0 = none); every update of ~/extrinsic is logged on its own line.", runtime=True,
              bounds=(0, 1000000)),
    ParamSpec("initial_extrinsic", "initial_extrinsic", list(DEFAULT_INITIAL_EXTRINSIC), "m, -",
              "Initial LiDAR -> camera optical extrinsic T_cl as x y z qx qy qz qw (metres, unit "
              "quaternion): p_camera = R p_lidar + t. Calibration starts here and returns here on "
              "~/reset."),
    ParamSpec("initial_extrinsic_file", "initial_extrinsic_file", "", "",
              "A calibration file (as ~/save_calibration writes) to start from instead of "
              "initial_extrinsic; empty = none."),
    ParamSpec("initial_extrinsic_from_tf", "initial_extrinsic_from_tf", False, "",
              "Start from the TF tree's camera_frame <- lidar_frame transform (needs tf2_ros and "
              "both frame parameters) instead of initial_extrinsic."),
    ParamSpec("tf_timeout_s", "tf_timeout_s", 5.0, "s",
              "How long initial_extrinsic_from_tf, and motion.compensation 'tf' for its "
              "odometry, wait for the transform at start-up (> 0).",
              bounds=(0.01, 600.0)),
    ParamSpec("output_path", "output_path", "", "",
              "Where ~/save_calibration (and save_on_shutdown) write the calibration YAML; "
              "empty = $ROS_HOME/projfusion_calibration.yaml ($ROS_HOME: ~/.ros)."),
    ParamSpec("save_on_shutdown", "save_on_shutdown", False, "",
              "Write the calibration file when the node shuts down."),
    ParamSpec("ground_truth_extrinsic", "ground_truth_extrinsic", [], "m, -",
              "Known LiDAR -> camera optical extrinsic T_cl as x y z qx qy qz qw, for evaluation "
              "only (the offline replay runner's ground truth); empty = none. The node accepts "
              "it and does not use it for calibration."),
    ParamSpec("camera_frame", "camera_frame", "", "",
              "Camera optical frame id of the outputs; empty = the image messages' frame_id."),
    ParamSpec("lidar_frame", "lidar_frame", "", "",
              "LiDAR frame id of the outputs; empty = the point cloud messages' frame_id.",
              node_wide=True),
    ParamSpec("min_confidence", "min_confidence", 0.5, "-",
              "The gate: an estimate whose confidence is below this, in [0, 1], is only "
              "published on ~/extrinsic_raw (reason low_confidence in /diagnostics); the others "
              "go to the fusion, whose accepted extrinsic is published on ~/extrinsic.",
              runtime=True,
              bounds=(0.0, 1.0)),
    ParamSpec("confidence_hypotheses", "confidence_hypotheses", 8, "hypotheses",
              "Confidence of an estimate: K > 1 = the fitted confidence (K - 1 starts around the "
              "initial extrinsic take the first refinement step beside the main run, their spread "
              "plus the network-free edge-alignment signal, mapped by the checkpoint's fitted "
              "mapping or a hand-set default; K - 1 extra steps and one edge map a frame); 1 = the "
              "network's own convergence confidence (fastest).",
              bounds=(1, 64)),
    ParamSpec("fusion.window_size", "fusion_window_size", 10, "estimates",
              "Temporal fusion: the accepted extrinsic follows the robust mean of the last this "
              "many estimates (with hysteresis and a rate limit); 1 = no fusion, every estimate "
              "above min_confidence is accepted as it is.",
              bounds=(1, 1000)),
    ParamSpec("fusion.max_age_s", "fusion_max_age_s", 10.0, "s",
              "Estimates older than this (stamp time, relative to the newest) leave the fusion "
              "window (> 0).",
              bounds=(0.001, 86400.0)),
    ParamSpec("fusion.min_agree", "fusion_min_agree", 3, "estimates",
              "The accepted extrinsic moves only when at least this many window estimates agree "
              "with the window's robust mean (within fusion.agree_rot_deg / agree_trans_m); "
              "1..fusion.window_size.",
              bounds=(1, 1000)),
    ParamSpec("fusion.max_step_rot_deg", "fusion_max_step_rot_deg", 0.5, "deg",
              "Rate limit: largest rotation of the accepted extrinsic per update (> 0); with "
              "refine.enabled, or refine.step_fraction of the way, whichever is more.",
              bounds=(0.001, 180.0)),
    ParamSpec("fusion.max_step_trans_m", "fusion_max_step_trans_m", 0.02, "m",
              "Rate limit: largest translation of the accepted extrinsic per update (> 0); with "
              "refine.enabled, or refine.step_fraction of the way, whichever is more.",
              bounds=(0.0001, 100.0)),
    ParamSpec("fusion.agree_rot_deg", "fusion_agree_rot_deg", 1.0, "deg",
              "An estimate agrees with the window's mean when its rotation differs by at most "
              "this (> 0).",
              bounds=(0.001, 180.0)),
    ParamSpec("fusion.agree_trans_m", "fusion_agree_trans_m", 0.03, "m",
              "An estimate agrees with the window's mean when its translation differs by at "
              "most this (> 0); also the scale of the robust (Huber) translation mean.",
              bounds=(0.0001, 100.0)),
    ParamSpec("refine.enabled", "refine_enabled", True, "",
              "Windowed geometric refinement: the network proposes, the LiDAR-edge / image-edge "
              "alignment of a window of recent views decides (its confidence and covariance "
              "replace the network's, and the fusion becomes a gate with a deadband); false = "
              "the network's per-frame estimates with confidence_hypotheses and fusion.*."),
    ParamSpec("refine.window_size", "refine_window_size", 20, "frames",
              "Views the refinement keeps (>= 1); memory ~1.3 MB a view at 1242x375.",
              runtime=True,
              bounds=(1, 1000)),
    ParamSpec("refine.diversity_threshold", "refine_diversity_threshold", 0.95, "-",
              "A new view whose gradient thumbnail correlates above this (in (-1, 1]) with a "
              "held view (a standing car) replaces that view instead of taking a slot; > 1 "
              "keeps every frame.", runtime=True,
              bounds=(-0.999, 2.0)),
    ParamSpec("refine.max_rot_deg", "refine_max_rot_deg", 5.0, "deg",
              "Bound of one update's rotation away from where it starts (> 0).", runtime=True,
              bounds=(0.001, 180.0)),
    ParamSpec("refine.max_trans_m", "refine_max_trans_m", 0.5, "m",
              "Bound of one update's translation away from where it starts (> 0).", runtime=True,
              bounds=(0.0001, 100.0)),
    ParamSpec("refine.prior_rot_deg", "refine_prior_rot_deg", 2.0, "deg",
              "Standard deviation of the prior around the current estimate, rotation (> 0).",
              runtime=True,
              bounds=(0.001, 180.0)),
    ParamSpec("refine.prior_trans_m", "refine_prior_trans_m", 0.10, "m",
              "Standard deviation of the prior around the current estimate, translation (> 0).",
              runtime=True,
              bounds=(0.0001, 100.0)),
    ParamSpec("refine.prior_weight", "refine_prior_weight", 0.02, "frames",
              "Weight of the prior, in views' worth of the alignment objective (> 0); a "
              "direction the window constrains less than 4x the prior keeps its prior value.",
              runtime=True,
              bounds=(1e-06, 1000000.0)),
    ParamSpec("refine.network", "refine_network", "auto", "",
              "When the network is asked for a proposal: 'auto' (when the window's alignment says "
              "the estimate is off, or nothing was verified yet), 'always', 'never' (geometry "
              "only; the model is not loaded, so a node started with 'never' refuses to change "
              "it). A proposal is taken only if it raises the window's alignment.", runtime=True),
    ParamSpec("refine.detector_margin", "refine_detector_margin", 0.0, "-",
              "The estimate looks off (network + global search) when the window's alignment at "
              "it beats ±1 deg / ±5 cm probes by less than this fraction.", runtime=True,
              bounds=(-1.0, 1.0)),
    ParamSpec("refine.deadband_sigma", "refine_deadband_sigma", 3.5, "sigma",
              "The accepted extrinsic (starting at initial_extrinsic) moves only to an estimate "
              "more than this many standard deviations (Mahalanobis, under the refinement's "
              "covariance) away from it (>= 0; 3.5 = the 95 % region in 6 dimensions); "
              "fusion.max_step_* / refine.step_fraction limit each move. Once an estimate has "
              "moved it, the deadband is 1 sigma: a fuller window replaces what a partly filled "
              "one set (the KITTI drive: accepted L2 80 -> 83 %, none outside L2 from within).",
              runtime=True,
              bounds=(0.0, 100.0)),
    ParamSpec("refine.step_fraction", "refine_step_fraction", 0.25, "",
              "Each move of the accepted extrinsic may cover this fraction of the way to the "
              "estimate where that is more than fusion.max_step_* (0..1; 0 = the fixed rate "
              "only): a far estimate is approached geometrically, a near one at the fixed rate. "
              "Synthetic drives from 10 deg/50 cm: accepted within L2 after 20 frames 88 % "
              "(0: 36 %); the KITTI drive unchanged (80 %).", runtime=True,
              bounds=(0.0, 1.0)),
    ParamSpec("refine.min_views", "refine_min_views", 3, "views",
              "Nothing is accepted from a window of fewer views (>= 1): one view's edges do not "
              "fix an extrinsic (on the 33 single real frames its confidence ranked nothing); "
              "the estimate still appears on ~/extrinsic_raw.", runtime=True,
              bounds=(1, 1000)),
    ParamSpec("refine.translation_min_views", "refine_translation_min_views", 1, "views",
              "A window of fewer views (a few-view window) refines the rotation only, with "
              "the LiDAR edges across the rings (refine.cross_ring_weight), and keeps the "
              "current estimate's translation (>= 1; 1 = none, but a window_size of 1 always "
              "is one): one view's edges trade translation for rotation (33 single real "
              "frames: 3.87 -> 4.26 cm without), yet on a drive the first views' translation "
              "moves help the later windows (3, before the across-ring edges: L2 87 % against "
              "90 %). With refine.network auto the network is asked on every few-view "
              "update.", runtime=True,
              bounds=(1, 1000)),
    ParamSpec("refine.cross_ring_weight", "refine_cross_ring_weight", 0.3, "",
              "Weight of the LiDAR depth edges across the rings (roofs, tops of walls: "
              "horizontal image edges, which pin the pitch) relative to those along the rings "
              "in a few-view window's search (>= 0; 0 = none); frames added while a "
              "window can be a few-view one carry them at the weight of then. Single real "
              "frames: rotation error of 99 starts 0.88-0.93 -> 0.65-0.71 deg. Full windows "
              "never use them (on the KITTI drive they moved the optimum 6.8 cm).",
              runtime=True,
              bounds=(0.0, 10.0)),
    ParamSpec("refine.intensity_edges_weight", "refine_intensity_edges_weight", 0.0, "",
              "LiDAR reflectance edges (road markings, signs) join each new frame's depth edges "
              "with this fraction of the along-ring depth edges' summed weight (0 = none; needs "
              "an intensity field). Single frames: 0.25 cut the rotation error of 99 starts by "
              "17-27 % before the across-ring edges, and did not help beside them (rotation "
              "reduced in 70/70/61 % of the starts against 76/76/64 %); on a 20-view drive the "
              "estimate ended 8.0 cm off instead of 2.7, so keep 0.", runtime=True,
              bounds=(0.0, 10.0)),
    ParamSpec("refine.fine_starts", "refine_fine_starts", False, "",
              "A global refinement also searches from 12 fine starts (+-0.3 deg, +-3 cm along "
              "each axis) that skip the coarsest pyramid level, whose wide fall-off can hold "
              "the estimate in a basin the full-resolution objective scores lower. KITTI drive "
              "(30 starts at 2 deg/10 cm): refined L2 90 -> 100 %, translation 3.4 -> 2.7 cm, but "
              "from the reference one window of ten ended 7 cm off (default: none); "
              "about 3.5x the cost of a global update (a 20-view one 0.67 -> 2.3 s on a 2-core "
              "host, above the 2 s of a live node), so for replay and offline use.", runtime=True),
    ParamSpec("refine.pyramid", "refine_pyramid", "angular", "",
              "Pixels of the evidence pyramid: 'angular' (each level's pixel is about 0.32 / "
              "0.16 / 0.08 deg on every camera: KITTI's 1/4, 1/2 and full resolution, a fx "
              "2,170 px camera's 1/12, 1/6, 1/3; single real frames of four rigs as accurate or "
              "better, a 1936x1216 frame's evidence 194 -> 57 ms) or 'pixel' (1/4, 1/2 and full "
              "resolution on every camera)."),
    ParamSpec("refine.edge_local_mean_deg", "refine_edge_local_mean_deg", 0.0, "deg",
              "Each image edge map minus its mean over a box this wide (0 = off), so that "
              "LiDAR edges moved into foliage or facades gain nothing on average. Single real "
              "frames: rotation reduced in 80 instead of 60 % of the starts on KITTI, 70 "
              "instead of 40 % on OpenCalib, but 53 instead of 73 % on SUSTech, so off.",
              bounds=(0.0, 20.0)),
    ParamSpec("publish_tf", "publish_tf", False, "",
              "Also broadcast the accepted extrinsic on /tf_static (needs tf2_ros), from the "
              "camera optical frame to tf_child_frame: a frame of its own, so that a LiDAR "
              "frame the URDF already places keeps its one parent."),
    ParamSpec("tf_child_frame", "tf_child_frame", "", "",
              "Child frame of the /tf_static transform; empty = '<lidar frame>_calibrated'."),
    ParamSpec("publish_overlay", "publish_overlay", False, "",
              "Publish ~/overlay: the LiDAR points coloured by depth on the camera image, "
              "projected with the accepted extrinsic.", runtime=True),
    ParamSpec("motion.compensation", "motion_compensation", "off", "",
              "Motion compensation of a sweeping LiDAR: 'off' (the points as they are), "
              "'registration' (each point moved to the image's stamp under the ego-motion "
              "from scan-to-scan registration of consecutive clouds, small_gicp) or 'tf' (the "
              "same under the twist between the LiDAR's TF poses in motion.odom_frame at the "
              "sweep's first and last point: the node needs tf2_ros and lidar_frame, replay "
              "reads the bag's /tf). Per-point times from the cloud's time field, else from "
              "the azimuth. Off by default: on the KITTI drive registration lowers the "
              "confidence (docs/evaluation.md). The first cloud, a failed registration or a "
              "missing pose leaves the points as they are (counted, with the reason, in "
              "/diagnostics).",
              node_wide=True),
    ParamSpec("motion.odom_frame", "motion_odom_frame", "odom", "",
              "The fixed frame of motion.compensation 'tf': the LiDAR's pose is the TF "
              "transform odom_frame <- the LiDAR frame (through base_link or whatever the "
              "tree has) at each time looked up.",
              node_wide=True),
    ParamSpec("motion.time_offset_s", "motion_time_offset_s", 0.0, "s",
              "Camera minus LiDAR stamp correction added to the image's stamp when the points "
              "are moved to it (the camera fired this long after its stamp says, relative to "
              "the LiDAR clock); used with motion.compensation only.",
              bounds=(-1.0, 1.0)),
    ParamSpec("motion.min_range_m", "motion_min_range_m", 15.0, "m",
              "The registration uses the points beyond this horizontal range when both scans "
              "keep enough there (near traffic moving with the vehicle pulls it towards "
              "standing still), else all (>= 0).",
              bounds=(0.0, 1000.0), node_wide=True),
    ParamSpec("lidar.sweep_period_s", "lidar_sweep_period_s", 0.1, "s",
              "One revolution of the LiDAR (0.1 at 10 Hz): the per-point times of a cloud "
              "without a time field are taken from the azimuth over this period, and with "
              "motion.compensation on a cloud is paired with the image nearest to its sweep's "
              "middle (see lidar.stamp_position).",
              bounds=(0.001, 10.0), node_wide=True),
    ParamSpec("lidar.sweep_direction", "lidar_sweep_direction", "cw", "",
              "Direction of the sweep seen from +z: 'cw' (azimuth falls with time, e.g. "
              "Velodyne) or 'ccw' (e.g. Ouster, Hesai); for the times from the azimuth.",
              node_wide=True),
    ParamSpec("lidar.accumulate_scans", "lidar_accumulate_scans", 1, "scans",
              "A view's points are this many consecutive scans: the frame's and the ones before "
              "it, each moved to the image's stamp under the ego-motion (for sparse LiDARs; 1 = "
              "the frame's scan alone). More than 1 needs motion.compensation registration or "
              "tf.",
              bounds=(1, 10), node_wide=True),
    ParamSpec("lidar.stamp_position", "lidar_stamp_position", "start", "",
              "Where in its sweep the driver stamps a cloud: 'start' (e.g. the Velodyne and "
              "Ouster drivers), 'middle' or 'end'. With motion.compensation on, a cloud WITHOUT "
              "a per-point time field is paired by its sweep's middle (stamp + half a period "
              "for 'start', the stamp for 'middle', stamp - half for 'end') and its times from "
              "the azimuth are placed in the sweep accordingly; a cloud with a time field is "
              "paired by the middle of its times, whatever this says.",
              node_wide=True),
    ParamSpec("sync.slop_s", "sync_slop_s", 0.05, "s",
              "Largest |t_points - t_image| of a synchronised frame (>= 0).",
              bounds=(0.0, 10.0)),
    ParamSpec("sync.queue_size", "sync_queue_size", 10, "messages",
              "Unmatched messages kept per input stream while waiting for a partner (>= 1); also "
              "the subscriptions' queue depth.",
              bounds=(1, 1000)),
)

_BY_NAME = {s.name: s for s in PARAM_SPECS}
#: a camera's name: one ROS name token (it becomes a parameter prefix and a topic namespace)
_CAMERA_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
#: prefixes that already name parameter groups
_RESERVED_PREFIXES = frozenset(s.name.split(".")[0] for s in PARAM_SPECS if "." in s.name)
#: ROS names of the parameters a camera may override (``<camera>.<name>``)
CAMERA_PARAMS = tuple(s.name for s in PARAM_SPECS if not s.node_wide)
_BY_ATTR = {s.attr: s for s in PARAM_SPECS}
#: ROS names of the parameters that may change while the node runs.
RUNTIME_PARAMS = frozenset(s.name for s in PARAM_SPECS if s.runtime)


def _coerce(spec: ParamSpec, value: Any, where: str) -> Any:
    """``value`` converted to the type of ``spec.default``; ValueError naming the parameter."""
    default = spec.default
    bad = ValueError(f"parameter {spec.name!r}{where}: expected {_type_name(default)}, "
                     f"got {value!r}")
    if isinstance(default, bool):
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise bad
    if isinstance(default, int):
        if isinstance(value, (bool, np.bool_)):
            raise bad
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        raise bad
    if isinstance(default, float):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
            raise bad
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad
        return value
    if isinstance(default, list):
        if value is None and not default:
            return []  # an optional list left empty: rcl reads "name: []" as not set
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise bad
        out = []
        for v in value:
            if spec.item_type is str:
                if not isinstance(v, str):
                    raise bad
                out.append(v)
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number)):
                raise bad
            out.append(float(v))
        return out
    raise bad  # pragma: no cover - every spec has one of the types above


def _type_name(default: Any) -> str:
    if isinstance(default, bool):
        return "a boolean"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, str):
        return "a string"
    return f"a list of {len(default)} numbers" if default else "a list"


def _flatten(data: Mapping, prefix: str = "") -> dict[str, Any]:
    """``{"sync": {"slop_s": 1}}`` → ``{"sync.slop_s": 1}`` (dotted keys are kept as they are)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


@dataclass
class PipelineParams:
    """The node's parameters (see :data:`PARAM_SPECS` for meaning and units).

    Nested ROS names map to flat fields: ``sync.slop_s`` → ``sync_slop_s``.
    """

    cameras: list[str] = field(default_factory=list)
    image_topic: str = "/camera/image_raw"
    camera_info_topic: str = "/camera/camera_info"
    points_topic: str = "/lidar/points"
    use_compressed: bool = False
    qos_reliability: str = "best_effort"
    checkpoint: str = ""
    device: str = "cpu"
    precision: str = "auto"
    steps: int = 3
    autostart: bool = True
    period_s: float = 1.0
    stale_after_s: float = 5.0
    log_every_n_estimates: int = 20
    initial_extrinsic: list[float] = field(default_factory=lambda: list(DEFAULT_INITIAL_EXTRINSIC))
    initial_extrinsic_file: str = ""
    initial_extrinsic_from_tf: bool = False
    tf_timeout_s: float = 5.0
    output_path: str = ""
    save_on_shutdown: bool = False
    ground_truth_extrinsic: list[float] = field(default_factory=list)
    camera_frame: str = ""
    lidar_frame: str = ""
    min_confidence: float = 0.5
    confidence_hypotheses: int = 8
    fusion_window_size: int = 10
    fusion_max_age_s: float = 10.0
    fusion_min_agree: int = 3
    fusion_max_step_rot_deg: float = 0.5
    fusion_max_step_trans_m: float = 0.02
    fusion_agree_rot_deg: float = 1.0
    fusion_agree_trans_m: float = 0.03
    refine_enabled: bool = True
    refine_window_size: int = 20
    refine_diversity_threshold: float = 0.95
    refine_max_rot_deg: float = 5.0
    refine_max_trans_m: float = 0.5
    refine_prior_rot_deg: float = 2.0
    refine_prior_trans_m: float = 0.10
    refine_prior_weight: float = 0.02
    refine_network: str = "auto"
    refine_detector_margin: float = 0.0
    refine_deadband_sigma: float = 3.5
    refine_step_fraction: float = 0.25
    refine_min_views: int = 3
    refine_translation_min_views: int = 1
    refine_cross_ring_weight: float = 0.3
    refine_intensity_edges_weight: float = 0.0
    refine_fine_starts: bool = False
    refine_pyramid: str = "angular"
    refine_edge_local_mean_deg: float = 0.0
    publish_tf: bool = False
    tf_child_frame: str = ""
    publish_overlay: bool = False
    motion_compensation: str = "off"
    motion_odom_frame: str = "odom"
    motion_time_offset_s: float = 0.0
    motion_min_range_m: float = 15.0
    lidar_sweep_period_s: float = 0.1
    lidar_sweep_direction: str = "cw"
    lidar_accumulate_scans: int = 1
    lidar_stamp_position: str = "start"
    sync_slop_s: float = 0.05
    sync_queue_size: int = 10

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None, source: str = "") -> "PipelineParams":
        """Build from ROS names (``{"steps": 3, "sync": {"slop_s": 0.1}}`` or ``"sync.slop_s"``).

        Missing keys keep their defaults; ``use_sim_time`` is accepted and ignored; an unknown key
        or a value of the wrong type raises ``ValueError`` naming the key (and ``source``).
        """
        where = f" in {source}" if source else ""
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ValueError(f"parameters{where}: expected a mapping, got {type(data).__name__}")
        kwargs = {}
        for name, value in _flatten(data).items():
            if name in _IGNORED_KEYS:
                continue
            spec = _BY_NAME.get(name)
            if spec is None:
                raise ValueError(f"unknown parameter {name!r}{where}; expected one of: "
                                 f"{', '.join(s.name for s in PARAM_SPECS)}")
            kwargs[spec.attr] = _coerce(spec, value, where)
        try:
            return cls(**kwargs)
        except ValueError as exc:
            raise ValueError(f"{exc}{where}") from None

    def to_ros_dict(self) -> dict[str, Any]:
        """``{ROS name: value}`` (dotted names for nested parameters)."""
        return {s.name: getattr(self, s.attr) for s in PARAM_SPECS}

    def replace(self, **ros_values: Any) -> "PipelineParams":
        """Return a copy with some parameters changed, given by ROS name.

        For example ``replace(**{"sync.slop_s": 0.1})``.
        """
        merged = self.to_ros_dict()
        for name, value in ros_values.items():
            if name not in _BY_NAME:
                raise ValueError(f"unknown parameter {name!r}")
            merged[name] = _coerce(_BY_NAME[name], value, "")
        return PipelineParams.from_dict(merged)

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise ValueError naming the first parameter out of its range.

        Every bounded parameter (``ParamSpec.bounds``: also non-finite values) first, then what
        a range cannot say: choices, combinations, names.
        """
        for spec in PARAM_SPECS:  # types, in case the dataclass was built by hand
            value = _coerce(spec, getattr(self, spec.attr), "")
            setattr(self, spec.attr, value)
            if spec.bounds is not None and not (spec.bounds[0] <= value <= spec.bounds[1]):
                raise ValueError(f"parameter {spec.name!r}: expected a value in "
                                 f"[{spec.bounds[0]:g}, {spec.bounds[1]:g}], got {value}")
        for name in self.cameras:
            if not _CAMERA_NAME.fullmatch(name) or name in _RESERVED_PREFIXES:
                raise ValueError(f"parameter 'cameras': {name!r} is not a usable camera name "
                                 "(letters, digits and '_', starting with a letter; not "
                                 f"{', '.join(sorted(_RESERVED_PREFIXES))})")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"parameter 'cameras': names repeat in {self.cameras}")
        choice_params = (("qos_reliability", self.qos_reliability, QOS_CHOICES),
                         ("precision", self.precision, PRECISION_CHOICES),
                         ("refine.network", self.refine_network, REFINE_NETWORK_CHOICES),
                         ("refine.pyramid", self.refine_pyramid, REFINE_PYRAMID_CHOICES),
                         ("motion.compensation", self.motion_compensation,
                          MOTION_COMPENSATION_CHOICES),
                         ("lidar.sweep_direction", self.lidar_sweep_direction,
                          SWEEP_DIRECTION_CHOICES),
                         ("lidar.stamp_position", self.lidar_stamp_position,
                          STAMP_POSITION_CHOICES))
        for name, value, choices in choice_params:
            if value not in choices:
                raise ValueError(f"parameter {name!r}: expected one of {choices}, got {value!r}")
        if self.lidar_accumulate_scans > 1 and self.motion_compensation == "off":
            raise ValueError("parameter 'lidar.accumulate_scans': more than 1 scan a view needs "
                             "motion.compensation 'registration' or 'tf' (the earlier scans "
                             "are placed by the ego-motion)")
        odom = self.motion_odom_frame
        if self.motion_compensation == "tf" and (not odom.strip() or odom.startswith("/")
                                                 or any(c.isspace() for c in odom)):
            raise ValueError(f"parameter 'motion.odom_frame': expected a TF frame name (no "
                             f"leading '/', no spaces) for motion.compensation 'tf', got "
                             f"{odom!r}")
        if self.motion_compensation == "tf" and odom == self.lidar_frame:
            raise ValueError(f"parameter 'motion.odom_frame': {odom!r} is the lidar_frame; "
                             "expected the fixed (odometry) frame the LiDAR moves in")
        if self.initial_extrinsic_from_tf and self.initial_extrinsic_file:
            raise ValueError("parameters 'initial_extrinsic_from_tf' and "
                             "'initial_extrinsic_file': give one start, not both")
        if self.initial_extrinsic_from_tf and not (self.camera_frame and self.lidar_frame):
            raise ValueError("parameter 'initial_extrinsic_from_tf': needs camera_frame and "
                             "lidar_frame (the frames to look up), got "
                             f"{self.camera_frame!r} and {self.lidar_frame!r}")
        if self.fusion_window_size > 1 and self.fusion_min_agree > self.fusion_window_size:
            raise ValueError(f"parameter 'fusion.min_agree': expected 1..fusion.window_size "
                             f"({self.fusion_window_size}), got {self.fusion_min_agree}")
        for name in ("image_topic", "camera_info_topic", "points_topic"):
            if not getattr(self, name).strip():
                raise ValueError(f"parameter {name!r}: expected a topic name, got ''")
        self.initial_extrinsic_matrix()  # raise for bad ones
        self.ground_truth_extrinsic_matrix()

    def initial_extrinsic_matrix(self) -> np.ndarray:
        """Return the 4×4 float64 ``T_cl`` the calibration starts from.

        Of ``initial_extrinsic_file`` when given (a calibration file), else of
        ``initial_extrinsic`` (x y z qx qy qz qw).
        """
        if self.initial_extrinsic_file:
            from .calibration_file import read_calibration
            try:
                return read_calibration(self.initial_extrinsic_file)
            except ValueError as exc:
                raise ValueError(f"parameter 'initial_extrinsic_file': {exc}") from None
        return pose_matrix("initial_extrinsic", self.initial_extrinsic)

    def output_file(self) -> Path:
        """Return where the calibration file is written.

        ``output_path``, else ``$ROS_HOME/projfusion_calibration.yaml`` (``$ROS_HOME``
        defaulting to ``~/.ros``).
        """
        if self.output_path:
            return Path(self.output_path).expanduser()
        home = os.environ.get("ROS_HOME") or str(Path("~/.ros").expanduser())
        return Path(home) / "projfusion_calibration.yaml"

    def ground_truth_extrinsic_matrix(self) -> np.ndarray | None:
        """Return the 4×4 float64 ``T_cl`` of ``ground_truth_extrinsic`` (None when empty)."""
        if not self.ground_truth_extrinsic:
            return None
        return pose_matrix("ground_truth_extrinsic", self.ground_truth_extrinsic,
                           " (or [] for none)")

    def refine_settings(self) -> Any:
        """Return the ``projfusion_core.refine.RefineSettings`` of the ``refine.*`` parameters."""
        from projfusion_core.refine.windowed import RefineSettings
        return RefineSettings(
            window_size=self.refine_window_size,
            diversity_threshold=self.refine_diversity_threshold,
            max_rot_deg=self.refine_max_rot_deg, max_trans_m=self.refine_max_trans_m,
            prior_rot_deg=self.refine_prior_rot_deg, prior_trans_m=self.refine_prior_trans_m,
            prior_weight=self.refine_prior_weight, network=self.refine_network,
            detector_margin=self.refine_detector_margin,
            translation_min_views=self.refine_translation_min_views,
            cross_ring_weight=self.refine_cross_ring_weight,
            intensity_edges_weight=self.refine_intensity_edges_weight,
            fine_starts=self.refine_fine_starts, pyramid=self.refine_pyramid,
            edge_local_mean_deg=self.refine_edge_local_mean_deg)

    @property
    def image_topic_resolved(self) -> str:
        """The topic actually subscribed.

        ``image_topic`` (+ ``/compressed`` with use_compressed).
        """
        if self.use_compressed and not self.image_topic.rstrip("/").endswith("/compressed"):
            return self.image_topic.rstrip("/") + "/compressed"
        return self.image_topic


def pose_values(T: np.ndarray) -> list[float]:
    """Return ``x y z qx qy qz qw`` of a 4×4 ``T`` (the form of ``initial_extrinsic``).

    The inverse of :func:`pose_matrix`; ValueError for a non-finite or non-rigid ``T``.
    """
    from .conversions import matrix_to_transform_fields

    t, q = matrix_to_transform_fields(T)
    return [float(v) for v in (*t, *q)]


def pose_matrix(name: str, values: list[float], alternative: str = "") -> np.ndarray:
    """Return the 4×4 float64 transform of ``x y z qx qy qz qw``.

    Metres, and a quaternion that is normalised; ValueError naming parameter ``name``.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise ValueError(f"parameter {name!r}: expected 7 finite numbers x y z qx qy qz qw"
                         f"{alternative}, got {list(values)}")
    q = v[3:]
    n = float(np.linalg.norm(q))
    if n < 1e-9:
        raise ValueError(f"parameter {name!r}: the quaternion qx qy qz qw has zero norm")
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion_np(q)
    T[:3, 3] = v[:3]
    return T


def _section_matches(key: str, node_name: str) -> int:
    """Return how section ``key`` matches ``node_name``.

    0: no; 1: a wildcard section (``/**``); 2: this node (``name``, ``/ns/name``, ``/**/name``).
    """
    k = str(key).strip()
    if k in ("/**", "**"):
        return 1
    if k.rstrip("/").split("/")[-1] == node_name:
        return 2
    return 0


def _sections(data: Mapping, node_name: str, prefix: str = "") -> list[tuple[str, Any]]:
    """``(node path, section)`` pairs; namespaces may nest (``/ns: {node: {ros__parameters}}``)."""
    out = []
    for key, value in data.items():
        name = f"{prefix}/{str(key).strip('/')}" if prefix else str(key)
        if (isinstance(value, Mapping) and value and "ros__parameters" not in value
                and all(isinstance(v, Mapping) for v in value.values())
                and _section_matches(name, node_name) == 0):
            out += _sections(value, node_name, name)
        else:
            out.append((name, value))
    return out


#: the parameters that say where a camera's calibration starts (a camera's own replace the
#: top-level ones)
_START_PARAMS = ("initial_extrinsic", "initial_extrinsic_file", "initial_extrinsic_from_tf")


def camera_params(values: Mapping[str, Any], source: str = "") -> dict[str, PipelineParams]:
    """Each camera's :class:`PipelineParams` of a node's parameter values (ROS names).

    Without ``cameras``: ``{"": params}`` (one camera, the top-level parameters). With
    ``cameras: [a, b]``: ``{"a": ..., "b": ...}`` in that order, each the top-level values
    overridden by ``a.<parameter>``. A camera must give ``image_topic``, ``camera_info_topic``
    and one start (``initial_extrinsic``, ``initial_extrinsic_file`` or
    ``initial_extrinsic_from_tf``), which replaces the top-level start. Without its own
    ``output_path`` a camera writes ``<stem>_<camera><suffix>`` beside the top-level file, and
    without its own ``tf_child_frame`` a top-level one gets ``_<camera>`` appended. ValueError
    (naming ``source``) for an unknown or node-wide per-camera parameter, a missing one, or two
    cameras that would publish the same TF child frame.
    """
    where = f" in {source}" if source else ""
    if not isinstance(values, Mapping):
        raise ValueError(f"parameters{where}: expected a mapping, got {type(values).__name__}")
    flat = _flatten(values)
    cameras = _coerce(_BY_NAME["cameras"], flat.get("cameras"), where)
    for key in flat:
        head, _, rest = key.partition(".")
        if head not in cameras and head not in _RESERVED_PREFIXES and rest in CAMERA_PARAMS:
            raise ValueError(f"parameter {key!r}{where}: {head!r} is not one of the cameras "
                             f"{cameras} (list it in 'cameras')")
    top = PipelineParams.from_dict(
        {k: v for k, v in flat.items() if k.split(".")[0] not in cameras}, source)
    if not top.cameras:
        return {"": top}
    out: dict[str, PipelineParams] = {}
    for name in top.cameras:
        own = {k[len(name) + 1:]: v for k, v in flat.items()
               if k.startswith(name + ".") and v is not None}
        for key in own:
            spec = _BY_NAME.get(key)
            if spec is None:
                raise ValueError(f"unknown parameter '{name}.{key}'{where}; a camera may set "
                                 f"{', '.join(CAMERA_PARAMS)}")
            if spec.node_wide:
                raise ValueError(f"parameter '{name}.{key}'{where}: {key!r} is one value for "
                                 f"the whole node (one model, one LiDAR); set {key!r} instead")
        missing = [k for k in ("image_topic", "camera_info_topic") if k not in own]
        if not any(k in own for k in _START_PARAMS):
            missing.append(" or ".join(_START_PARAMS))
        if missing:
            raise ValueError(f"camera {name!r}{where}: needs "
                             + ", ".join(f"'{name}.{m}'" if " or " not in m else m
                                         for m in missing))
        merged = top.to_ros_dict()
        merged.update({"cameras": [], "initial_extrinsic_file": "",
                       "initial_extrinsic_from_tf": False})
        merged.update(own)
        if "output_path" not in own:
            file = top.output_file()
            merged["output_path"] = str(file.with_name(f"{file.stem}_{name}{file.suffix}"))
        if "tf_child_frame" not in own and top.tf_child_frame:
            merged["tf_child_frame"] = f"{top.tf_child_frame}_{name}"
        try:
            out[name] = PipelineParams.from_dict(merged)
        except ValueError as exc:
            raise ValueError(f"camera {name!r}{where}: {exc}") from None
    children = [p.tf_child_frame for p in out.values() if p.publish_tf and p.tf_child_frame]
    if len(set(children)) != len(children):
        raise ValueError(f"parameters{where}: cameras publish the same tf_child_frame "
                         f"({children}); give each camera its own")
    return out


def load_camera_params_file(path: str | Path,
                            node_name: str = NODE_NAME) -> dict[str, PipelineParams]:
    """Return each camera's parameters of a ROS 2 params file.

    :func:`camera_params` of the sections :func:`load_params_file` reads: ``{"": params}`` for a
    file without ``cameras``.
    """
    return camera_params(_params_file_values(Path(path), node_name),
                         source=f"params file {path}")


def load_params_file(path: str | Path, node_name: str = NODE_NAME,
                     camera: str = "") -> PipelineParams:
    """Read a ROS 2 params file into :class:`PipelineParams`.

    Of ``camera`` when the file lists ``cameras``; ValueError naming them when ``camera`` is not
    one of them.

    The sections ``/**`` (all nodes) and ``<node_name>`` (also ``/<ns>/<node_name>`` or
    ``/**/<node_name>``) are read, the wildcard first so the node's own section wins. Each needs
    a ``ros__parameters`` mapping. Unknown keys or wrong types raise ``ValueError`` naming the
    key and the file; so does a file without any matching section.
    """
    cameras = load_camera_params_file(path, node_name)
    if "" in cameras:
        if camera:
            raise ValueError(f"params file {path} lists no cameras, so there is no camera "
                             f"{camera!r}")
        return cameras[""]
    if camera not in cameras:
        raise ValueError(f"params file {path} lists cameras {list(cameras)}: choose one"
                         + (f" (not {camera!r})" if camera else ""))
    return cameras[camera]


def _params_file_values(path: Path, node_name: str) -> dict[str, Any]:
    """Return the merged flat ``{ROS name: value}`` of a params file's sections for a node.

    The sections read are those for ``node_name`` (see :func:`load_params_file`).
    """
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read params file {path}: {exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"params file {path} is not valid YAML: {exc}") from exc
    if not isinstance(data, Mapping):
        raise ValueError(f"params file {path}: expected a mapping of node names to "
                         "'ros__parameters', got " + type(data).__name__)
    sections = sorted(((m, k, sec) for k, sec in _sections(data, node_name)
                       if (m := _section_matches(k, node_name))), key=lambda t: t[0])
    if not sections:
        raise ValueError(f"params file {path} has no section for node {node_name!r} (nor "
                         f"'/**'); sections found: {', '.join(map(str, data)) or 'none'}")
    merged: dict[str, Any] = {}
    for _, key, section in sections:
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            raise ValueError(f"params file {path}: section {key!r} needs a 'ros__parameters' "
                             "mapping")
        extra = sorted(set(section) - {"ros__parameters"})
        if extra:
            raise ValueError(f"params file {path}: section {key!r} has unknown key(s) "
                             f"{', '.join(map(str, extra))}; expected only 'ros__parameters'")
        params = section["ros__parameters"] or {}
        if not isinstance(params, Mapping):
            raise ValueError(f"params file {path}: {key}.ros__parameters must be a mapping")
        merged.update(_flatten(params))
    return merged
