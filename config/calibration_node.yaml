# Parameters of the ProjFusion calibration node (node name: projfusion_calibrator).
#
#   ros2 run ros2_projfusion calibration_node --ros-args --params-file config/calibration_node.yaml
#
# The offline replay runner reads the same file (ros2_projfusion.params.load_params_file).
# Every value below is the default. "(runtime)" = may be changed while the node runs
# (ros2 param set /projfusion_calibrator <name> <value>); the others are read at start-up only.
# "/**" applies to the node under any name and namespace (-r __ns:=/sensing/front); a section
# named after the node ("projfusion_calibrator:", "/sensing/front/projfusion_calibrator:")
# overrides it, in the node and in replay alike.
/**:
  ros__parameters:
    # --- cameras ---------------------------------------------------------------------------
    # Several cameras against the one LiDAR in one process (one model, one point cloud
    # subscription): list their names, and give each its topics and start; any per-camera
    # parameter below may be overridden as <name>.<parameter> (not points_topic, lidar_frame,
    # qos_reliability, checkpoint, device, precision, autostart: one value for the node).
    # Outputs and services move under ~/<name>/ (~/front/extrinsic, ~/front/calibrate_now),
    # /diagnostics has a status per camera, and each camera saves its own file
    # (output_path with "_<name>" before the suffix unless <name>.output_path is given):
    #   cameras: ["front", "rear"]
    #   front:
    #     image_topic: "/front/image_raw"
    #     camera_info_topic: "/front/camera_info"
    #     initial_extrinsic: [0.0, -0.08, -0.27, 0.5, -0.5, 0.5, 0.5]
    #   rear: {image_topic: ..., camera_info_topic: ..., initial_extrinsic_file: "rear.yaml"}
    # Default: [] (one camera: the top-level parameters below).
    cameras: []
    # --- inputs ---------------------------------------------------------------------------
    # Camera image topic, sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16).
    # With use_compressed: the sensor_msgs/CompressedImage topic ("/compressed" is appended
    # unless the name already ends with it). Default: "/camera/image_raw".
    image_topic: "/camera/image_raw"
    # sensor_msgs/CameraInfo of the image (the latest one is used; D != 0 => the image is
    # undistorted before calibration). Default: "/camera/camera_info".
    camera_info_topic: "/camera/camera_info"
    # LiDAR sensor_msgs/PointCloud2 with x, y, z (FLOAT32/FLOAT64) and optional intensity.
    # Default: "/lidar/points".
    points_topic: "/lidar/points"
    # Subscribe to sensor_msgs/CompressedImage (jpeg/png) instead of Image. Default: false.
    use_compressed: false
    # Reliability of the image, camera info and point cloud subscriptions:
    #   "best_effort" = sensor-data QoS, matches every publisher (default);
    #   "reliable"    = only matches reliable publishers, every message arrives.
    qos_reliability: "best_effort"

    # --- model ------------------------------------------------------------------------------
    # ProjFusion checkpoint (.pt written by projfusion-train); "" = the model shipped with the
    # package. Default: "".
    checkpoint: ""
    # Torch device: "cpu", "cuda", "cuda:1", ... Default: "cpu".
    device: "cpu"
    # Inference precision: "auto" (default: bf16 where the device has native bf16 — AMX or
    # AVX512-BF16 on a CPU, compute capability >= 8 on CUDA — and a matmul measures >= 1.3x
    # faster in it, else fp32; "bf16-mixed" only for a model whose metadata records agreement
    # within 0.02 deg / 0.1 cm of fp32 on 100 frames; the choice is logged and in /diagnostics);
    # "fp32"; "bf16" (image encoder in bf16: shipped model <= 0.010 deg / 0.010 cm off fp32);
    # "bf16-mixed" (point encoder and steps too: <= 0.057 deg / 0.93 cm); "bf16-all" (every
    # part: 0.17 deg / 8.5 cm) / "fp16".
    precision: "auto"
    # Refinement iterations of the network per frame, >= 1. Default: 3. (runtime)
    steps: 3

    # --- calibration ------------------------------------------------------------------------
    # Configure and activate the managed node at start; false: it waits for its lifecycle
    # transitions (configure loads the model, activate subscribes). Default: true.
    autostart: true
    # Period of the calibration timer, seconds (> 0); each tick calibrates the newest
    # synchronised frame. Default: 1.0. (runtime)
    period_s: 1.0
    # /diagnostics turns STALE when no image or no point cloud has arrived for this many
    # seconds (> 0). Default: 5.0. (runtime)
    stale_after_s: 5.0
    # One INFO summary line every this many estimates (accepted, refused and why); 0 = none.
    # Every update of ~/extrinsic is logged on its own line. Default: 20. (runtime)
    log_every_n_estimates: 20
    # Initial extrinsic T_cl, LiDAR -> camera optical frame (p_cam = R * p_lidar + t):
    # x y z (metres) qx qy qz qw (unit quaternion). Calibration starts here and returns here on
    # ~/reset. Default: LiDAR at the camera origin with body axes (x forward, y left, z up)
    # turned into optical axes (x right, y down, z forward): [0, 0, 0, 0.5, -0.5, 0.5, 0.5].
    initial_extrinsic: [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, 0.5]
    # A calibration file (as ~/save_calibration writes it) to start from instead of
    # initial_extrinsic; empty = none. Default: "".
    initial_extrinsic_file: ""
    # Start from the TF tree's camera_frame <- lidar_frame transform instead (needs tf2_ros and
    # both frame parameters below). Default: false.
    initial_extrinsic_from_tf: false
    # How long that start waits for the transform at start-up, seconds (> 0). Default: 5.0.
    tf_timeout_s: 5.0
    # Where ~/save_calibration (and save_on_shutdown) write the calibration YAML; empty =
    # $ROS_HOME/projfusion_calibration.yaml ($ROS_HOME defaults to ~/.ros). Default: "".
    output_path: ""
    # Write the calibration file when the node shuts down. Default: false.
    save_on_shutdown: false
    # Known extrinsic T_cl, for evaluation only: x y z (metres) qx qy qz qw, as
    # initial_extrinsic. The offline replay runner (ros2_projfusion.replay) measures its errors
    # against it (else against the bag's /tf_static); the node accepts it and does not use it.
    # Default: [] (none).
    ground_truth_extrinsic: []
    # Frame ids of the outputs (header.frame_id = camera optical frame, child_frame_id = LiDAR
    # frame); "" = the frame_id of the image / point cloud messages. Default: "" and "".
    camera_frame: ""
    lidar_frame: ""
    # The gate, unitless, in [0, 1]: an estimate with confidence < min_confidence is only
    # published on ~/extrinsic_raw (and counted as "low_confidence" in /diagnostics); the
    # others go to the fusion, whose accepted extrinsic is published on ~/extrinsic.
    # Default: 0.5. (runtime)
    min_confidence: 0.5
    # Confidence of an estimate, number of hypotheses K (>= 1): K > 1 = the fitted confidence
    # (K - 1 starts around the initial extrinsic take the first refinement step beside the
    # main run, sharing its encoder outputs - in bf16 where bf16 is fast; their spread and the
    # network-free LiDAR-edge / image-edge alignment are mapped to [0, 1] by the mapping fitted
    # into the checkpoint, else a hand-set default). Costs K - 1 extra steps plus one edge map
    # a frame: with K = 8, 1.6x a plain 3-step frame of the paper's network on a 2-core AMX
    # CPU. 1 = the network's own convergence confidence (fastest, weakest). Default: 8.
    confidence_hypotheses: 8

    # --- windowed geometric refinement --------------------------------------------------------
    # The network proposes, the geometry decides: each frame's LiDAR depth edges and image edges
    # join a window of recent, different views; the extrinsic is refined by maximising their
    # summed alignment (coarse to fine, several starts, a prior at the current estimate). The
    # network is asked for a proposal when the alignment says the estimate is off (refine.network)
    # and its proposal is used only if it raises the window's alignment. The refinement's
    # confidence (local optimality of the window and of each view, predicted error) is published
    # and gated by min_confidence; ~/extrinsic_cov carries its covariance. With refine.enabled
    # the fusion.* window is not used (its max_step_* still limit each move of ~/extrinsic, or
    # refine.step_fraction of the way, whichever is more), nor confidence_hypotheses.
    refine:
      # true = the refinement decides (default); false = the network's per-frame estimates with
      # confidence_hypotheses and the temporal fusion below. Read at start-up only.
      enabled: true
      # Views kept (>= 1); ~1.3 MB each at 1242x375. Default: 20. (runtime)
      window_size: 20
      # A view whose gradient thumbnail correlates above this with a held view (a standing car)
      # replaces it instead of taking a slot; > 1 keeps every frame. Default: 0.95. (runtime)
      diversity_threshold: 0.95
      # Bound of one update's move from where it starts: degrees and metres (> 0).
      # Default: 5.0 and 0.5. (runtime)
      max_rot_deg: 5.0
      max_trans_m: 0.5
      # Prior around the current estimate: standard deviations (degrees, metres; > 0) and weight
      # in views' worth of the alignment objective (> 0). A direction the window constrains
      # less than 4x the prior keeps the current estimate's value. Default: 2.0, 0.10, 0.02.
      # (runtime)
      prior_rot_deg: 2.0
      prior_trans_m: 0.10
      prior_weight: 0.02
      # When the network is asked for a proposal: "auto" (the alignment says the estimate is
      # off, or nothing was verified yet), "always", "never" (geometry only, no model loaded).
      # Default: "auto". (runtime; started with "never", no model is loaded and a change is
      # refused)
      network: "auto"
      # The estimate looks off when the window's alignment at it beats +-1 deg / +-5 cm probes by
      # less than this fraction. Default: 0.0. (runtime)
      detector_margin: 0.0
      # ~/extrinsic (starting at initial_extrinsic) moves only to an estimate more than this many
      # standard deviations (Mahalanobis, refinement covariance) away from it (>= 0); 3.5 is the
      # 95 % region of 6 dimensions, so a correct extrinsic is kept. Default: 3.5. (runtime)
      deadband_sigma: 3.5
      # Each move of ~/extrinsic may cover this fraction of the way to the estimate where that
      # is more than fusion.max_step_* (0..1; 0 = the fixed rate only): a far estimate is
      # approached geometrically, a near one (a few cm) at the fixed rate. Synthetic drives
      # from 10 deg/50 cm: within L2 after 20 frames 88 % (0: 36 %); KITTI drive unchanged.
      # Default: 0.25. (runtime)
      step_fraction: 0.25
      # Nothing is accepted from a window of fewer views (>= 1): one view's edges do not fix
      # an extrinsic; the estimate still appears on ~/extrinsic_raw. Default: 3. (runtime)
      min_views: 3
      # A window of fewer views (a few-view window) refines the rotation only, with the LiDAR
      # edges across the rings (cross_ring_weight), and keeps the current estimate's
      # translation (>= 1; 1 = none, but with window_size 1 every window is one). One view's
      # edges trade translation for rotation; on a drive the first views' translation moves
      # help the later windows (KITTI drive, 2 deg/10 cm, before the across-ring edges: L2 90 %
      # with 1, 87 % with 3). With network auto the network is asked on every few-view update.
      # Default: 1. (runtime)
      translation_min_views: 1
      # Weight of the LiDAR depth edges across the rings (roofs, tops of walls: horizontal image
      # edges, which pin the pitch) relative to those along the rings in a few-view window's
      # search (>= 0; 0 = none). Frames added while a window can be a few-view one carry them,
      # at the weight of then. Single real frames (99 starts at 2 deg/10 cm): rotation error
      # 0.88-0.93 -> 0.65-0.71 deg. Full windows never use them (on the KITTI drive they moved
      # the optimum 6.8 cm).
      # Default: 0.3. (runtime)
      cross_ring_weight: 0.3
      # LiDAR reflectance edges (road markings, signs; needs an intensity field) join each new
      # frame's depth edges with this fraction of the along-ring depth edges' summed weight
      # (>= 0; 0 = none). Single frames (window_size 1): 0.25 cut the rotation error by 17-27 %
      # (11 real frames, 99 starts at 2 deg/10 cm) before the across-ring edges, and did not
      # help beside them (rotation reduced in 70/70/61 % of the starts against 76/76/64 %); on a
      # 20-view drive the estimate ended 8.0 cm off instead of 2.7 cm, so keep 0.
      # Default: 0.0. (runtime)
      intensity_edges_weight: 0.0
      # A global refinement also searches from 12 fine starts (+-0.3 deg, +-3 cm along each
      # axis) that skip the coarsest pyramid level, whose wide fall-off can hold the estimate
      # in a basin the full-resolution objective scores lower. KITTI drive (30 starts at
      # 2 deg/10 cm): refined L2 90 -> 100 %, translation 3.4 -> 2.7 cm, but from the
      # reference one window of ten ended 7 cm off (default: none); about 3.5x the cost
      # of a global update (a 20-view one 0.67 -> 2.3 s on a 2-core host, above a live node's
      # 2 s), so for replay and offline use. Default: false. (runtime)
      fine_starts: false
      # Pixels of the evidence pyramid: 'angular' (each level's pixel about 0.32 / 0.16 /
      # 0.08 deg on every camera: KITTI's 1/4, 1/2 and full resolution, a fx 2,170 px camera's
      # 1/12, 1/6, 1/3) or 'pixel' (1/4, 1/2 and full resolution on every camera).
      # Default: angular.
      pyramid: angular
      # Each image edge map minus its mean over a box this wide (deg; 0 = off): LiDAR edges
      # moved into foliage gain nothing on average. Helped single frames on KITTI and OpenCalib,
      # hurt SUSTech, so off. Default: 0.0.
      edge_local_mean_deg: 0.0

    # --- temporal fusion (with refine.enabled: false) -----------------------------------------
    # The accepted extrinsic starts at initial_extrinsic and follows the robust SE(3) mean of
    # the recent estimates that passed min_confidence: it moves only when enough of them agree,
    # by at most max_step_* per update. ~/extrinsic_cov carries the window's covariance.
    fusion:
      # Estimates in the window (>= 1); 1 = no fusion: every estimate that passes
      # min_confidence is accepted as it is. Default: 10.
      window_size: 10
      # Estimates older than this many seconds (stamp time, relative to the newest one) leave
      # the window (> 0). Default: 10.0.
      max_age_s: 10.0
      # Estimates that must agree with the window's mean before the accepted extrinsic moves,
      # 1..window_size. Default: 3.
      min_agree: 3
      # Rate limit of the accepted extrinsic per update: rotation in degrees and translation in
      # metres (> 0). Default: 0.5 and 0.02.
      max_step_rot_deg: 0.5
      max_step_trans_m: 0.02
      # "Agree": rotation within agree_rot_deg degrees and translation within agree_trans_m
      # metres of the window's mean (> 0). Default: 1.0 and 0.03.
      agree_rot_deg: 1.0
      agree_trans_m: 0.03

    # --- outputs ----------------------------------------------------------------------------
    # Broadcast the accepted extrinsic on /tf_static (only when tf2_ros is installed).
    # Default: false.
    publish_tf: false
    # Child frame of that /tf_static transform (parent: the camera optical frame); empty =
    # "<lidar frame>_calibrated", a frame of its own: the LiDAR frame of the URDF keeps its one
    # parent. Default: "".
    tf_child_frame: ""
    # Publish ~/overlay (sensor_msgs/Image rgb8): the LiDAR points coloured by depth, projected
    # on the camera image with the accepted extrinsic. Default: false. (runtime)
    publish_overlay: false

    # --- motion compensation of a sweeping LiDAR --------------------------------------------
    motion:
      # 'off' (the points as they are), 'registration' (each point is moved to the image's
      # stamp under the ego-motion from scan-to-scan registration, small_gicp, of consecutive
      # clouds) or 'tf' (the same under the LiDAR's TF poses in odom_frame: needs tf2_ros and
      # lidar_frame; replay reads the bag's /tf); per-point times from the cloud's time field,
      # else from the azimuth. The first cloud, a failed registration or a missing pose leaves
      # the points as they are (counted in /diagnostics). Default: off (on the KITTI drive
      # registration lowers the confidence).
      compensation: "off"
      # The fixed frame of compensation 'tf': the LiDAR's pose is odom_frame <- the LiDAR frame
      # from TF. Default: odom.
      odom_frame: "odom"
      # Camera minus LiDAR stamp correction added to the image's stamp when the points are
      # moved to it, seconds ([-1, 1]; with compensation only; per camera). Default: 0.0.
      time_offset_s: 0.0
      # The registration uses the points beyond this horizontal range when both scans keep
      # enough there, else all, metres (>= 0). Default: 15.0.
      min_range_m: 15.0
    lidar:
      # One revolution of the LiDAR, seconds (0.1 at 10 Hz): times from the azimuth for a cloud
      # without a time field; with compensation on a cloud is paired with the image nearest its
      # sweep's middle (see stamp_position). Default: 0.1.
      sweep_period_s: 0.1
      # 'cw' (azimuth falls with time, e.g. Velodyne) or 'ccw' (Ouster, Hesai). Default: cw.
      sweep_direction: "cw"
      # Consecutive scans a view's points are made of, each moved to the image's stamp (1-10;
      # more than 1 needs motion.compensation registration or tf; 3 helps 16-beam and non-repetitive
      # LiDARs on a moving vehicle). Default: 1.
      accumulate_scans: 1
      # Where the driver stamps a cloud in its sweep: start, middle or end (for clouds without
      # a time field, with compensation on). Default: start.
      stamp_position: "start"

    # --- synchronisation ----------------------------------------------------------------------
    sync:
      # Largest |t_points - t_image| of a synchronised frame, seconds (>= 0). Default: 0.05.
      slop_s: 0.05
      # Unmatched messages kept per input stream (>= 1); also the subscriptions' queue depth,
      # messages. Default: 10.
      queue_size: 10
