"""``projfusion-bench``: time ProjFusion on this machine, stage by stage.

    projfusion-bench --config paper_kitti small_cpu --precision fp32 bf16 --json bench.json

One run measures

* the torch matmul peak of this machine (fp32 and bf16, 2048³ products, GFLOP/s, median);
* the ROS-side conversions: a 120k-point ``PointCloud2`` → N×4 (``pointcloud2_to_xyzi``), a
  1242×375 ``bgr8`` ``Image`` → RGB (``image_to_rgb``) and its plumb-bob rectification
  (``Rectifier``, D ≠ 0);
* per configuration × precision × batch, as medians over ``--repeats`` runs after warm-up: resize,
  frustum crop, point sampling, FPS, kNN, chain order, the image encoder, the point encoder, each
  refinement step, the per-frame total of the real ``Calibrator.calibrate_batch`` path for 1 and
  3 steps, and (batch 1) ``projfusion_core.confidence.ConfidenceEstimator`` on the frame
  (``confidence``: its whole call, which replaces a plain calibration; ``confidence_extra``:
  that minus the plain 3-step frame; ``confidence_ratio_3step``: their ratio, the "K = 8 costs
  < 2× a plain run" figure; null when the module is missing);
* the FLOPs per stage (counted with ``torch.utils.flop_counter.FlopCounterMode``) and the achieved
  GFLOP/s; ``efficiency`` = the time that arithmetic takes at the matmul peak of the dtype each
  part runs in (``floor_ms_3step``) / the measured 3-step frame. FLOPs are those of the plain
  modules (direct convolutions): the fp32 Winograd path of the wide 3×3 convolutions does 2.25×
  fewer multiplications there, so it can beat that "floor";
* the fast paths each configuration × precision's calibrator chose at start
  (``projfusion_core.models.fast_paths``): ``"fast_paths"`` in each run and, for all runs, at the
  top level as ``{"config/precision/path": {"on_ms", "off_ms", "used"}}`` (ms per frame, per
  refinement step for ``step.*``; ``used`` == on_ms < off_ms, unless forced by
  ``PROJFUSION_FAST_PATHS``);
* the peak RSS of each configuration × precision, each measured in its own subprocess so that
  configurations do not inflate each other's figure.

Models have random weights (``ProjFusion(load_model_config(name))``): speed does not depend on
the values. Times are wall-clock milliseconds; ``*_cpu_ms`` figures are the process CPU time of
the same runs, which says how much of the wall time was spent waiting for a busy (or
hypervisor-stolen) CPU. Stage times of a batch are for the whole batch; ``frame_ms_*`` are per
frame (batch time / batch).

The load average and the CPU's steal share while the benchmark ran are part of the result: on a
shared machine the timings are only as good as the CPU time the benchmark got.

The benchmarks live in the ROS shell (they time its conversions and its pipeline), one concept a
file:

* ``machine.py``: this machine: its CPU model name, the busy / steal times of /proc/stat,
  ``timed`` (the median / min wall and median CPU ms of a callable) and ``matmul_peak``;
* ``inputs.py``: the synthetic inputs (a KITTI-sized LiDAR cloud and image, the KITTI extrinsic
  and intrinsics, ``K_RAW`` / ``D_RAW``, their sizes) and the ROS message stand-ins
  (``pointcloud2_message``, ``image_message``, ``camera_info_message``);
* ``network.py``: the per-configuration × precision network benchmark (``bench_config``, the
  FLOP count, ``arithmetic_floor_ms``, the grouping and confidence benchmarks) and the
  per-configuration subprocess that runs it;
* ``conversions.py``: the ROS-side conversions (``bench_conversions``);
* ``refinement.py``: the windowed refinement (``bench_refinement``, ``--refine``);
* ``pipeline.py``: the node's pipeline per frame, by stage (``bench_pipeline``, ``--pipeline``;
  also ``python -m ros2_projfusion.bench.pipeline``);
* ``report.py``: the printed tables (``format_table``);
* ``cli.py``: the command line and ``main()`` (``projfusion-bench``).
"""
