"""The runner: :class:`Replay` feeds a bag's messages through the node's pipeline, in bag time.

Per bag: the three input topics are checked, ``/tf_static`` is read for the ground truth (and,
with ``motion.compensation: tf``, ``/tf`` for the LiDAR's odometry poses), and
the messages, in log-time order, are converted and paired by the node's ``FrameSynchronizer``;
every pair (or, with ``--node-timer``, the newest pair once per ``period_s`` of bag time) goes
through one ``CalibrationPipeline`` a bag. The metrics, ``results.csv``, the overlays, the
report and ``summary.json`` are written by the modules beside this one.
"""
from __future__ import annotations

from collections import Counter
import json
from pathlib import Path
import sys
from typing import Any, Iterable

import numpy as np

from projfusion_core.data import perturbation

from .metrics import _Stats, add_frame, summarize
from .options import GROUND_TRUTH_SOURCES, GT_PARAM, PERTURB_MODES, ReplayError, ReplayOptions
from .overlays import _Record, remember_frame, write_overlay_pngs
from .progress import _Progress
from .report import write_report_png
from .results_csv import results_row, ResultsCsv
from ..bags import (BagError, BagReader, CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, open_bag,
                    POINTCLOUD2, StaticTfBuffer, TF_MESSAGE, TfTimeline)
from ..conversions import (camera_info_to_intrinsics, compressed_image_to_rgb, image_to_rgb,
                           pointcloud2_to_scan, stamp_to_ns)
from ..node_diagnostics import network_precision, ring_source
from ..node_outputs import cloud_input, cloud_sync_stamp_ns, pipeline_frame, SyncedInput
from ..params import pose_values
from ..pipeline import CalibrationPipeline, load_calibrator, message_error_reason
from ..sync import FrameSynchronizer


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
        self.ring_sources: Counter = Counter()   # processed frames by where their rings came from
        self.cloud_notes: Counter = Counter()    # frames by cloud note (PipelineStats.cloud_notes)
        self.camera_models: Counter = Counter()  # processed frames by CameraInfo distortion model
        self.rectified_models: Counter = Counter()  # frames undistorted, by model
        self.motion_speeds: list[float] = []     # ego speed (m/s) of each compensated frame
        self.motion_not: Counter = Counter()     # frames not compensated (compensation on)
        self.bag_infos: list[dict] = []
        self._csv: ResultsCsv | None = None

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
        self._csv = ResultsCsv(self.out / "results.csv")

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

    def _read_transforms(self, bag: BagReader, topic: str, buf: Any) -> Any:
        """Add every message of ``topic`` (a TFMessage topic) to ``buf``; return ``buf``."""
        if bag.topics[topic] != TF_MESSAGE:
            raise ReplayError(f"{bag.path}: {topic} has type {bag.topics[topic]}; expected "
                              f"{TF_MESSAGE}")
        for m in bag.messages([topic]):
            buf.add_message(m.msg, m.log_time_ns)
        return buf

    def _read_odometry(self, bag: BagReader, static: StaticTfBuffer) -> TfTimeline | None:
        """Return the bag's moving and static transforms for ``motion.compensation: tf``.

        ``static``: the ground truth's ``/tf_static`` as read (read here when it is empty: the
        ground truth from the params). None with another mode. ReplayError when the bag has no
        moving transforms or none of ``motion.odom_frame`` (naming the frames it has).
        """
        if self.params.motion_compensation != "tf":
            return None
        topic, odom = self.opt.dynamic_tf_topic, self.params.motion_odom_frame
        if topic not in bag.topics:
            raise ReplayError(f"{bag.path}: motion.compensation 'tf' reads the odometry from "
                              f"{topic}, which is not in the bag (topics: "
                              f"{', '.join(sorted(bag.topics))})")
        if not len(static) and self.opt.tf_topic in bag.topics:
            static = self._read_transforms(bag, self.opt.tf_topic, StaticTfBuffer())
        timeline = self._read_transforms(bag, topic, TfTimeline(static))
        if odom not in timeline.frames():
            raise ReplayError(f"{bag.path}: motion.odom_frame {odom!r} is in no transform of "
                              f"{topic} / {self.opt.tf_topic} (frames: "
                              f"{', '.join(timeline.frames()) or 'none'})")
        return timeline

    def _pose_source(self, timeline: TfTimeline, lidar: str, path: str) -> Any:
        """Return ``t_s -> T_odom_lidar`` of the bag's transforms; ReplayError if unjoined."""
        odom = self.params.motion_odom_frame
        if not timeline.connected(odom, lidar):
            raise ReplayError(f"{path}: motion.compensation 'tf': no chain of transforms joins "
                              f"motion.odom_frame {odom!r} and the LiDAR frame {lidar!r} "
                              f"(frames: {', '.join(timeline.frames())})")

        def pose_at(t_s: float) -> np.ndarray:
            return timeline.lookup(odom, lidar, int(round(t_s * 1e9)))
        return pose_at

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
    def _new_pipeline(self, T_initial: np.ndarray | None, pose_source: Any = None) -> Any:
        """Return the bag's pipeline, starting from ``T_initial``.

        ``T_initial`` None: from the params' ``initial_extrinsic``; ``pose_source``: the
        LiDAR's odometry of ``motion.compensation: tf``.
        """
        params = self.params
        if T_initial is not None:
            params = params.replace(initial_extrinsic=pose_values(T_initial))
        return CalibrationPipeline.from_params(params, calibrator=self.calibrator,
                                               pose_source=pose_source)

    def _draw_init(self, T_gt: np.ndarray) -> np.ndarray:
        deg, m = self.opt.perturb
        xi = perturbation.sample_perturbation(self.rng, deg, m, 1)[0]
        return perturbation.perturb(T_gt, xi)

    def _process(self, bag_state: dict, pair: Any) -> None:
        frame = pipeline_frame(pair, self.params.camera_frame, self.params.lidar_frame)
        camera, lidar = frame.camera_frame, frame.lidar_frame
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
            odometry = bag_state.get("odometry")
            pose_source = (None if odometry is None
                           else self._pose_source(odometry, lidar, bag_state["path"]))
            pipeline = bag_state["pipeline"] = self._new_pipeline(
                self._draw_init(T_gt) if per_bag_draw else None, pose_source)
        est = pipeline.process(frame, T_init=self._draw_init(T_gt) if per_frame_draw else None)
        self.ring_sources[ring_source(est) or "unknown"] += 1
        if est.motion:
            if est.motion["compensated"]:
                self.motion_speeds.append(float(est.motion["speed_mps"]))
            else:
                self.motion_not[est.motion["reason"]] += 1
        if est.camera_model:
            self.camera_models[est.camera_model] += 1
            if est.rectified:
                self.rectified_models[est.camera_model] += 1

        index = self.stats.frames
        # the accepted extrinsic in effect after this frame: it starts at the initial extrinsic
        T_acc = est.T_accepted if est.T_accepted is not None else pipeline.T_initial
        acc_source = "accepted" if est.T_accepted is not None else "initial"
        latency = est.timings.get("pipeline_ms")
        init_err, est_err, acc_err, badness = add_frame(self.stats, index, est, T_gt, T_acc,
                                                        acc_source, latency)
        self._csv.write_row(results_row(bag_state["name"], index, pair, est, latency, T_gt,
                                        init_err, est_err, acc_err, T_acc))
        if est.T_raw is not None and est.image_rect is not None:
            remember_frame(self.records, _Record(
                index, int(est.stamp_ns), est, T_gt, badness,
                T_start=None if per_frame_draw else np.array(pipeline.T_initial, copy=True),
                T_accepted=np.array(T_acc, copy=True), accepted_source=acc_source))

    # -------------------------------------------------------------- one bag
    def _replay_bag(self, path: str) -> None:
        p = self.params
        with open_bag(path) as bag:
            self.check_bag(bag)
            info = {"path": str(path), "kind": bag.kind, "frames": 0}
            self.bag_infos.append(info)
            tf = self._read_tf(bag)
            info["tf_static_transforms"] = len(tf)
            state: dict[str, Any] = {"path": str(path), "name": Path(path).name, "tf": tf,
                                     "odometry": self._read_odometry(bag, tf)}
            # every pair is processed unless --node-timer takes the newest once a period
            sync = FrameSynchronizer(slop_s=p.sync_slop_s, queue_size=p.sync_queue_size,
                                     hold_pairs=bool(self.opt.node_timer))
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
                    cloud = None     # (points, times, header stamp ns) of a converted cloud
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
                                                   SyncedInput(rgb, str(m.msg.header.frame_id)))
                        except ValueError as exc:
                            self._reject_message("image", exc)
                    else:
                        try:
                            scan = pointcloud2_to_scan(m.msg)
                            cloud_ns = stamp_to_ns(m.msg.header.stamp)
                            pairs = sync.add_points(cloud_sync_stamp_ns(cloud_ns, p, scan.times),
                                                    cloud_input(scan, str(m.msg.header.frame_id),
                                                                cloud_ns))
                            cloud = (scan.points, scan.times, cloud_ns)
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
                    if cloud is not None and state.get("pipeline") is not None:
                        # as the node: the ego-motion sees every cloud, calibrated or not
                        state["pipeline"].observe_cloud(*cloud)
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
                pipeline = state.get("pipeline")
                notes = dict(pipeline.stats.cloud_notes) if pipeline is not None else {}
                info["cloud_notes"] = notes
                self.cloud_notes.update(notes)

    def _reject_message(self, kind: str, exc: ValueError) -> None:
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
    def summary(self) -> dict:
        """Return ``summary.json``: the metrics and what the run was.

        Besides the metrics: ``frames_by_ring_source`` (processed frames by where the rings
        handed to the refinement came from: ``field``, ``rows``, ``inferred``; ``unknown`` for
        a frame rejected before its rings were looked at) and ``cloud_notes`` (frames whose
        cloud's ring field or intensity was not used, by ``pipeline.validation.CLOUD_NOTES``
        code; per bag in ``bags[].cloud_notes``).
        """
        metrics = summarize(self.stats, self.params.steps)
        overlays = self.write_overlays() if self.opt.overlays else {}
        report = self.write_report()
        perturb = None
        if self.opt.perturb is not None:
            perturb = {"max_rot_deg": self.opt.perturb[0], "max_trans_m": self.opt.perturb[1],
                       "mode": self.opt.perturb_mode, "seed": self.opt.seed,
                       "draw": "one per frame" if self.opt.perturb_mode == "frame"
                       else "one per bag"}
        sources = dict(self.gt_sources)
        s = self.stats
        return {
            **metrics,
            "initial_extrinsic": ("perturbed ground truth" if perturb
                                  else "params initial_extrinsic, then the accepted estimate"),
            "perturbation": perturb,
            "ground_truth": {"mode": self.opt.ground_truth, "frames_by_source": sources},
            "steps": int(self.params.steps),
            # what the per_step rows are: the network's steps, or the refinement's estimate
            "per_step_kind": "refined" if self.params.refine_enabled else "network_steps",
            "precision": self._precision_summary(),
            "rectification": self._rectification_summary(),
            "motion": self._motion_summary(),
            "min_confidence": float(self.params.min_confidence),
            "confidence_hypotheses": int(self.params.confidence_hypotheses),
            "fusion": self._fusion_summary(),
            "node_timer": bool(self.opt.node_timer),
            "bags": self.bag_infos,
            "sync": s.sync,
            "images": s.images,
            "frames_by_ring_source": dict(self.ring_sources),
            "cloud_notes": dict(self.cloud_notes),
            "overlays": overlays,
            "overlay_notes": list(getattr(self, "overlay_notes", [])),
            "report": report,
            "complete": bool(self.complete),
            "error": self.error,
        }

    def _motion_summary(self) -> dict:
        """Return ``motion``: the compensation and the ego-motion of the frames it moved.

        ``compensation`` (``motion.compensation``), ``frames_compensated``,
        ``frames_not_compensated`` (by reason, ``pipeline.NOT_COMPENSATED_REASONS``),
        ``median_speed_mps`` / ``max_speed_mps`` over the compensated frames (None without one)
        , ``time_offset_s`` (``motion.time_offset_s``) and ``accumulate_scans``
        (``lidar.accumulate_scans``: the scans a view holds).
        """
        v = np.asarray(self.motion_speeds, dtype=np.float64)
        return {"compensation": str(self.params.motion_compensation),
                "accumulate_scans": int(self.params.lidar_accumulate_scans),
                "frames_compensated": int(v.size),
                "frames_not_compensated": dict(self.motion_not),
                "median_speed_mps": float(np.median(v)) if v.size else None,
                "max_speed_mps": float(v.max()) if v.size else None,
                "time_offset_s": float(self.params.motion_time_offset_s)}

    def _precision_summary(self) -> dict:
        """Return ``precision``: ``asked`` (the params'), ``chosen`` (what ran) and ``reason``.

        ``chosen`` is None when no network ran (``refine.network: never``, or a calibrator
        that reports no precision); ``reason`` then says so.
        """
        got = network_precision(self.calibrator) if self.calibrator is not None else None
        if got is None:
            why = ("no network loaded" if self.calibrator is None
                   else "the calibrator reports no precision")
            return {"asked": str(self.params.precision), "chosen": None, "reason": why}
        return {"asked": str(self.params.precision), "chosen": str(got[0]),
                "reason": str(got[1])}

    def _rectification_summary(self) -> dict:
        """Return ``rectification``: whether images were undistorted, and with which model.

        ``camera_models``: processed frames by the CameraInfo's distortion model;
        ``frames_rectified``: frames whose image was undistorted (D ≠ 0) before the network
        and the edges saw it, ``by_model`` the same by model; ``ran``: any was.
        """
        n = int(sum(self.rectified_models.values()))
        return {"ran": n > 0, "frames_rectified": n, "frames": int(self.stats.frames),
                "camera_models": dict(self.camera_models),
                "by_model": dict(self.rectified_models)}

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

        See :func:`~ros2_projfusion.replay.report.write_report_png`.
        """
        return write_report_png(self.out, self.stats.frame_log, self.params.min_confidence,
                                self.opt.bags)

    def write_overlays(self) -> dict[str, str]:
        """Write ``overlay_{first,worst,last}.png``; return ``{which: path}``.

        See :func:`~ros2_projfusion.replay.overlays.write_overlay_pngs`; ``overlay_notes`` says
        which frame is two of them.
        """
        out, self.overlay_notes = write_overlay_pngs(self.out, self.records,
                                                     self.opt.overlay_edges_only)
        return out


def _add_counts(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, (int, float)):
            out[k] = out.get(k, 0) + v
    return out
