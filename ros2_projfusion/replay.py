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
overlay PNGs of the first, worst and last frames (the initial extrinsic, the estimate and the
ground truth one row each, with magnified crops of the strongest LiDAR depth edges) and
``report.png`` (errors, confidence and the gate's decisions over the frames).

A bag that is corrupt, truncated, lacks a topic or has one of the wrong type stops the replay
with one error line (exit code 1); the frames processed before stay in the outputs.
"""
from __future__ import annotations

import argparse
from collections import Counter
import csv
from dataclasses import dataclass, field
import json
from pathlib import Path
import sys
import time
from typing import Any, Iterable

import numpy as np

from .bags import (BagError, BagReader, CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, open_bag,
                   POINTCLOUD2, StaticTfBuffer, TF_MESSAGE)
from .conversions import (camera_info_to_intrinsics, compressed_image_to_rgb, image_to_rgb,
                          pointcloud2_to_xyzi, stamp_to_ns)
from .params import load_params_file, PipelineParams, pose_values

__all__ = ["main", "build_parser", "ReplayError", "ReplayOptions", "Replay", "RESULTS_COLUMNS",
           "PERTURB_MODES", "GROUND_TRUTH_SOURCES"]

PERTURB_MODES = ("auto", "frame", "bag")
GROUND_TRUTH_SOURCES = ("auto", "params", "tf_static", "none")
GT_PARAM = "ground_truth_extrinsic"
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
ERROR_FIELDS = ("rot_err_deg", "trans_err_cm")

RESULTS_COLUMNS = (
    ["bag", "frame", "image_stamp_ns", "points_stamp_ns", "dt_ms", "camera_frame", "lidar_frame"]
    + [f"init_{f}" for f in POSE_FIELDS] + [f"est_{f}" for f in POSE_FIELDS]
    + ["confidence", "accepted", "reason", "latency_ms"]
    + [f"gt_{f}" for f in POSE_FIELDS]
    + [f"init_{f}" for f in ERROR_FIELDS] + [f"est_{f}" for f in ERROR_FIELDS]
    + ["est_L1", "est_L2"] + [f"accepted_{f}" for f in ERROR_FIELDS]
    + ["fusion_reason", "changed"] + [f"accepted_{f}" for f in POSE_FIELDS]
)


class ReplayError(Exception):
    """A replay that cannot go on (bad bag, missing topic, ...): one line for the user."""


# ------------------------------------------------------------------------------ helpers
def _pose(T: np.ndarray | None) -> list:
    return [""] * 7 if T is None else pose_values(T)


class _Progress:
    """A one-line progress bar on stderr (only when enabled)."""

    def __init__(self, total: int | None, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.t0 = time.monotonic()
        self._last = 0.0
        self._shown = False

    def update(self, images: int, frames: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        rate = frames / max(now - self.t0, 1e-9)
        if self.total:
            frac = min(1.0, images / self.total)
            bar = "#" * int(round(30 * frac))
            head = f"[{bar:<30}] {images}/{self.total} images"
        else:
            head = f"{images} images"
        print(f"\rreplay: {head}, {frames} frames, {rate:.2f} frames/s", end="",
              file=sys.stderr, flush=True)
        self._shown = True

    def close(self) -> None:
        if self._shown:
            print(file=sys.stderr, flush=True)
            self._shown = False


@dataclass
class _Msg:
    """A converted message in the synchroniser (as the node keeps it)."""

    data: np.ndarray
    frame_id: str


@dataclass
class ReplayOptions:
    """What to replay and how (see :func:`build_parser` for the meaning)."""

    bags: list[str]
    params: Any
    out_dir: str
    ground_truth: str = "auto"
    perturb: tuple[float, float] | None = None
    perturb_mode: str = "auto"
    seed: int = 0
    max_frames: int | None = None
    node_timer: bool = False
    tf_topic: str = "/tf_static"
    overlays: bool = True
    overlay_edges_only: bool = False
    progress: bool = False


@dataclass
class _Record:
    """What is kept of a frame for the summary and the overlays."""

    index: int
    stamp_ns: int
    estimate: Any
    T_gt: np.ndarray | None
    badness: float | None = None


@dataclass
class _Stats:
    frames: int = 0
    estimates: int = 0
    accepted: int = 0
    changed: int = 0
    images: int = 0
    fusion_reasons: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    message_rejects: Counter = field(default_factory=Counter)
    latencies: list = field(default_factory=list)
    step_errors: list = field(default_factory=list)
    init_errors: list = field(default_factory=list)
    accepted_over_time: list = field(default_factory=list)
    frame_log: list = field(default_factory=list)   # per frame: errors, confidence, acceptance
    sync: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------ replay
class Replay:
    """Runs :class:`ReplayOptions` (use :meth:`run`); writes the outputs as it goes."""

    def __init__(self, options: ReplayOptions, calibrator: Any = None) -> None:
        self.opt = options
        self.params = options.params
        self.gt_params = self.params.ground_truth_extrinsic_matrix()
        if options.perturb_mode not in PERTURB_MODES:
            raise ValueError(f"--perturb-mode: expected one of {PERTURB_MODES}")
        if options.perturb_mode == "auto":   # a window refinement follows one start per bag
            options.perturb_mode = "bag" if self.params.refine_enabled else "frame"
        if options.ground_truth not in GROUND_TRUTH_SOURCES:
            raise ValueError(f"--ground-truth: expected one of {GROUND_TRUTH_SOURCES}")
        if options.ground_truth == "params" and self.gt_params is None:
            raise ValueError(f"--ground-truth params: the params file has no {GT_PARAM}")
        if options.perturb is not None and options.ground_truth == "none":
            raise ValueError("--perturb needs a ground truth; not with --ground-truth none")
        if options.perturb is not None and not (options.perturb[0] >= 0
                                                and options.perturb[1] >= 0):
            raise ValueError(f"--perturb: expected DEG >= 0 and M >= 0, got {options.perturb}")
        self.calibrator = calibrator  # None: loaded by run(), once the bags look right
        self.out = Path(options.out_dir)
        self.rng = np.random.default_rng(options.seed)
        self.stats = _Stats()
        self.records: dict[str, _Record] = {}
        self.error: str | None = None
        self.complete = False
        self.gt_sources: Counter = Counter()
        self.bag_infos: list[dict] = []
        self._csv = None
        self._writer = None

    # -------------------------------------------------------------- topics
    def _expected_topics(self) -> dict[str, tuple[str, str]]:
        p = self.params
        image_type = COMPRESSED_IMAGE if p.use_compressed else IMAGE
        return {"image_topic": (p.image_topic_resolved, image_type),
                "camera_info_topic": (p.camera_info_topic, CAMERA_INFO),
                "points_topic": (p.points_topic, POINTCLOUD2)}

    def check_bag(self, bag: BagReader) -> None:
        """Raise ReplayError unless the bag has the three input topics with the right types."""
        topics = bag.topics
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        for param, (topic, msgtype) in self._expected_topics().items():
            if topic not in topics:
                hint = " (it is not written by the recorder; is it in another bag?)" \
                    if param == "camera_info_topic" else ""
                raise ReplayError(f"{bag.path}: topic {topic!r} ({param}) is not in the bag"
                                  f"{hint}; topics in the bag: {listing}")
            if topics[topic] != msgtype:
                raise ReplayError(f"{bag.path}: topic {topic!r} ({param}) has type "
                                  f"{topics[topic]}; expected {msgtype}")
            if bag.counts.get(topic) == 0:
                raise ReplayError(f"{bag.path}: topic {topic!r} ({param}) has no messages")

    # -------------------------------------------------------------- outputs
    def _open_outputs(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self._csv = open(self.out / "results.csv", "w", newline="")
        self._writer = csv.writer(self._csv)
        self._writer.writerow(RESULTS_COLUMNS)
        self._csv.flush()

    def _write_row(self, row: list) -> None:
        self._writer.writerow(["" if v is None else v for v in row])
        self._csv.flush()

    # -------------------------------------------------------------- ground truth
    def _read_tf(self, bag: BagReader) -> StaticTfBuffer:
        buf = StaticTfBuffer()
        topic = self.opt.tf_topic
        if self.opt.ground_truth in ("params", "none") or topic not in bag.topics:
            return buf
        if bag.topics[topic] != TF_MESSAGE:
            print(f"replay: warning: {bag.path}: {topic} has type {bag.topics[topic]}, not "
                  f"{TF_MESSAGE}; ignored", file=sys.stderr)
            return buf
        try:
            for m in bag.messages([topic]):
                buf.add_message(m.msg, m.log_time_ns)
        except BagError as exc:
            if not len(buf):
                raise
            print(f"replay: warning: {exc} (while reading {topic})", file=sys.stderr)
        return buf

    def _ground_truth(self, tf: StaticTfBuffer, camera: str, lidar: str,
                      stamp_ns: int) -> tuple[np.ndarray | None, str]:
        mode = self.opt.ground_truth
        if mode in ("auto", "params") and self.gt_params is not None:
            return self.gt_params, "params"
        if mode in ("auto", "tf_static"):
            T = tf.lookup(camera, lidar, stamp_ns)
            if T is not None:
                return T, "tf_static"
        return None, "none"

    # -------------------------------------------------------------- frames
    def _new_pipeline(self, T_initial: np.ndarray | None) -> Any:
        """Return the bag's pipeline, starting from ``T_initial``.

        ``T_initial`` None: from the params' ``initial_extrinsic``.
        """
        from .pipeline import CalibrationPipeline
        params = self.params
        if T_initial is not None:
            params = params.replace(initial_extrinsic=pose_values(T_initial))
        return CalibrationPipeline.from_params(params, calibrator=self.calibrator)

    def _draw_init(self, T_gt: np.ndarray) -> np.ndarray:
        from projfusion_core.data.perturbation import perturb, sample_perturbation
        deg, m = self.opt.perturb
        xi = sample_perturbation(self.rng, deg, m, 1)[0]
        return perturb(T_gt, xi)

    def _process(self, bag_state: dict, pair: Any) -> None:
        from projfusion_core.geometry import calibration_errors
        from .pipeline import PipelineFrame
        intr = pair.camera_info
        camera = pair.image.frame_id or (intr.frame_id if intr is not None else "") \
            or self.params.camera_frame
        lidar = pair.points.frame_id or self.params.lidar_frame
        frame = PipelineFrame(image=pair.image.data, points=pair.points.data, intrinsics=intr,
                              image_stamp_ns=pair.image_stamp_ns,
                              points_stamp_ns=pair.points_stamp_ns, camera_frame=camera,
                              lidar_frame=lidar)
        T_gt, source = self._ground_truth(bag_state["tf"], camera, lidar, pair.image_stamp_ns)
        self.gt_sources[source] += 1
        if self.opt.perturb is not None and T_gt is None:
            frames = ", ".join(bag_state["tf"].frames()) or "none"
            raise ReplayError(f"{bag_state['path']}: --perturb needs the ground truth, but there "
                              f"is no {self.opt.tf_topic} transform between {camera!r} and "
                              f"{lidar!r} (frames in {self.opt.tf_topic}: {frames}) and no "
                              f"{GT_PARAM} in the params file")
        per_frame_draw = self.opt.perturb is not None and self.opt.perturb_mode == "frame"
        pipeline = bag_state.get("pipeline")
        if pipeline is None:  # one pipeline a bag: fusion, accepted extrinsic, stats go on
            per_bag_draw = self.opt.perturb is not None and not per_frame_draw
            pipeline = bag_state["pipeline"] = self._new_pipeline(
                self._draw_init(T_gt) if per_bag_draw else None)
        est = pipeline.process(frame, T_init=self._draw_init(T_gt) if per_frame_draw else None)

        s = self.stats
        index = s.frames
        s.frames += 1
        # the accepted extrinsic in effect after this frame: it starts at the initial extrinsic
        T_acc = est.T_accepted if est.T_accepted is not None else pipeline.T_initial
        acc_source = "accepted" if est.T_accepted is not None else "initial"
        latency = est.timings.get("pipeline_ms")
        if est.T_raw is not None:
            s.estimates += 1
            if latency is not None:
                s.latencies.append(float(latency))
        if est.accepted:
            s.accepted += 1
        if est.changed:
            s.changed += 1
        if est.fusion_reason:
            s.fusion_reasons[est.fusion_reason] += 1
        s.reasons[est.reason or "accepted"] += 1

        init_err = est_err = acc_err = None
        badness = None
        if T_gt is not None:
            init_err = calibration_errors(est.T_init, T_gt)
            s.init_errors.append(init_err)
            if est.T_raw is not None and est.per_step:
                step_errs = [calibration_errors(T, T_gt) for T in est.per_step]
                while len(s.step_errors) < len(step_errs):
                    s.step_errors.append([])
                for k, e in enumerate(step_errs):
                    s.step_errors[k].append(e)
                est_err = step_errs[-1]
                badness = (float(est_err["rot_rmse_deg"][0])
                           + float(est_err["trans_rmse_cm"][0]) / 2.5)
            acc_err = calibration_errors(T_acc, T_gt)
            s.accepted_over_time.append({
                "frame": index, "stamp_ns": int(est.stamp_ns),
                "rot_rmse_deg": float(acc_err["rot_rmse_deg"][0]),
                "trans_rmse_cm": float(acc_err["trans_rmse_cm"][0]),
                "L2": bool(acc_err["L2"][0]), "accepted": bool(est.accepted),
                "changed": bool(est.changed), "source": acc_source})
        elif est.T_raw is not None and est.confidence is not None:
            badness = 1.0 - float(est.confidence)

        def err(e, key):
            return "" if e is None else float(e[key][0])

        def val(e, key):
            return None if e is None else float(e[key][0])

        false_accept = bool(est.accepted and est_err is not None and not est_err["L2"][0])
        s.frame_log.append({
            "frame": index, "confidence": est.confidence, "accepted": bool(est.accepted),
            "changed": bool(est.changed), "false_accept": false_accept,
            "est_rot_deg": val(est_err, "rot_rmse_deg"),
            "est_trans_cm": val(est_err, "trans_rmse_cm"),
            "acc_rot_deg": val(acc_err, "rot_rmse_deg"),
            "acc_trans_cm": val(acc_err, "trans_rmse_cm")})

        self._write_row(
            [bag_state["name"], index, int(pair.image_stamp_ns), int(pair.points_stamp_ns),
             (pair.points_stamp_ns - pair.image_stamp_ns) * 1e-6, est.camera_frame,
             est.lidar_frame]
            + _pose(est.T_init) + _pose(est.T_raw)
            + ["" if est.confidence is None else float(est.confidence), int(bool(est.accepted)),
               est.reason, "" if latency is None else float(latency)]
            + _pose(T_gt)
            + [err(init_err, "rot_rmse_deg"), err(init_err, "trans_rmse_cm"),
               err(est_err, "rot_rmse_deg"), err(est_err, "trans_rmse_cm"),
               "" if est_err is None else int(bool(est_err["L1"][0])),
               "" if est_err is None else int(bool(est_err["L2"][0])),
               err(acc_err, "rot_rmse_deg"), err(acc_err, "trans_rmse_cm"),
               est.fusion_reason, int(bool(est.changed))]
            + _pose(T_acc))

        if est.T_raw is not None and est.image_rect is not None:
            rec = _Record(index, int(est.stamp_ns), est, T_gt, badness)
            if "first" not in self.records:
                self.records["first"] = rec
            self.records["last"] = rec
            worst = self.records.get("worst")
            if badness is not None and (worst is None or worst.badness is None
                                        or badness > worst.badness):
                self.records["worst"] = rec

    # -------------------------------------------------------------- one bag
    def _replay_bag(self, path: str) -> None:
        from .sync import FrameSynchronizer
        p = self.params
        with open_bag(path) as bag:
            self.check_bag(bag)
            info = {"path": str(path), "kind": bag.kind, "frames": 0}
            self.bag_infos.append(info)
            tf = self._read_tf(bag)
            info["tf_static_transforms"] = len(tf)
            state: dict[str, Any] = {"path": str(path), "name": Path(path).name, "tf": tf}
            sync = FrameSynchronizer(slop_s=p.sync_slop_s, queue_size=p.sync_queue_size)
            topics = self._expected_topics()
            image_topic = topics["image_topic"][0]
            info_topic = topics["camera_info_topic"][0]
            points_topic = topics["points_topic"][0]
            period_ns = int(round(p.period_s * 1e9))
            next_tick: int | None = None
            frames_before = self.stats.frames

            def handle(pairs: Iterable) -> None:
                for pair in pairs:
                    if self._done():
                        return
                    self._process(state, pair)
                    self._progress.update(self.stats.images, self.stats.frames)

            try:
                for m in bag.messages([image_topic, info_topic, points_topic]):
                    pairs: list = []
                    if m.topic == info_topic:
                        try:
                            sync.set_camera_info(camera_info_to_intrinsics(m.msg))
                        except ValueError as exc:
                            self._reject_message("camera_info", exc)
                    elif m.topic == image_topic:
                        self.stats.images += 1
                        try:
                            rgb = (compressed_image_to_rgb(m.msg) if p.use_compressed
                                   else image_to_rgb(m.msg))
                            pairs = sync.add_image(stamp_to_ns(m.msg.header.stamp),
                                                   _Msg(rgb, str(m.msg.header.frame_id)))
                        except ValueError as exc:
                            self._reject_message("image", exc)
                    else:
                        try:
                            xyzi = pointcloud2_to_xyzi(m.msg)
                            pairs = sync.add_points(stamp_to_ns(m.msg.header.stamp),
                                                    _Msg(xyzi, str(m.msg.header.frame_id)))
                        except ValueError as exc:
                            self._reject_message("points", exc)
                    if self.opt.node_timer:
                        # the node's timer in bag time: the newest pair once per period_s
                        if next_tick is None:
                            next_tick = m.log_time_ns + period_ns
                        while m.log_time_ns >= next_tick and not self._done():
                            next_tick += period_ns
                            pair = sync.pop_newest()
                            if pair is not None:
                                handle([pair])
                    else:
                        handle(pairs)
                    if self._done():
                        break
                    self._progress.update(self.stats.images, self.stats.frames)
                if not self._done():  # end of the bag: what the synchroniser still holds
                    rest = sync.flush()
                    if self.opt.node_timer:
                        pair = sync.pop_newest()
                        rest = [pair] if pair is not None else []
                    handle(rest)
            finally:
                self.stats.sync = _add_counts(self.stats.sync, sync.stats())
                info["frames"] = self.stats.frames - frames_before

    def _reject_message(self, kind: str, exc: ValueError) -> None:
        from .pipeline import message_error_reason
        reason = message_error_reason(exc, kind)
        if not self.stats.message_rejects[reason]:
            print(f"replay: warning: skipping a malformed {kind} message ({reason}): {exc}",
                  file=sys.stderr)
        self.stats.message_rejects[reason] += 1

    def _done(self) -> bool:
        return self.opt.max_frames is not None and self.stats.frames >= self.opt.max_frames

    # -------------------------------------------------------------- run
    def run(self) -> dict:
        """Replay every bag; return the summary (also written to ``summary.json``).

        Raises ReplayError / BagError after writing what was done.
        """
        totals = []
        for path in self.opt.bags:  # check every bag before the long work starts
            with open_bag(path) as bag:
                self.check_bag(bag)
                totals.append(bag.counts.get(self._expected_topics()["image_topic"][0]))
        total = None if any(t is None for t in totals) else int(sum(totals))
        if self.opt.max_frames is not None and total is not None:
            total = min(total, int(self.opt.max_frames))
        if self.calibrator is None:  # the model is loaded once the bags look right
            from .pipeline import load_calibrator
            self.calibrator = load_calibrator(self.params)
        self._progress = _Progress(total, self.opt.progress)
        self._open_outputs()
        try:
            for path in self.opt.bags:
                if self._done():
                    break
                self._replay_bag(path)
            self.complete = True
        except (BagError, ReplayError) as exc:
            self.error = str(exc)
            raise
        except KeyboardInterrupt:
            self.error = "interrupted"
            raise
        finally:
            self._progress.close()
            if self._csv is not None:
                self._csv.close()
            summary = self.summary()
            with open(self.out / "summary.json", "w") as f:
                json.dump(summary, f, indent=2)
        return summary

    # -------------------------------------------------------------- summary
    def _null_per_step(self) -> list[dict]:
        from projfusion_core.evaluate import METRIC_KEYS
        return [{"step": k + 1, **dict.fromkeys(METRIC_KEYS), "L1": None, "L2": None}
                for k in range(int(self.params.steps))]

    def summary(self) -> dict:
        from projfusion_core.evaluate import per_step_summary
        from projfusion_core.geometry import summarize_errors
        s = self.stats
        per_step = per_step_summary(s.step_errors) if s.step_errors and s.step_errors[0] \
            else self._null_per_step()
        initial = None
        if s.init_errors:
            summ = summarize_errors(s.init_errors)
            initial = {k: summ[k] for k in ("rot_rmse_deg", "rot_mae_deg", "trans_rmse_cm",
                                            "trans_mae_cm", "L1", "L2")}
        lat = np.asarray(s.latencies, dtype=np.float64)
        latency = ({"median_per_frame": float(np.median(lat)), "mean": float(lat.mean()),
                    "p95": float(np.percentile(lat, 95)), "max": float(lat.max())}
                   if lat.size else {"median_per_frame": None, "mean": None, "p95": None,
                                     "max": None})
        over_time = s.accepted_over_time
        overlays = self.write_overlays() if self.opt.overlays else {}
        report = self.write_report()
        perturb = None
        if self.opt.perturb is not None:
            perturb = {"max_rot_deg": self.opt.perturb[0], "max_trans_m": self.opt.perturb[1],
                       "mode": self.opt.perturb_mode, "seed": self.opt.seed,
                       "draw": "one per frame" if self.opt.perturb_mode == "frame"
                       else "one per bag"}
        sources = dict(self.gt_sources)
        return {
            "frames": s.frames,
            "samples": len(s.step_errors[0]) if s.step_errors else 0,
            "per_step": per_step,
            "initial_error": initial,
            "latency_ms": latency,
            "acceptance": {
                "estimates": s.estimates,
                "accepted": s.accepted,
                "accepted_fraction": (s.accepted / s.frames) if s.frames else None,
                "changed": s.changed,
                "false_accepts": (sum(e["false_accept"] for e in s.frame_log)
                                  if s.init_errors else None),
                "outcomes": dict(s.reasons),
                "fusion_outcomes": dict(s.fusion_reasons),
                "messages_rejected": dict(s.message_rejects),
            },
            "accepted_extrinsic": {
                "start_error": ({"rot_rmse_deg": float(s.init_errors[0]["rot_rmse_deg"][0]),
                                 "trans_rmse_cm": float(s.init_errors[0]["trans_rmse_cm"][0])}
                                if s.init_errors else None),
                "final_error": over_time[-1] if over_time else None,
                "frames_within_L2": sum(e["L2"] for e in over_time) if over_time else None,
                "frames_until_L2": _frames_until_within(over_time),
                "stays_within_L2_from": _stays_within_from(over_time),
                "max_rot_rmse_deg": max((e["rot_rmse_deg"] for e in over_time), default=None),
                "max_trans_rmse_cm": max((e["trans_rmse_cm"] for e in over_time),
                                         default=None),
                "error_over_time": over_time,
            },
            "initial_extrinsic": ("perturbed ground truth" if perturb
                                  else "params initial_extrinsic, then the accepted estimate"),
            "perturbation": perturb,
            "ground_truth": {"mode": self.opt.ground_truth, "frames_by_source": sources},
            "steps": int(self.params.steps),
            "min_confidence": float(self.params.min_confidence),
            "confidence_hypotheses": int(self.params.confidence_hypotheses),
            "fusion": self._fusion_summary(),
            "node_timer": bool(self.opt.node_timer),
            "bags": self.bag_infos,
            "sync": s.sync,
            "images": s.images,
            "overlays": overlays,
            "overlay_notes": list(getattr(self, "overlay_notes", [])),
            "report": report,
            "complete": bool(self.complete),
            "error": self.error,
        }

    def _fusion_summary(self) -> dict:
        p = self.params
        if p.refine_enabled:
            return {"kind": "refinement", "window_size": p.refine_window_size,
                    "network": p.refine_network, "deadband_sigma": p.refine_deadband_sigma,
                    "max_step_rot_deg": p.fusion_max_step_rot_deg,
                    "max_step_trans_m": p.fusion_max_step_trans_m}
        if p.fusion_window_size <= 1:
            return {"kind": "threshold", "window_size": 1}
        return {"kind": "temporal", "window_size": p.fusion_window_size,
                "max_age_s": p.fusion_max_age_s, "min_agree": p.fusion_min_agree,
                "max_step_rot_deg": p.fusion_max_step_rot_deg,
                "max_step_trans_m": p.fusion_max_step_trans_m,
                "agree_rot_deg": p.fusion_agree_rot_deg,
                "agree_trans_m": p.fusion_agree_trans_m}

    def write_report(self) -> str | None:
        """Write ``report.png``; return its path (None without frames).

        The report shows the raw estimates' and the accepted extrinsic's rotation and
        translation errors over the frames (with ground truth), and the confidence against
        ``min_confidence`` with the frames the gate accepted and moved on.
        """
        import cv2
        from projfusion_core.plots import Panel, Series, render_report
        log = self.stats.frame_log
        if not log:
            return None
        x = [e["frame"] for e in log]
        panels = []
        if any(e["acc_rot_deg"] is not None for e in log):
            for key, unit, bound, name in (("rot", "deg", 2.0, "rotation"),
                                           ("trans", "cm", 5.0, "translation")):
                panels.append(Panel(f"{name} error (RMSE)", "frame", unit, [
                    Series("raw estimate", x, [e[f"est_{key}_{unit}"] for e in log]),
                    Series("accepted extrinsic", x, [e[f"acc_{key}_{unit}"] for e in log]),
                    Series(f"L2 bound ({bound:g} {unit})", [x[0], x[-1]], [bound, bound],
                           color=(130, 130, 130), dashed=True)]))
        thr = float(self.params.min_confidence)
        moved = [e["frame"] for e in log if e["changed"]]
        kept = [e["frame"] for e in log if e["accepted"] and not e["changed"]]
        bad = [e["frame"] for e in log if e["false_accept"]]
        panels.append(Panel("confidence and the gate", "frame", "confidence", [
            Series("confidence", x, [e["confidence"] for e in log]),
            Series(f"min_confidence {thr:g}", [x[0], x[-1]], [thr, thr], color=(130, 130, 130),
                   dashed=True),
            Series("accepted, moved", moved, [1.0] * len(moved), color=(0, 158, 115),
                   markers=True),
            Series("accepted, kept", kept, [0.96] * len(kept), color=(86, 180, 233),
                   markers=True),
            Series("accepted outside L2", bad, [0.92] * len(bad), color=(213, 94, 0),
                   markers=True)], y_min=0.0, y_max=1.05))
        names = ", ".join(Path(b).name for b in self.opt.bags)
        img = render_report(f"replay of {names}: {len(log)} frames", panels)
        path = self.out / "report.png"
        if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1])):
            return None
        return str(path)

    def write_overlays(self) -> dict[str, str]:
        """Write ``overlay_{first,worst,last}.png``; return ``{which: path}``.

        One row each for the initial extrinsic, the estimate and (when known) the ground truth,
        with magnified crops of the strongest LiDAR depth edges
        (``projfusion_core.overlay.comparison_panel``). A frame that is two of them (the worst
        is the first, say) is written once; ``overlay_notes`` says so.
        """
        import cv2
        from projfusion_core.overlay import comparison_panel
        out: dict[str, str] = {}
        self.overlay_notes: list[str] = []
        written: dict[int, str] = {}
        for which in ("first", "worst", "last"):
            rec = self.records.get(which)
            if rec is None:
                continue
            if id(rec) in written:
                out[which] = out[written[id(rec)]]
                self.overlay_notes.append(f"the {which} frame is the {written[id(rec)]} "
                                          f"(frame {rec.index})")
                continue
            est = rec.estimate
            rows = [(f"initial (frame {rec.index})", est.T_init), ("estimate", est.T_raw)]
            if rec.T_gt is not None:
                rows.append(("ground truth", rec.T_gt))
            panel = comparison_panel(est.image_rect, est.points, est.K, rows,
                                     reference=rec.T_gt if rec.T_gt is not None else est.T_raw,
                                     edges_only=self.opt.overlay_edges_only)
            path = self.out / f"overlay_{which}.png"
            if cv2.imwrite(str(path), np.ascontiguousarray(panel[..., ::-1])):
                out[which] = str(path)
                written[id(rec)] = which
        return out


def _frames_until_within(over_time: list[dict]) -> int | None:
    """Return the frames processed until the accepted extrinsic is first within L2.

    1 = after the first frame; None without ground truth or when it never is.
    """
    for e in over_time:
        if e["L2"]:
            return int(e["frame"]) + 1
    return None


def _stays_within_from(over_time: list[dict]) -> int | None:
    """Return the first frame from which the accepted extrinsic stays within L2 to the end.

    None when it is not within L2 at the end.
    """
    if not over_time or not over_time[-1]["L2"]:
        return None
    k = len(over_time) - 1
    while k > 0 and over_time[k - 1]["L2"]:
        k -= 1
    return int(over_time[k]["frame"])


def _add_counts(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, (int, float)):
            out[k] = out.get(k, 0) + v
    return out


# ------------------------------------------------------------------------------ CLI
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


def _format_report(summary: dict) -> str:
    from projfusion_core.evaluate import format_table
    lines = []
    pert = summary["perturbation"]
    what = (f"perturbation {pert['max_rot_deg']:g}°/{pert['max_trans_m']:g} m, {pert['draw']}"
            if pert else "initial extrinsic from the params file")
    title = f"replay: {summary['frames']} frames, {summary['samples']} with ground truth, {what}"
    if summary["samples"]:
        lines.append(format_table(summary["per_step"], title))
    else:
        lines.append(title)
        lines.append("no ground truth (no ground_truth_extrinsic, no /tf_static path between "
                     "the frames): per-step metrics are null")
    acc = summary["acceptance"]
    frac = acc["accepted_fraction"]
    lines.append(f"accepted: {acc['accepted']}/{summary['frames']}"
                 + (f" ({100 * frac:.1f}%)" if frac is not None else "")
                 + f"; estimates: {acc['estimates']}; outcomes: "
                 + ", ".join(f"{k} {v}" for k, v in sorted(acc["outcomes"].items())))
    fusion = summary["fusion"]
    lines.append(f"fusion: {fusion['kind']} (window {fusion['window_size']}); the accepted "
                 f"extrinsic moved {acc['changed']} times"
                 + ("; fusion outcomes: " + ", ".join(
                     f"{k} {v}" for k, v in sorted(acc["fusion_outcomes"].items()))
                    if acc["fusion_outcomes"] else ""))
    ext = summary["accepted_extrinsic"]
    final = ext["final_error"]
    start = ext.get("start_error")
    if start:
        lines.append(f"at the start (the first frame's initial extrinsic): rot "
                     f"{start['rot_rmse_deg']:.3f}°, trans {start['trans_rmse_cm']:.2f} cm")
    if acc.get("false_accepts") is not None:
        lines.append(f"accepted estimates outside L2 (false accepts): {acc['false_accepts']}")
    if final:
        what = ("the accepted extrinsic" if final.get("source") == "accepted"
                else "the initial extrinsic (nothing accepted)")
        until = ext.get("frames_until_L2")
        lines.append(f"at the end {what}: rot {final['rot_rmse_deg']:.3f}°, trans "
                     f"{final['trans_rmse_cm']:.2f} cm; within L2 in "
                     f"{ext['frames_within_L2']}/{len(ext['error_over_time'])} frames"
                     + (f", first after {until} frames" if until is not None else ", never")
                     + (f", from frame {ext['stays_within_L2_from']} to the end"
                        if ext.get("stays_within_L2_from") is not None else ""))
    lat = summary["latency_ms"]
    if lat["median_per_frame"] is not None:
        lines.append(f"latency per frame: median {lat['median_per_frame']:.0f} ms, p95 "
                     f"{lat['p95']:.0f} ms, max {lat['max']:.0f} ms")
    for which, path in summary["overlays"].items():
        lines.append(f"overlay ({which}): {path}")
    for note in summary.get("overlay_notes", []):
        lines.append(f"overlays: {note}")
    if summary.get("report"):
        lines.append(f"report: {summary['report']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        if args.camera and args.params_file is None:
            raise ValueError("--camera: needs a --params-file that lists cameras")
        params = (load_params_file(args.params_file, camera=args.camera)
                  if args.params_file is not None else PipelineParams())
        overrides = {k: v for k, v in (("checkpoint", args.checkpoint), ("device", args.device),
                                       ("steps", args.steps)) if v is not None}
        if overrides:
            params = params.replace(**overrides)
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames: expected >= 1, got {args.max_frames}")
        if args.sweep:
            if args.camera:
                raise ValueError("--sweep: tunes the top-level parameters of a one-camera "
                                 "params file; --camera is not supported with it")
            from .sweep import run_sweep
            run_sweep(list(args.bags), args.params_file, params, args.sweep, args.seeds,
                      tuple(args.perturb) if args.perturb else None, args.out, args.jobs)
            return 0
        opts = ReplayOptions(bags=list(args.bags), params=params, out_dir=args.out,
                             ground_truth=args.ground_truth,
                             perturb=tuple(args.perturb) if args.perturb else None,
                             perturb_mode=args.perturb_mode, seed=args.seed,
                             max_frames=args.max_frames, node_timer=args.node_timer,
                             tf_topic=args.tf_topic, overlays=not args.no_overlays,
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


if __name__ == "__main__":
    sys.exit(main())
