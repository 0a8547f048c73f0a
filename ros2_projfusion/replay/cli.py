"""The command line of ``replay`` / ``projfusion-replay``: :func:`build_parser` and :func:`main`.

What a replay does and writes: :mod:`ros2_projfusion.replay`.
"""
from __future__ import annotations

import argparse
import sys

from .options import GROUND_TRUTH_SOURCES, GT_PARAM, PERTURB_MODES, ReplayError, ReplayOptions
from .report import _format_report
from .runner import Replay
from ..bags import BagError
from ..params import load_params_file, MOTION_COMPENSATION_CHOICES, PipelineParams
from ..sweep import run_sweep


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="replay", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run the calibration node's pipeline over recorded bags (rosbag2 sqlite3 / "
                    "MCAP, ROS 1 .bag, plain .mcap), offline, in bag time.",
        epilog="Outputs: DIR/results.csv (one row a frame), DIR/summary.json (per-step metrics "
               "as projfusion-eval, latency, acceptance), DIR/overlay_{first,worst,last}.png, "
               "DIR/report.png; with --sweep: DIR/sweep.csv, DIR/best.yaml, DIR/runs/.\n"
               "Exit codes: 0 done, 1 a bag problem (frames processed before it are kept), "
               "2 bad arguments or params file.")
    p.add_argument("bags", nargs="+", metavar="BAG",
                   help="rosbag2 directory, .db3/.mcap file or ROS 1 .bag; several are replayed "
                        "one after the other (the calibration restarts at each)")
    p.add_argument("--params-file", default=None,
                   help="the node's params file (/** or projfusion_calibrator: "
                        "ros__parameters: ...); "
                        f"may also hold {GT_PARAM}: [x, y, z, qx, qy, qz, qw]")
    p.add_argument("--camera", default="", metavar="NAME",
                   help="with a params file that lists cameras: the one to replay (its "
                        "<NAME>.* parameters over the top-level ones, as the node reads them)")
    p.add_argument("--out", default="replay_out", help="output folder (default replay_out)")
    p.add_argument("--checkpoint", default=None, help="override the params file's checkpoint")
    p.add_argument("--device", default=None, help="override the params file's device")
    p.add_argument("--steps", type=int, default=None, help="override the params file's steps")
    p.add_argument("--motion-compensation", choices=MOTION_COMPENSATION_CHOICES, default=None,
                   help="override the params file's motion.compensation ('off' gives the "
                        "baseline of points used as measured; 'tf' reads the odometry from "
                        "the bag's /tf)")
    p.add_argument("--perturb", type=float, nargs=2, metavar=("DEG", "M"), default=None,
                   help="start from the ground truth perturbed by the paper's protocol "
                        "(rotation up to DEG degrees, translation up to M metres); a new draw "
                        "per frame unless --perturb-mode bag")
    p.add_argument("--perturb-mode", choices=PERTURB_MODES, default="auto",
                   help="'frame' (the paper's per-frame metrics): a new draw for every frame, "
                        "each calibrated from its own perturbed start; 'bag': one draw per bag, "
                        "later frames start from the estimate before (online recalibration); "
                        "'auto' (default): 'bag' with refine.enabled, else 'frame'")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation draws")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="stop after N synchronised frames")
    p.add_argument("--ground-truth", choices=GROUND_TRUTH_SOURCES, default="auto",
                   help=f"'auto' (default): the params file's {GT_PARAM}, else the bag's "
                        "/tf_static, else none")
    p.add_argument("--tf-topic", default="/tf_static", help="static transforms topic")
    p.add_argument("--dynamic-tf-topic", default="/tf",
                   help="moving transforms topic: the odometry (motion.odom_frame <- the LiDAR) "
                        "of motion.compensation 'tf'")
    p.add_argument("--node-timer", action="store_true",
                   help="like the live node: calibrate the newest pair once per period_s of bag "
                        "time (default: every synchronised pair)")
    p.add_argument("--no-overlays", action="store_true", help="write no overlay images")
    p.add_argument("--overlay-edges-only", action="store_true",
                   help="overlays: draw only the LiDAR depth-edge points on the whole image too "
                        "(the magnified crops always do)")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a parameter sweep (repeatable: the grid of all combinations); every "
                        "combination is replayed on every bag and seed, see --seeds, --jobs; "
                        "writes OUT/sweep.csv, a ranked table and OUT/best.yaml")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="with --sweep: the perturbation seeds 0..N-1 of every combination")
    p.add_argument("--jobs", type=int, default=0, metavar="N",
                   help="with --sweep: runs at a time (default: the CPU cores)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar on stderr (default: when stderr is a terminal)")
    g.add_argument("--no-progress", dest="progress", action="store_false")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        if args.camera and args.params_file is None:
            raise ValueError("--camera: needs a --params-file that lists cameras")
        params = (load_params_file(args.params_file, camera=args.camera)
                  if args.params_file is not None else PipelineParams())
        overrides = {k: v for k, v in (("checkpoint", args.checkpoint), ("device", args.device),
                                       ("steps", args.steps),
                                       ("motion.compensation", args.motion_compensation))
                     if v is not None}
        if overrides:
            params = params.replace(**overrides)
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames: expected >= 1, got {args.max_frames}")
        if args.sweep:
            if args.camera:
                raise ValueError("--sweep: tunes the top-level parameters of a one-camera "
                                 "params file; --camera is not supported with it")
            run_sweep(list(args.bags), args.params_file, params, args.sweep, args.seeds,
                      tuple(args.perturb) if args.perturb else None, args.out, args.jobs)
            return 0
        opts = ReplayOptions(bags=list(args.bags), params=params, out_dir=args.out,
                             ground_truth=args.ground_truth,
                             perturb=tuple(args.perturb) if args.perturb else None,
                             perturb_mode=args.perturb_mode, seed=args.seed,
                             max_frames=args.max_frames, node_timer=args.node_timer,
                             tf_topic=args.tf_topic, dynamic_tf_topic=args.dynamic_tf_topic,
                             overlays=not args.no_overlays,
                             overlay_edges_only=args.overlay_edges_only,
                             progress=progress)
        replay = Replay(opts)
    except (ValueError, OSError, ImportError, RuntimeError) as exc:
        print(f"replay: error: {_line(exc)}", file=sys.stderr)
        return 2
    try:
        summary = replay.run()
    except (BagError, ReplayError) as exc:
        return _fail(replay, exc, 1)
    except KeyboardInterrupt:
        return _fail(replay, "interrupted", 130)
    except (ValueError, ImportError, RuntimeError, OSError) as exc:
        if replay.calibrator is None:  # loading the model: a bad checkpoint / device
            return _fail(replay, exc, 2)
        if not isinstance(exc, OSError):
            raise
        return _fail(replay, exc, 1)  # writing the outputs
    print(_format_report(summary))
    print(f"results: {replay.out / 'results.csv'}, summary: {replay.out / 'summary.json'}")
    return 0


def _fail(replay: Replay, exc: BaseException | str, code: int) -> int:
    """Print the one error line; return the exit code.

    The line says where the frames processed before it went.
    """
    kept = ""
    if replay.stats.frames:
        kept = (f" ({replay.stats.frames} frames processed before it are in "
                f"{replay.out / 'results.csv'} and {replay.out / 'summary.json'})")
    print(f"replay: error: {_line(exc)}{kept}", file=sys.stderr)
    return code


def _line(exc: BaseException | str) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
