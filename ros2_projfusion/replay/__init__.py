"""``replay``: run the calibration node's pipeline over recorded bags, offline, in bag time.

Reads rosbag2 bags (directories, ``.db3`` / ``.mcap`` storage files; sqlite3 or MCAP) and ROS 1
``.bag`` files through rosbags, and plain ``.mcap`` files through ``mcap`` +
``mcap-ros2-support`` (no ROS install needed). It takes the node's own params file
(``--params-file``: topics, checkpoint, steps, thresholds, initial extrinsic) and feeds the
messages, in log-time order, through the node's ``FrameSynchronizer`` and
``CalibrationPipeline``: every synchronised image/cloud pair is calibrated (or, with
``--node-timer``, the newest pair once per ``period_s`` of bag time, as the live node does).

Ground truth (``--ground-truth auto``): the params entry ``ground_truth_extrinsic`` (x y z qx qy
qz qw) when given, else the bag's ``/tf_static`` (the transform between the camera frame of the
images and the LiDAR frame of the clouds: ``header.frame_id = camera``, ``child_frame_id =
lidar`` gives T_cl; the inverse direction and chains through other frames are resolved too),
else none (metrics are then null).

Initial extrinsic: the params file's ``initial_extrinsic`` (the node's behaviour: each frame
starts from the latest accepted estimate), or with ``--perturb DEG M`` the ground truth
perturbed by the paper's protocol (``T_init = G · T_gt``, rotation up to DEG degrees and
translation up to M metres), drawn with ``--seed``:

* ``--perturb-mode frame``: a new draw for every frame, each frame calibrated from its own
  ``T_init`` — the per-step metrics are the paper's (as ``projfusion-eval``);
* ``--perturb-mode bag``: one draw per bag; the first frame starts there and later frames start
  from the estimate before (the refinement's, else the accepted one), as on the robot (online
  recalibration);
* ``--perturb-mode auto`` (default): ``bag`` with ``refine.enabled`` (the windowed refinement
  follows one start), else ``frame``.

Outputs in ``--out DIR``: ``results.csv`` (one row a frame, written as it goes: the raw
estimate ``est_*`` and its confidence, whether the fusion ``accepted`` it, its
``fusion_reason``, whether the accepted extrinsic ``changed``, and the accepted extrinsic in
effect after the frame ``accepted_*`` with its errors),
``summary.json`` (``{"frames": N, "per_step": [...], ...}``: the per-step fields of
``projfusion-eval`` for the raw per-frame estimates, plus latency, acceptance — how many frames
were accepted, how many moved the accepted extrinsic, the fusion's outcomes — and the error of
the accepted extrinsic after every frame: ``accepted_extrinsic.error_over_time``, which starts
at the initial extrinsic until the fusion accepts one) and
overlay PNGs of the first, worst and last frames (first and worst: the frame's start, its
estimate and the ground truth; last: the bag's start, the final accepted extrinsic and the
ground truth; one row each, captioned with its rotation / translation error, with magnified
crops of the strongest LiDAR depth edges and a depth colour bar) and ``report.png`` (errors,
confidence and the gate's decisions over the frames). ``summary.json`` also says which
``precision`` ran (asked, chosen, why), whether the images were ``rectification``-undistorted
and with which camera model, and the synchroniser's counters (``sync``: every message in, each
pair formed and processed; see ``ros2_projfusion.sync``).

A bag that is corrupt, truncated, lacks a topic or has one of the wrong type stops the replay
with one error line (exit code 1); the frames processed before stay in the outputs.

One concept a file (each imports only those above it):

* ``options.py``: what to replay and how — :class:`ReplayOptions`, :data:`PERTURB_MODES`,
  :data:`GROUND_TRUTH_SOURCES`, ``GT_PARAM`` — and :class:`ReplayError`, the error that stops
  a replay;
* ``progress.py``: the progress bar on stderr (``_Progress``);
* ``results_csv.py``: ``results.csv`` — :data:`RESULTS_COLUMNS`, the row of a frame
  (``results_row``) and the writer (``ResultsCsv``);
* ``metrics.py``: the errors of every frame against the ground truth and the counts
  (``add_frame``), and their summary over the frames (``summarize``: per-step metrics,
  latency, acceptance and false accepts, the accepted extrinsic's error over time and the
  frames until it is within L2);
* ``overlays.py``: the first, worst and last frames (``remember_frame``) and their overlay
  PNGs (``write_overlay_pngs``);
* ``report.py``: the printed report (``_format_report``) and ``report.png``
  (``write_report_png``);
* ``runner.py``: :class:`Replay`, which checks the bags, reads the ground truth, feeds the
  messages through the node's ``FrameSynchronizer`` and one ``CalibrationPipeline`` a bag,
  and writes the outputs with the modules above;
* ``cli.py``: the command line, :func:`build_parser` and :func:`main` (``replay`` /
  ``projfusion-replay``; also ``python -m ros2_projfusion.replay``, ``__main__.py``).

Import the names from the package (``from ros2_projfusion.replay import Replay, ...``).
"""
from .cli import build_parser, main
from .options import GROUND_TRUTH_SOURCES, PERTURB_MODES, ReplayError, ReplayOptions
from .report import _format_report  # noqa: F401 - the printed report, used by the tests
from .results_csv import RESULTS_COLUMNS
from .runner import Replay

__all__ = ["main", "build_parser", "ReplayError", "ReplayOptions", "Replay", "RESULTS_COLUMNS",
           "PERTURB_MODES", "GROUND_TRUTH_SOURCES"]
