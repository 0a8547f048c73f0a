"""``projfusion-eval --window N``: drives through the windowed calibrator, errors per window.

A *window* is one drive's frames (synthetic: a drive of N scenes through one rig,
``--rig-offset M DEG`` away from the nominal mount; real: N frames spread over a sequence, a
different set for each of ``--starts`` starts; ``--dataset real``: each single frame of a
``real/`` folder, ``--starts`` times; distorted images are rectified first, as the pipeline
does) fed in order, from ONE perturbed start, through
:class:`projfusion_core.refine.WindowedCalibrator` — the policy the node and the replay use.
Each window gives the errors against the drive's ground truth of

* ``initial``: the start,
* ``network``: the network alone on the window's last frame from the start (3 steps),
* ``refined``: the windowed calibrator's final estimate,
* ``accepted``: the extrinsic the node's gate (``RefinementGate``: ``--min-confidence``, the
  3.5-σ deadband, 0.5° / 2 cm a frame, moves backed by the window's views, nothing from
  fewer than 3 views) has accepted at the end, starting at the start,

and, for synthetic drives, ``nominal_baseline``: the error of answering the nominal rig (what a
model that learnt the training rig would say). The confidence is the one the node would
publish for the final estimate; its AUROC for L2 success is over the windows.

For ``--dataset real`` each row names its data-set folder (``rig``: the frame's
``meta["rig"]``, e.g. ``rigs/dgp_ddad_scene_01``) and the result's ``rigs`` holds, per folder,
the stages, the fraction of windows whose rotation error the refinement reduced and the mean
translation error before and after (:func:`rig_summaries`), printed below the pooled table.

Synthetic scenes are rendered in a worker process while the previous drive is calibrated.
"""
from __future__ import annotations

from dataclasses import dataclass
import sys
import time
from typing import Any, Iterator

import numpy as np

from .data.drives import Drive, sequence_drive, spread_indices, synthetic_drive
from .data.perturbation import perturb, sample_perturbation
from .data.prefetch import prefetched
from .geometry import calibration_errors
from .motion import PoseEgoMotion, PoseLookupError

__all__ = ["window_stage_summary", "evaluate_windows", "iter_drives", "format_window_table",
           "rig_summaries", "format_rig_table", "STAGES"]

STAGES = ("initial", "network", "refined", "accepted")


def _stats(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "std": float(np.std(x))}


def window_stage_summary(stage: str, errors: list[dict]) -> dict:
    """Build the JSON block of one stage.

    Rotation / translation error statistics and L1 / L2 rates over the windows (``errors``:
    ``calibration_errors`` dicts, one a window).
    """
    return _stage_block(stage, [_err_row(e) for e in errors])


def _rows_stage_summary(stage: str, rows: list[dict]) -> dict:
    """Build :func:`window_stage_summary`'s block from the rows' ``_err_row`` of ``stage``."""
    return _stage_block(stage, [r[stage] for r in rows])


def _stage_block(stage: str, errs: list[dict]) -> dict:
    """Return a stage's block from its windows' :func:`_err_row` entries."""
    rot = np.array([e["rot"] for e in errs], dtype=np.float64)
    tr = np.array([e["trans"] for e in errs], dtype=np.float64)
    return {"stage": stage, "rot_rmse_deg": _stats(rot), "trans_rmse_cm": _stats(tr),
            "L1": float(np.mean([e["L1"] for e in errs])),
            "L2": float(np.mean([e["L2"] for e in errs])), "n": int(rot.size)}


def rig_summaries(rows: list[dict]) -> dict[str, dict]:
    """Per data-set folder (``row["rig"]``, in first-seen order) figures of the window rows.

    Each: ``windows``, ``drives`` (the frames / drives seen), ``stages`` (as the pooled ones:
    initial, network, refined, accepted, those the rows hold), ``rotation_reduced`` (the
    fraction of windows whose refined rotation error is below the start's; ``_count`` the
    number) and ``translation_cm`` (mean ``before`` = start, ``after`` = refined). Rows without
    a ``rig`` are left out (synthetic drives).
    """
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("rig"):
            groups.setdefault(str(r["rig"]), []).append(r)
    out: dict[str, dict] = {}
    for rig, rs in groups.items():
        reduced = sum(r["refined"]["rot"] < r["initial"]["rot"] for r in rs)
        out[rig] = {
            "windows": len(rs), "drives": sorted({str(r["drive"]) for r in rs}),
            "stages": [_rows_stage_summary(s, rs) for s in STAGES if all(s in r for r in rs)],
            "rotation_reduced": reduced / len(rs), "rotation_reduced_count": int(reduced),
            "translation_cm": {"before": float(np.mean([r["initial"]["trans"] for r in rs])),
                               "after": float(np.mean([r["refined"]["trans"] for r in rs]))}}
    return out


@dataclass(frozen=True)
class _DriveFrames:
    """``seed → the drive's frames`` (picklable, for rendering in worker processes).

    ``preset``: a sensor spec (``data.synthetic.spec``: ``kitti``, ``kitti:lidar=rosette``, ...).
    """

    frames: int
    preset: str
    rig_offset: tuple[float, float]
    street: bool = False

    def __call__(self, seed: int) -> list:
        from .data.synthetic import synthetic_config
        from .data.synthetic.sweep import motion_meta
        cfg = synthetic_config(self.preset)
        fr = list(synthetic_drive(seed, self.frames, cfg, self.rig_offset, self.street))
        for f in fr:        # what crosses the process boundary: the sweep's timing only
            f.meta = motion_meta(f.meta)
        return fr


def iter_drives(dataset: str, root: str | None, seed: int, drives: int, window: int,
                starts: int, rig_offset=(0.0, 0.0), sequence: str | None = None,
                preset: str = "kitti", workers: int = 1,
                street: bool = False) -> Iterator[tuple[Drive, list]]:
    """Yield ``(drive, frames)`` of each window, in order.

    Synthetic drives ``seed·1000 + d`` (rendered ``workers`` drives ahead in worker processes; 0:
    in line), or for a real data set ``starts`` sets of ``window`` frames spread over it
    (``spread_indices`` with a generator seeded by ``seed``). ``preset``: the synthetic sensor
    spec (``kitti``, ``kitti:lidar=rosette,condition=fog``, ...; ``data.synthetic.spec``);
    ``street``: each synthetic drive one street driven through (``synthetic_drive``).
    """
    if dataset == "synthetic":
        seeds = [seed * 1000 + d for d in range(drives)]
        from .data.synthetic import synthetic_config
        cfg = synthetic_config(preset)
        rendered = prefetched(_DriveFrames(window, preset, tuple(rig_offset), bool(street)),
                              seeds, workers)
        for s, frames in zip(seeds, rendered):
            yield synthetic_drive(s, window, cfg, tuple(rig_offset), bool(street)), frames
        return
    if not root:
        raise ValueError(f"--root is required for --dataset {dataset}")
    from .data.preprocessing import undistort_frame
    if dataset == "real":      # every frame is a drive of its own (window 1), ``starts`` times
        from .data.real import load_real_frames
        for f in load_real_frames(root):
            f = undistort_frame(f)          # the pipeline rectifies before calibrating too
            for _ in range(starts):
                yield (Drive(name=f.frame_id, T_gt=f.T_gt, T_nominal=None, length=1,
                             load=lambda i, f=f: f), [f])
        return
    from .data.real import open_dataset
    kwargs = {"sequence": sequence} if dataset == "kitti_odometry" else {}
    ds = open_dataset(dataset, root, **kwargs)
    rng = np.random.default_rng([int(seed), 0x5EC])
    for _ in range(starts):
        idx = spread_indices(len(ds), window, rng)
        d = sequence_drive(ds, idx, consecutive=dataset == "kitti_odometry")
        yield d, [undistort_frame(f) for f in d]


def frame_clock(drive: Drive, i: int, frame) -> tuple[int, int]:
    """Return (cloud stamp ns, image stamp ns) of frame ``i`` of a drive.

    Synthetic frames: the cloud stamped at its sweep's start (``drive.stamp_ns(i)``), the image
    ``meta["image_time_s"]`` later. Recorded frames (``meta["index"]``, one every
    ``drive.period_s``): the image at ``index·period_s`` and the cloud half a sweep before it —
    KITTI's camera is triggered when the LiDAR faces forward, mid-sweep.
    """
    meta = frame.meta or {}
    if "image_time_s" in meta:
        cloud = drive.stamp_ns(i)
        return cloud, cloud + int(round(float(meta["image_time_s"]) * 1e9))
    index = meta.get("index", i)
    try:
        index = int(index)
    except (TypeError, ValueError):
        index = i
    image = int(round(index * drive.period_s * 1e9))
    return image - int(round(0.5 * drive.period_s * 1e9)), image


def _compensated_view(compensator, drive: Drive, i: int, frame):
    """Return frame ``i``'s ``CompensatedView``, the points moved to its image's instant.

    (As they are when the ego-motion is unknown; with ``accumulate_scans`` > 1 the scans before
    it too.)

    The recording's scans just before the frame (``drive.previous``) are registered first when
    the drive has them, oldest first, as a node sees every cloud (a synthetic frame's own
    previous sweeps: the scans of the frames before, other streets, are forgotten first).
    """
    if drive.previous is not None:
        reset = False
        for back in range(max(1, compensator.settings.accumulate_scans - 1), 0, -1):
            prev = drive.previous(i, back)
            if prev is None:
                continue
            if "image_time_s" in (prev.meta or {}):     # synthetic: a sweep before frame i
                if not reset:
                    compensator.reset()
                    reset = True
                c_prev = drive.stamp_ns(i) - int(round(back * drive.period_s * 1e9))
            else:                                       # recorded: by its own index
                c_prev, _ = frame_clock(drive, i, prev)
            _world_odometry(compensator, prev, c_prev)
            compensator.observe(prev.points, (prev.meta or {}).get("point_time_s"), c_prev)
    cloud, image = frame_clock(drive, i, frame)
    _world_odometry(compensator, frame, cloud)
    return compensator.compensate_view(frame.points, (frame.meta or {}).get("point_time_s"),
                                       cloud, image)


def _no_pose(t_s: float) -> np.ndarray:
    raise PoseLookupError("no frame's poses yet")


def _world_odometry(compensator, frame, cloud_ns: int) -> None:
    """With ``motion.compensation: tf``: the poses of ``frame``'s synthetic world (exact odometry).

    The compensator's :class:`~projfusion_core.motion.PoseEgoMotion` looks the LiDAR up in the
    world of the frame (each synthetic frame of a drive of separate streets has its own), its
    sweep starting at ``cloud_ns``. ValueError for a frame without the world's poses.
    """
    if compensator.settings.mode != "tf":
        return
    meta = frame.meta or {}
    if "T_world_lidar" not in meta:
        raise ValueError("--motion-compensation tf: needs the synthetic world's poses (the "
                         "frames of a recorded drive have no odometry here)")
    from projfusion_core.data.synthetic.sweep import lidar_pose_at
    start_s = cloud_ns * 1e-9
    compensator.estimator.pose_at = lambda t_s: lidar_pose_at(meta, t_s - start_s)


def tf_compensator(settings):
    """Return a ``MotionCompensator`` of ``settings`` whose ego-motion comes from poses."""
    from .compensation import MotionCompensator
    return MotionCompensator(settings, PoseEgoMotion(_no_pose, span_s=settings.sweep_period_s))


def _motion_block(reports: list[dict]) -> dict:
    """Sum the windows' ``MotionCompensator.report()`` dicts into the result's ``"motion"``."""
    reasons: dict[str, int] = {}
    for r in reports:
        for k, v in r["not_compensated"].items():
            reasons[k] = reasons.get(k, 0) + int(v)
    med = [r["median_speed_mps"] for r in reports if r["median_speed_mps"] is not None]
    mx = [r["max_speed_mps"] for r in reports if r["max_speed_mps"] is not None]
    return {"compensation": reports[0]["compensation"] if reports else "off",
            "accumulate_scans": reports[0]["accumulate_scans"] if reports else 1,
            "frames_compensated": int(sum(r["frames_compensated"] for r in reports)),
            "not_compensated": reasons,
            "median_speed_mps": float(np.median(med)) if med else None,
            "max_speed_mps": float(max(mx)) if mx else None}


def evaluate_windows(windowed_factory, network: Any, drives, perturb_range: tuple[float, float],
                     seed: int, steps: int = 3, progress: bool = True,
                     every_frame: bool = False, gate_factory=None,
                     confidence_threshold: float = 0.5, min_views: int = 3,
                     compensator_factory=None) -> dict:
    """Run every window (see the module docstring).

    ``windowed_factory()`` makes a fresh ``WindowedCalibrator`` per window; ``network`` (or None)
    gives the ``network`` stage; ``gate_factory(T_start)`` (or None) the node's gate, whose accepted
    extrinsic at the end of the window is the ``accepted`` stage (what ``~/extrinsic`` would say);
    ``confidence_threshold``: the gate the confidence block reports against (the node's
    ``min_confidence``); as in the node, the gate sees no estimate of a window of fewer than
    ``min_views`` views (``refine.min_views``) and moves only where the window's views back the move
    (``WindowedCalibrator.supports``). With ``every_frame`` the result's ``frame_rows`` hold the
    estimate after every earlier frame of each window too (partly filled windows, as the node
    publishes them). ``compensator_factory()`` (or None: the points as delivered) makes a
    fresh :class:`projfusion_core.compensation.MotionCompensator` per window, whose output the
    calibrator sees (the network stage too); the result's ``"motion"`` sums their counters.
    """
    rng = np.random.default_rng([int(seed), 0xA11])
    motion_reports: list[dict] = []
    errs: dict[str, list] = {s: [] for s in STAGES}
    nominal: list = []
    rows: list[dict] = []
    frame_rows: list[dict] = []
    confidences, labels = [], []
    t0 = time.time()
    update_ms: list[float] = []
    for w, (drive, frames) in enumerate(drives):
        T_gt = drive.T_gt
        if T_gt is None:
            raise ValueError(f"{drive.name}: no ground-truth extrinsic to evaluate against")
        xi = sample_perturbation(rng, perturb_range[0], perturb_range[1], 1)[0]
        T0 = perturb(T_gt, xi)
        wc = windowed_factory()
        gate = gate_factory(T0) if gate_factory is not None else None
        T = T0
        est = None
        comp = compensator_factory() if compensator_factory is not None else None
        points = []
        for i, f in enumerate(frames):
            pts, rings = f.points, None
            if comp is not None:
                view = _compensated_view(comp, drive, i, f)
                # (the rings of the scans as delivered: see ``compensate_view``)
                pts, rings = view.points, view.rings
            points.append(pts)
            est = wc.update(f.image, pts, f.K, drive.stamp_ns(i), T, steps=steps, rings=rings)
            T = est.T_cl
            if gate is not None and est.window["frames"] >= min_views:
                gate.update(T, est.confidence, est.covariance, drive.stamp_ns(i) * 1e-9,
                            support=wc.supports)
            update_ms.append(est.timings["window_update_ms"] + est.timings["evidence_ms"])
            if every_frame and i < len(frames) - 1:
                frame_rows.append({"window": w, "drive": drive.name, "frame": i,
                                   **_estimate_row(est, calibration_errors(T, T_gt),
                                                   wc.settings)})
        e_init = calibration_errors(T0, T_gt)
        e_ref = calibration_errors(T, T_gt)
        errs["initial"].append(e_init)
        errs["refined"].append(e_ref)
        if gate is not None:
            errs["accepted"].append(calibration_errors(gate.accepted_T, T_gt))
        row = {"window": w, "drive": drive.name, "frames": len(frames),
               **({"rig": frames[-1].meta["rig"]} if frames[-1].meta.get("rig") else {}),
               "initial": _err_row(e_init),
               **_estimate_row(est, e_ref, wc.settings)}
        if gate is not None:
            row["accepted"] = _err_row(errs["accepted"][-1])
        if comp is not None:
            motion_reports.append(comp.report())
        if network is not None:
            last = frames[-1]
            res = network.calibrate(last.image, points[-1], last.K, T0, steps=steps)
            e_net = calibration_errors(res.T_cl, T_gt)
            errs["network"].append(e_net)
            row["network"] = _err_row(e_net)
        if drive.T_nominal is not None:
            e_nom = calibration_errors(drive.T_nominal, T_gt)
            nominal.append(e_nom)
            row["nominal"] = _err_row(e_nom)
        rows.append(row)
        confidences.append(est.confidence)
        labels.append(bool(e_ref["L2"][0]))
        if progress:
            r = row["refined"]
            print(f"  window {w + 1}: {row['initial']['rot']:.2f}°/{row['initial']['trans']:.1f} cm"
                  f" -> {r['rot']:.3f}°/{r['trans']:.2f} cm, confidence {est.confidence:.2f} "
                  f"({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    if not rows:
        raise ValueError("no windows to evaluate")
    out = {"mode": "window", "windows": len(rows),
           "stages": [window_stage_summary(s, errs[s]) for s in STAGES if errs[s]],
           "perturbation": {"max_rot_deg": perturb_range[0], "max_trans_m": perturb_range[1],
                            "seed": seed},
           "latency_ms": {"frame_update_median": float(np.median(update_ms)),
                          "frame_update_p95": float(np.percentile(update_ms, 95))},
           "rows": rows}
    rigs = rig_summaries(rows)
    if rigs:
        out["rigs"] = rigs
    if motion_reports:
        out["motion"] = _motion_block(motion_reports)
    if every_frame:
        out["frame_rows"] = frame_rows
    if nominal:
        out["nominal_baseline"] = window_stage_summary("nominal_baseline", nominal)
    from .confidence import confidence_report
    conf = np.array(confidences)
    lab = np.array(labels)
    out["confidence"] = confidence_report(conf, lab, confidence_threshold)
    return out


def _estimate_row(est: Any, e: dict, settings: Any) -> dict:
    """Return what a row keeps of an estimate.

    Confidence, window fill, errors, std (and its curvature part, the covariance scale and
    systematic term it was made with: metres, degrees for this window's views), features.
    ``settings``: the ``RefineSettings`` it was made with.
    """
    information_scale = settings.information_scale
    systematic_std = settings.search(views=est.window["frames"]).systematic_std(
        est.window["frames"])
    return {"window_frames": est.window["frames"], "confidence": est.confidence,
            "refined": _err_row(e), "refined_error_vector": _err_vector(e),
            "std": [float(v) for v in est.refinement.std],
            "std_curvature": [float(v) for v in est.refinement.std_curvature],
            "information_scale": float(information_scale),
            "systematic_std": list(systematic_std),
            "features": {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                         for k, v in est.features.items()}}


def _err_row(e: dict) -> dict:
    return {"rot": float(e["rot_rmse_deg"][0]), "trans": float(e["trans_rmse_cm"][0]),
            "L1": bool(e["L1"][0]), "L2": bool(e["L2"][0])}


def _err_vector(e: dict) -> list[float]:
    """List the translation (cm) then rotation (deg) errors per camera axis."""
    return [float(v) for v in e["trans_err_cm"][0]] + [float(v) for v in e["rot_err_deg"][0]]


def format_window_table(result: dict, title: str = "") -> str:
    """One row a stage (and the nominal-rig baseline): errors over the windows."""
    head = (f"{'stage':>16} | {'rot (°) mean / median':>22} | {'trans (cm) mean / median':>25} | "
            f"{'L1':>6} | {'L2':>6}")
    lines = [title] if title else []
    lines += [head, "-" * len(head)]
    blocks = list(result["stages"])
    if "nominal_baseline" in result:
        blocks.append(result["nominal_baseline"])
    for b in blocks:
        r, t = b["rot_rmse_deg"], b["trans_rmse_cm"]
        lines.append(f"{b['stage']:>16} | {r['mean']:9.3f} / {r['median']:<10.3f} | "
                     f"{t['mean']:10.2f} / {t['median']:<12.2f} | {100 * b['L1']:5.1f}% | "
                     f"{100 * b['L2']:5.1f}%")
    c = result.get("confidence")
    if c:
        au = "n/a" if c["auroc_L2"] is None else f"{c['auroc_L2']:.3f}"
        above = c["L2_above_threshold"]
        lines.append(f"confidence: AUROC(L2) {au}; {100 * c['fraction_above_threshold']:.1f}% of "
                     f"windows at or above {c['threshold']:.2f}, "
                     + ("none" if above is None else f"{100 * above:.1f}% of them within L2"))
    return "\n".join(lines)


def format_rig_table(rigs: dict[str, dict]) -> str:
    """Format one block a data-set folder (:func:`rig_summaries`).

    Its stages, then a line: the fraction of windows whose rotation error was reduced and the
    mean translation error of the start -> the refined estimate.
    """
    wk = max([len(k) for k in rigs] + [len("data-set folder")])
    head = (f"{'data-set folder':<{wk}} | {'stage':>8} | {'rot (°) mean / median':>22} | "
            f"{'trans (cm) mean / median':>25} | {'L1':>6} | {'L2':>6}")
    lines = [head, "-" * len(head)]
    for rig, g in rigs.items():
        for i, b in enumerate(g["stages"]):
            r, t = b["rot_rmse_deg"], b["trans_rmse_cm"]
            name = rig if i == 0 else ""
            lines.append(f"{name:<{wk}} | {b['stage']:>8} | {r['mean']:9.3f} / {r['median']:<10.3f}"
                         f" | {t['mean']:10.2f} / {t['median']:<12.2f} | {100 * b['L1']:5.1f}% | "
                         f"{100 * b['L2']:5.1f}%")
        tc = g["translation_cm"]
        lines.append(f"{'':<{wk}}   {g['windows']} windows of {len(g['drives'])} frames: "
                     f"rotation reduced {g['rotation_reduced_count']}/{g['windows']} "
                     f"({100 * g['rotation_reduced']:.1f}%), translation mean "
                     f"{tc['before']:.2f} -> {tc['after']:.2f} cm")
    return "\n".join(lines)


#: RefineSettings fields that ``projfusion-eval`` sets from options of their own
_OWN_OPTIONS = {"window_size": "--window", "network": "--refine-network"}


def _settings_overrides(pairs: list[str]) -> dict:
    """``["prior_weight=0.1", ...]`` → ``{"prior_weight": 0.1}`` for ``RefineSettings``."""
    import dataclasses
    import json

    from .refine.windowed import RefineSettings
    fields = {f.name for f in dataclasses.fields(RefineSettings)} - set(_OWN_OPTIONS)
    out = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        if key in _OWN_OPTIONS:
            raise ValueError(f"--refine-set {item!r}: {key} has its own option, "
                             f"{_OWN_OPTIONS[key]}")
        if not sep or key not in fields:
            raise ValueError(f"--refine-set {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(fields))}")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def window_main(args) -> int:
    """``projfusion-eval --window N`` (argparse namespace of ``evaluate.build_parser``)."""
    import json
    from pathlib import Path

    from .refine.windowed import RefineSettings, WindowedCalibrator, load_refine_mapping
    try:
        network = None
        if args.refine_network != "never":
            from .calibrator import Calibrator
            network = Calibrator.from_checkpoint(args.checkpoint, args.device, args.precision)
        settings = RefineSettings(window_size=args.window, network=args.refine_network,
                                  **_settings_overrides(args.refine_set))
        mapping = load_refine_mapping(args.refine_mapping)

        def factory():
            return WindowedCalibrator(network, settings, mapping)

        compensator_factory = None
        if args.motion_compensation != "off":
            from functools import partial

            from .compensation import MotionCompensator, MotionSettings
            motion = MotionSettings(mode=args.motion_compensation,
                                    accumulate_scans=args.accumulate_scans)
            compensator_factory = (partial(tf_compensator, motion) if motion.mode == "tf"
                                   else partial(MotionCompensator, motion))
        elif args.accumulate_scans != 1:
            raise ValueError("--accumulate-scans: needs --motion-compensation registration or tf "
                             "(the earlier scans are placed by the ego-motion)")

        perturb_range = tuple(args.perturb) if args.perturb else (2.0, 0.1)
        drives = iter_drives(args.dataset, args.root, args.seed, args.drives, args.window,
                             args.starts, tuple(args.rig_offset), args.sequence, args.preset,
                             workers=args.render_workers, street=args.street)
        from .fusion import RefinementGate

        def gate(T0):      # the node's gate with the shipped defaults (min_confidence 0.5, ...)
            return RefinementGate(min_confidence=args.min_confidence, T_initial=T0)

        result = evaluate_windows(factory, network, drives, perturb_range, args.seed,
                                  args.steps, progress=not args.quiet,
                                  every_frame=args.rows_every_frame, gate_factory=gate,
                                  confidence_threshold=args.min_confidence,
                                  compensator_factory=compensator_factory)
    except (OSError, ValueError, ImportError) as exc:
        print(f"projfusion-eval: error: {exc}", file=sys.stderr)
        return 2
    result["settings"] = {"window": args.window, "network": args.refine_network,
                          "rig_offset": list(args.rig_offset), "dataset": args.dataset,
                          "drives" if args.dataset == "synthetic" else "starts":
                              args.drives if args.dataset == "synthetic" else args.starts}
    from .evaluate import motion_note
    if args.dataset == "synthetic":
        result["settings"]["sensors"] = args.preset     # the spec: LiDAR, camera, motion
    title = (f"{args.dataset}: {result['windows']} windows of {args.window} frames, start "
             f"{perturb_range[0]:g}°/{perturb_range[1]:g} m"
             + (f", rig offset {args.rig_offset[0]:g} m / {args.rig_offset[1]:g}°"
                if args.dataset == "synthetic" else "") + motion_note(args))
    print(format_window_table(result, title))
    if result.get("motion"):
        m = result["motion"]
        speed = ("" if m["median_speed_mps"] is None else
                 f", ego speed median {m['median_speed_mps']:.2f} / max "
                 f"{m['max_speed_mps']:.2f} m/s")
        print(f"motion compensation {m['compensation']}: {m['frames_compensated']} frames "
              f"compensated, not: {m['not_compensated'] or 'none'}{speed}")
    if result.get("rigs"):
        print("\nper data-set folder:")
        print(format_rig_table(result["rigs"]))
    if args.rows:
        Path(args.rows).parent.mkdir(parents=True, exist_ok=True)
        Path(args.rows).write_text(json.dumps(result["rows"] + result.get("frame_rows", []),
                                              indent=1))
    result.pop("frame_rows", None)
    if not args.keep_rows:
        result.pop("rows")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0
