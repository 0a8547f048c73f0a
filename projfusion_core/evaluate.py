"""``projfusion-eval``: the paper's metrics (Table I columns) per refinement step.

Frames come from the synthetic world (scenes derived from ``--seed``, disjoint from training
seeds, which are below 2**32) or from a dataset loader; each frame gets ``T_init = G · T_gt``
with ``G`` drawn per the paper's protocol (``--perturb DEG M``) or read from a fixed file
(``--perturb-file``, the authors' format).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
from pathlib import Path
import sys
import time
from typing import Iterable, Iterator

import numpy as np

from .calibrator import Calibrator, PRECISIONS
from .data.frame import Frame
from .data.perturbation import perturb, read_perturbation_file, sample_perturbation
from .data.prefetch import prefetched
from .data.preprocessing import undistort_frame
from .geometry import calibration_errors, summarize_errors

EVAL_SEED_OFFSET = 1 << 32   # synthetic evaluation scenes: offset + seed·100000 + i
DATASETS = ("synthetic", "kitti_odometry", "kitti_object", "nuscenes", "opencalib", "real")
METRIC_KEYS = ("rot_rmse_deg", "rot_mae_deg", "trans_rmse_cm", "trans_mae_cm")


def synthetic_eval_seeds(seed: int, frames: int) -> list[int]:
    """Scene seeds of a synthetic evaluation: never among the training seeds (< 2**32)."""
    return [EVAL_SEED_OFFSET + seed * 100_000 + i for i in range(frames)]


@dataclass(frozen=True)
class SyntheticEvalFrame:
    """``scene seed → Frame`` of a synthetic evaluation (picklable, for worker processes).

    With ``rig_offset = (M, DEG)`` other than zero the scene's rig is the nominal one moved by
    M metres and DEG degrees in random directions seeded by the scene (``rigs.offset_rig``),
    plus the usual jitter. The frame keeps only ``meta["T_nominal"]`` (the baseline) and the
    sweep's timing and motion (``synthetic.sweep.MOTION_META_KEYS``: point times, image time,
    ego twist).
    """

    preset: str = "kitti"
    rig_offset: tuple[float, float] = (0.0, 0.0)

    def __call__(self, seed: int) -> Frame:
        from .data.rigs import offset_rig
        from .data.synthetic import generate_frame, synthetic_config
        from .data.synthetic.sweep import motion_meta
        cfg = synthetic_config(self.preset)
        T_rig = offset_rig(seed, cfg, *self.rig_offset) if any(self.rig_offset) else None
        frame = generate_frame(seed, cfg, T_rig)
        frame.meta = {"T_nominal": frame.meta["T_nominal"], **motion_meta(frame.meta)}
        return frame


def iter_frames(dataset: str, root: str | None, frames: int | None, seed: int,
                sequence: str | None = None, preset: str = "kitti",
                rig_offset: tuple[float, float] = (0.0, 0.0), workers: int = 0) -> Iterator[Frame]:
    """Frames of the evaluation set, in order.

    Synthetic scenes (:class:`SyntheticEvalFrame`) are rendered ``workers + 1`` ahead in
    ``workers`` processes (0: in line), so that rendering overlaps the calibration. ``preset``
    is a sensor spec (``data.synthetic.spec``: ``kitti`` or e.g. ``kitti:lidar=rosette``).
    """
    if dataset == "synthetic":
        from .data.synthetic import synthetic_config
        synthetic_config(preset)        # a malformed spec fails here, not in a worker
        yield from prefetched(SyntheticEvalFrame(preset, tuple(rig_offset)),
                              synthetic_eval_seeds(seed, frames or 200), workers)
        return
    if not root:
        raise ValueError(f"--root is required for --dataset {dataset}")
    if dataset == "real":
        from .data.real import load_real_frames
        items: Iterable[Frame] = load_real_frames(root)
    else:
        from .data.real import open_dataset
        kwargs = {"sequence": sequence} if dataset == "kitti_odometry" else {}
        items = open_dataset(dataset, root, **kwargs)
    n = len(items) if frames is None else min(frames, len(items))  # type: ignore[arg-type]
    for i in range(n):
        yield items[i]  # type: ignore[index]


def per_step_summary(errors: list[list[dict]]) -> list[dict]:
    """``errors[step]`` = per-frame error dicts → the JSON ``per_step`` list."""
    out = []
    for s, errs in enumerate(errors):
        summary = summarize_errors(errs)
        out.append({"step": s + 1, **{k: summary[k] for k in METRIC_KEYS},
                    "L1": summary["L1"], "L2": summary["L2"]})
    return out


def baseline_summary(errors: list[dict]) -> dict:
    """Return the ``per_step`` fields (without ``step``) of a baseline.

    The start's errors, or those of answering the nominal rig.
    """
    row = per_step_summary([errors])[0]
    row.pop("step")
    return row


def format_table(per_step: list[dict], title: str = "", baselines: dict | None = None) -> str:
    """Format the paper's Table I columns, one row a step.

    ``baselines`` (``{name: row}``, e.g. the start and the nominal rig) are rows of their own
    below.
    """
    rows = [(str(r["step"]), r) for r in per_step]
    rows += [(name, r) for name, r in (baselines or {}).items() if r is not None]
    wl = max(4, *(len(label) for label, _ in rows)) if rows else 4
    head = (f"{'step':>{wl}} | {'rot RMSE (°)':>15} | {'rot MAE (°)':>15} | "
            f"{'trans RMSE (cm)':>15} | {'trans MAE (cm)':>15} | {'L1':>6} | {'L2':>6}")
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    for label, r in rows:
        cells = [f"{r[k]['mean']:7.3f}±{r[k]['std']:<7.3f}" if r[k] is not None else f"{'–':>15}"
                 for k in METRIC_KEYS]
        l1 = f"{100 * r['L1']:5.1f}%" if r["L1"] is not None else "   –  "
        l2 = f"{100 * r['L2']:5.1f}%" if r["L2"] is not None else "   –  "
        lines.append(f"{label:>{wl}} | " + " | ".join(cells) + f" | {l1} | {l2}")
    return "\n".join(lines)


def evaluate(calibrator: Calibrator, frames: Iterable[Frame], steps: int,
             perturb_range: tuple[float, float] | None, perturb_rows: np.ndarray | None,
             seed: int, draws: int = 1, batch: int = 4, progress: bool = True,
             confidence: bool = False) -> dict:
    """Calibrate every frame (``draws`` perturbations each) and summarise per step.

    Distorted images are rectified first (``undistort_frame``), as the pipeline does; each draw
    is calibrated as a single start (its own point choice). With ``confidence``, each sample goes
    through the ``ConfidenceEstimator`` (K hypotheses and the alignment signal), one at a time,
    and the result gains the ``"confidence"`` block. ``latency_ms.median_per_frame``: wall-clock
    milliseconds of one start's calibration (with ``confidence``: everything the estimator does
    for it; without: a batch's time shared among its starts).
    """
    estimator = None
    confidences: list[float] = []
    labels: list[bool] = []
    if confidence:
        from .confidence import ConfidenceEstimator
        estimator = ConfidenceEstimator(calibrator)
    rng = np.random.default_rng(seed)
    errors: list[list[dict]] = [[] for _ in range(steps)]
    initial: list[dict] = []
    nominal: list[dict] = []
    pending: list[tuple[Frame, np.ndarray]] = []
    n_frames, n_samples, row, t0 = 0, 0, 0, time.time()
    latencies: list[float] = []

    def flush() -> None:
        nonlocal n_samples
        if not pending:
            return
        if estimator is not None:
            results = []
            for f, Ts in pending:
                res = []
                for T in Ts:     # one start at a time, as the node calibrates
                    t_start = time.perf_counter()
                    res.append(estimator(f.image, f.points, f.K, T, steps, f.D,
                                         f.distortion_model))
                    latencies.append((time.perf_counter() - t_start) * 1e3)
                for r in res:
                    confidences.append(r.confidence)
                    labels.append(bool(calibration_errors(r.result.T_cl, f.T_gt)["L2"][0]))
                results.append([r.result for r in res])
        else:
            t_start = time.perf_counter()
            results = calibrator.calibrate_batch(
                [(f.image, f.points, f.K, T) for f, T in pending], steps)
            starts = sum(len(T) for _, T in pending)
            latencies.extend([(time.perf_counter() - t_start) * 1e3 / starts] * starts)
        for (frame, T_inits), res in zip(pending, results):
            initial.append(calibration_errors(T_inits, np.broadcast_to(frame.T_gt, T_inits.shape)))
            T_nom = frame.meta.get("T_nominal") if isinstance(frame.meta, dict) else None
            if T_nom is not None:
                nominal.append(calibration_errors(T_nom, frame.T_gt))
            for r in res:
                for s in range(steps):
                    errors[s].append(calibration_errors(r.per_step[s], frame.T_gt))
                n_samples += 1
        pending.clear()

    for frame in frames:
        if frame.T_gt is None:
            raise ValueError(f"frame {frame.frame_id}: no ground-truth extrinsic to evaluate "
                             "against")
        frame = undistort_frame(frame)   # the network is a pinhole model; the pipeline does it too
        if perturb_rows is not None:
            if row + draws > len(perturb_rows):
                raise ValueError(f"perturbation file has {len(perturb_rows)} rows, "
                                 f"fewer than frames × draws")
            xi = perturb_rows[row:row + draws]
            row += draws
        else:
            xi = sample_perturbation(rng, perturb_range[0], perturb_range[1], draws)
        pending.append((frame, np.stack([perturb(frame.T_gt, x) for x in xi])))
        n_frames += 1
        if len(pending) >= batch:
            flush()
        if progress and n_frames % 10 == 0:
            rate = n_frames / (time.time() - t0)
            print(f"  {n_frames} frames ({rate:.2f} frames/s)", file=sys.stderr, flush=True)
    flush()
    if n_frames == 0:
        raise ValueError("no frames to evaluate")
    out = {"frames": n_frames, "samples": n_samples, "per_step": per_step_summary(errors),
           "initial": baseline_summary(initial),
           "latency_ms": {"median_per_frame": float(np.median(latencies))}}   # per start
    if nominal:
        out["nominal_baseline"] = baseline_summary(nominal)
    if estimator is not None:
        from .confidence import confidence_report
        out["confidence"] = confidence_report(np.array(confidences), np.array(labels),
                                              estimator.mapping.threshold)
        out["confidence"]["mapping"] = estimator.mapping.fit
    return out


class _EvalParser(argparse.ArgumentParser):
    """The parser of ``projfusion-eval``, which folds the synthetic sensor options.

    ``--lidar``, ``--camera``, ``--condition``, ``--speed``, ``--yaw-rate`` and
    ``--time-offset`` become part of ``preset`` as a sensor spec (``kitti:lidar=rosette,...``;
    ``kitti`` alone when none is given), which is what :func:`iter_frames` and
    ``evaluate_window.iter_drives`` take.
    """

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        sensors = (ns.lidar, ns.camera, ns.condition, ns.speed, ns.yaw_rate, ns.time_offset,
                   ns.instant_scans)
        if ns.street and (ns.dataset != "synthetic" or ns.window is None):
            self.error("--street: only with --dataset synthetic and --window")
        if any(v is not None for v in sensors):
            if ns.dataset != "synthetic":
                self.error("--lidar / --camera / --condition / --speed / --yaw-rate / "
                           "--time-offset / --instant-scans: only with --dataset synthetic")
            from .data.synthetic import sensor_spec
            try:
                ns.preset = sensor_spec(ns.preset, ns.lidar,
                                        None if ns.camera is None else tuple(ns.camera),
                                        ns.condition, ns.speed, ns.yaw_rate, ns.time_offset,
                                        bool(ns.instant_scans))
            except ValueError as exc:
                self.error(str(exc))
        return ns, rest


def _camera_arg(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected > 0, got {text}")
    return value


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """``--help`` with each option's default appended, where it has one the text does not say.

    (None, False and empty defaults mean "not given" and are not shown; the epilog keeps its
    line breaks.)
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (default in (None, False, [], argparse.SUPPRESS) or "%(default)" in text
                or "default" in text.lower() or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


_DESCRIPTION = """\
the paper's metrics (Table I columns: rotation and translation RMSE / MAE, L1 / L2 success
rates) of the network's estimate after each refinement step, on synthetic scenes or a data set;
with --window, of drives through the windowed calibrator that the node runs."""

_EPILOG = """examples:
  # 200 synthetic scenes, each started 10 deg / 0.5 m (at most) off, 3 network steps
  projfusion-eval --dataset synthetic --frames 200 --perturb 10 0.5 --steps 3

  # the real frames beside the repository, summary written as JSON
  projfusion-eval --dataset real --root ../shared/data/real --json out/eval_real.json

RMSE / MAE of a sample: the norm / the mean absolute value of its 3 rotation errors (x-y-z
Euler angles of T_pred T_gt^-1, deg) or translation errors (cm); the table: mean ± std.
L1 / L2: the share of samples whose rotation error is below 1 deg and translation error below
2.5 cm (L1), below 2 deg and 5 cm (L2)."""


def build_parser() -> argparse.ArgumentParser:
    from .data.synthetic import CONDITIONS, LIDAR_KINDS
    from .data.synthetic.sweep import add_motion_arguments
    p = _EvalParser(prog="projfusion-eval", description=_DESCRIPTION, epilog=_EPILOG,
                    formatter_class=_HelpFormatter)
    p.add_argument("--checkpoint", default=None, help="checkpoint (default: the shipped model)")
    p.add_argument("--dataset", choices=DATASETS, default="synthetic",
                   help="where the frames come from: synthetic scenes (rendered from --seed), "
                        "a KITTI odometry sequence or object folder, a nuScenes sample or "
                        "devkit root, OpenCalib samples, or real (the layout of "
                        "../shared/data/real); all but synthetic need --root")
    p.add_argument("--root", default=None, help="dataset root (not for synthetic)")
    p.add_argument("--sequence", default=None, help="KITTI odometry sequence, e.g. 13")
    p.add_argument("--preset", default="kitti", help="synthetic world preset: kitti or nuscenes")
    p.add_argument("--lidar", choices=LIDAR_KINDS, default=None,
                   help="synthetic LiDAR (default: the preset's spinning scanner, HDL-64 for "
                        "kitti, HDL-32 for nuscenes)")
    p.add_argument("--camera", type=_camera_arg, nargs=3, metavar=("WIDTH", "HEIGHT", "FX"),
                   default=None, help="synthetic camera: image size and focal length in pixels "
                                      "(fy = fx, principal point at the centre)")
    p.add_argument("--condition", choices=tuple(CONDITIONS), default=None,
                   help="synthetic conditions: clear (default), fog (LiDAR returns beyond 30 m "
                        "lost, near clutter, 50 m visibility), night (dark, noisy image)")
    add_motion_arguments(p)
    p.add_argument("--instant-scans", action="store_true", default=None,
                   help="synthetic: each scan measured at its image's instant whatever --speed "
                        "and --yaw-rate (no motion within the sweep): with --street, the same "
                        "drive's views without the sweep's distortion (the baseline)")
    p.add_argument("--seed", type=int, default=12345,
                   help="seed of the synthetic scenes (disjoint from the training scenes) and of "
                        "the perturbation draws; the same seed gives the same samples")
    p.add_argument("--frames", type=int, default=None,
                   help="number of frames (default: 200 synthetic scenes; every frame of a "
                        "data set)")
    p.add_argument("--draws", type=int, default=1, help="perturbations per frame")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--perturb", type=float, nargs=2, metavar=("DEG", "M"), default=None,
                   help="draw each sample's start T_init = G T_gt with rotation errors up to DEG "
                        "degrees and translation errors up to M metres (the paper's protocol; "
                        "default 10 0.5, with --window 2 0.1)")
    g.add_argument("--perturb-file", default=None, help="fixed perturbations, the authors' format")
    p.add_argument("--steps", type=int, default=3,
                   help="refinement steps of the network (each one re-projects with the previous "
                        "estimate); the table has one row a step")
    p.add_argument("--device", default="cpu",
                   help="torch device of the network: cpu, cuda, cuda:1, ...")
    p.add_argument("--precision", default="auto", choices=[*PRECISIONS, "auto"],
                   help="inference precision (default auto: bf16 where it is native and "
                        "measured faster, else fp32; the choice is printed)")
    p.add_argument("--batch", type=int, default=4, help="frames per encoder batch")
    p.add_argument("--confidence", action="store_true",
                   help="also score each estimate's confidence (K = 8 hypotheses + alignment) and "
                        "report its AUROC for L2 success")
    p.add_argument("--detect-miscalibration", type=float, nargs=2, metavar=("DEG", "M"),
                   default=None,
                   help="run the network-free alignment detector on the frames: reference "
                        "extrinsic vs --trials perturbations of exactly DEG degrees and M metres")
    p.add_argument("--trials", type=int, default=20,
                   help="with --detect-miscalibration: perturbations scored per frame")
    w = p.add_argument_group("windows (drives through the windowed calibrator)")
    w.add_argument("--window", type=int, default=None, metavar="N",
                   help="window mode: N frames a drive (synthetic) or N frames spread over the "
                        "sequence for each start (real), fed in order from one perturbed start "
                        "through the windowed calibrator (default perturbation 2°/0.1 m)")
    w.add_argument("--drives", type=int, default=50, help="synthetic drives (window mode)")
    w.add_argument("--street", action="store_true",
                   help="synthetic window mode: each drive is ONE street driven through at "
                        "--speed / --yaw-rate, a frame every 0.1 s (consecutive scans overlap, "
                        "as a real drive's do) instead of a new street a frame")
    w.add_argument("--motion-compensation", choices=("off", "registration", "tf"),
                   default="off",
                   help="window mode: move each frame's points to its image's instant under "
                        "the ego-motion from scan-to-scan registration (motion.compensation, "
                        "as node and replay do) or, 'tf', from the synthetic world's poses (an "
                        "exact odometry); off: the points as delivered (the baseline)")
    w.add_argument("--accumulate-scans", type=int, default=1, metavar="N",
                   help="window mode with --motion-compensation: each view's points are N "
                        "consecutive scans, the earlier ones moved to the image's instant too "
                        "(lidar.accumulate_scans; synthetic drives render the sweeps before "
                        "each frame)")
    w.add_argument("--starts", type=int, default=30, help="starts on a real sequence (window mode)")
    p.add_argument("--rig-offset", type=float, nargs=2, metavar=("M", "DEG"), default=(0.0, 0.0),
                   help="synthetic: each scene's (window mode: each drive's) rig is the nominal "
                        "one moved by M metres and DEG degrees in random directions (plus the "
                        "usual jitter) (default 0 0: the nominal rig)")
    w.add_argument("--refine-network", choices=("auto", "always", "never"), default="auto",
                   help="when the windowed calibrator asks the network (refine.network)")
    w.add_argument("--min-confidence", type=float, default=0.5,
                   help="the gate of the 'accepted' stage (the node's min_confidence)")
    w.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a RefineSettings field (e.g. prior_weight=0.1); repeatable")
    w.add_argument("--refine-mapping", default=None,
                   help="confidence mapping JSON of the refinement (default: the shipped one)")
    p.add_argument("--render-workers", type=int, default=1,
                   help="processes rendering synthetic scenes (window mode: drives) ahead of the "
                        "calibration (0: render in line)")
    w.add_argument("--rows", default=None, help="write the per-window rows as JSON here")
    w.add_argument("--keep-rows", action="store_true", help="keep the rows in --json too")
    w.add_argument("--rows-every-frame", action="store_true",
                   help="--rows also get the estimate after every earlier frame of each window "
                        "(partly filled windows: what the node publishes; for fitting)")
    p.add_argument("--json", default=None, help="write the summary as JSON here")
    p.add_argument("--quiet", action="store_true",
                   help="no progress and no precision line on stderr (the table is printed)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.detect_miscalibration is not None:
        return detect_main(args)
    if args.window is not None:
        from .evaluate_window import window_main
        if args.window < 1:
            print("projfusion-eval: error: --window must be >= 1", file=sys.stderr)
            return 2
        return window_main(args)
    try:
        calibrator = Calibrator.from_checkpoint(args.checkpoint, args.device, args.precision)
        if not args.quiet:
            print(f"precision {calibrator.precision} ({calibrator.precision_reason})",
                  file=sys.stderr)
        rows = read_perturbation_file(args.perturb_file) if args.perturb_file else None
        rng_range = tuple(args.perturb) if args.perturb else (10.0, 0.5)
        frames = iter_frames(args.dataset, args.root, args.frames, args.seed, args.sequence,
                             args.preset, tuple(args.rig_offset), args.render_workers)
        result = evaluate(calibrator, frames, args.steps, None if rows is not None else rng_range,
                          rows, args.seed, args.draws, args.batch, progress=not args.quiet,
                          confidence=args.confidence)
    except (OSError, ValueError, ImportError) as exc:
        print(f"projfusion-eval: error: {exc}", file=sys.stderr)
        return 2
    what = (f"perturbation file {args.perturb_file}" if rows is not None
            else f"perturbation {rng_range[0]:g}°/{rng_range[1]:g} m")
    if args.dataset == "synthetic":
        result["sensors"] = args.preset
    print(format_table(result["per_step"], f"{args.dataset}: {result['frames']} frames, "
                                           f"{result['samples']} samples, {what}"
                                           f"{motion_note(args)}",
                       {"start": result["initial"],
                        "nominal rig": result.get("nominal_baseline")}))
    if "confidence" in result:
        c = result["confidence"]
        print(f"confidence: AUROC(L2) {c['auroc_L2']}, threshold {c['threshold']:.3f}: "
              f"{c['fraction_above_threshold']:.1%} of samples above, L2 among them "
              f"{c['L2_above_threshold']}")
    _write_json(args.json, result)
    return 0


def motion_note(args: argparse.Namespace) -> str:
    """Return ", 15 m/s, 0.2 rad/s, image +0.02 s, ..." for a run with motion, else "".

    The synthetic vehicle's motion, instant scans, street drives, and (any data set) the motion
    compensation when it is on.
    """
    parts = []
    if args.dataset == "synthetic":
        from .data.synthetic import synthetic_config
        cfg = synthetic_config(args.preset)
        parts += [f"{cfg.ego_speed_mps:g} m/s"] if cfg.ego_speed_mps else []
        parts += [f"{cfg.ego_yaw_rate_rps:g} rad/s"] if cfg.ego_yaw_rate_rps else []
        parts += [f"image {cfg.camera_time_offset_s:+g} s"] if cfg.camera_time_offset_s else []
        parts += ["instant scans"] if cfg.lidar_instant_scans else []
        parts += ["one street a drive"] if getattr(args, "street", False) else []
    mode = getattr(args, "motion_compensation", "off")
    parts += [f"motion compensation {mode}"] if mode != "off" else []
    n = getattr(args, "accumulate_scans", 1)
    parts += [f"{n} scans a view"] if n != 1 else []
    return "".join(f", {p}" for p in parts)


def _write_json(path: str | None, result: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as f:
            json.dump(result, f, indent=2)


def detect_main(args: argparse.Namespace) -> int:
    """``--detect-miscalibration DEG M``: AUROC of the alignment detector per dataset.

    ``--dataset real``: per data-set folder (``rigs/dgp_ddad_scene_01``, ...).
    """
    from .data.real import frame_rig
    from .signal.detector import DETECTOR_LIDAR_KW, DETECTOR_STATISTIC, miscalibration_auroc
    deg, m = args.detect_miscalibration
    try:
        if args.dataset == "synthetic":
            frames = list(iter_frames("synthetic", None, args.frames or 20, args.seed,
                                      preset=args.preset))
            groups = {"synthetic": frames}
        else:
            frames = list(iter_frames(args.dataset, args.root, args.frames, args.seed,
                                      args.sequence))
            groups: dict[str, list] = {}
            for f in frames:
                key = frame_rig(f) if args.dataset == "real" else args.dataset
                groups.setdefault(key, []).append(f)
        per_dataset = {name: miscalibration_auroc(fs, deg, m, args.trials, args.seed)
                       for name, fs in groups.items()}
    except (OSError, ValueError, ImportError) as exc:
        print(f"projfusion-eval: error: {exc}", file=sys.stderr)
        return 2
    overall = miscalibration_auroc(frames, deg, m, args.trials, args.seed)
    print(f"miscalibration detection at {deg:g}°/{m:g} m, {args.trials} trials per frame "
          f"(statistic {DETECTOR_STATISTIC}, LiDAR edges {DETECTOR_LIDAR_KW}):")
    for name, r in per_dataset.items():
        print(f"  {name:<24} AUROC {r['auroc']:.3f} ({r['frames']} frames)")
    print(f"  {'all':<24} AUROC {overall['auroc']:.3f} ({overall['frames']} frames)")
    result = {"miscalibration": {"auroc": overall["auroc"], "frames": overall["frames"],
                                 "trials": args.trials, "statistic": DETECTOR_STATISTIC,
                                 "lidar_kw": dict(DETECTOR_LIDAR_KW),
                                 "per_dataset": {k: {"auroc": v["auroc"], "frames": v["frames"]}
                                                 for k, v in per_dataset.items()}}}
    _write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
