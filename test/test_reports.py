"""What the replay and the node report about a run: precision, rectification, sync, overlays.

Each test checks a report against what the test itself made happen: the precision a calibrator
ran with, the distortion written into a bag's CameraInfo, the messages given to the
synchroniser, the extrinsic a bag started from. Bags are tiny (320×96 synthetic frames) and
the calibrator is scripted unless the network's precision is the point (a random tiny model).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint
from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
from projfusion_core.overlay import (caption_px, depth_colors, draw_overlay, MIN_CAPTION_PX,
                                     overlay_panel, point_radius, row_caption)
from ros2_projfusion import make_bag, replay
from ros2_projfusion.sync import FrameSynchronizer

N = 3
MS = 1_000_000


# ------------------------------------------------------------------------------ helpers
def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def offset(T: np.ndarray, deg_z: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Return D·T with D = [Rz(deg_z) | t]: an error of |deg_z| degrees and |t| metres."""
    D = np.eye(4)
    D[:3, :3] = rot_z(deg_z)
    D[:3, 3] = t
    return D @ T


def small_frames(n: int, seed: int = 30, D=None, model: str = "") -> list:
    cfg = SyntheticConfig.kitti().with_image_size(320, 96)
    cfg = dataclasses.replace(cfg, lidar_azimuth_step_deg=2.0, rot_jitter_deg=0.0,
                              trans_jitter_m=0.0)
    frames = [generate_frame(seed + i, cfg) for i in range(n)]
    if D is not None:
        frames = [dataclasses.replace(f, D=np.asarray(D, np.float64), distortion_model=model)
                  for f in frames]
    T = frames[0].T_gt
    return [dataclasses.replace(f, T_gt=T) for f in frames]   # one rig


def write_params(path: Path, **entries) -> Path:
    """Write a params file: the per-frame path, one hypothesis, no temporal fusion."""
    entries = {"refine.enabled": False, "confidence_hypotheses": 1, "fusion.window_size": 1,
               "steps": 1, "min_confidence": 0.0, **entries}
    lines = ["projfusion_calibrator:", "  ros__parameters:"]
    lines += [f"    {k}: {json.dumps(v)}" for k, v in entries.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class Scripted:
    """A calibrator whose frame k returns ``script[k]`` (4×4) with confidence 0.9."""

    def __init__(self, script, precision: str | None = None, reason: str = ""):
        self.script, self.calls = list(script), 0
        if precision is not None:
            self.precision, self.precision_reason = precision, reason

    def calibrate(self, image, points, K, T_init, steps=1):
        from projfusion_core.calibrator import CalibrationResult
        T = np.array(self.script[min(self.calls, len(self.script) - 1)], copy=True)
        self.calls += 1
        return CalibrationResult(T_cl=T, per_step=[T.copy()] * steps, confidence=0.9,
                                 xi_last=np.zeros(6))


def run(work: Path, name: str, frames: list, calibrator=None, *, perturb=None,
        overlays: bool = False, **params) -> tuple[dict, list[dict], object]:
    """Write ``frames`` into a bag, replay it; return (summary, results rows, the Replay)."""
    from ros2_projfusion.params import load_params_file
    bag = work / f"bag_{name}"
    make_bag.write_bag(bag, frames)
    opts = replay.ReplayOptions(
        bags=[str(bag)], params=load_params_file(write_params(work / f"{name}.yaml", **params)),
        out_dir=str(work / f"out_{name}"), overlays=overlays, perturb=perturb,
        perturb_mode="bag", seed=3)
    r = replay.Replay(opts, calibrator=calibrator)
    summary = r.run()
    with open(work / f"out_{name}" / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert json.loads((work / f"out_{name}" / "summary.json").read_text()) == summary
    return summary, rows, r


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("reports")


@pytest.fixture(scope="module")
def frames():
    return small_frames(N)


# ------------------------------------------------------------------------------ precision
def test_precision_is_what_the_calibrator_ran_not_what_was_asked(work, frames):
    """``precision.chosen`` is the calibrator's own precision, ``asked`` the params'."""
    cal = Scripted([frames[0].T_gt], precision="bf16", reason="scripted for the test")
    summary, _, _ = run(work, "prec_scripted", frames, cal, precision="fp32")
    assert summary["precision"] == {"asked": "fp32", "chosen": "bf16",
                                    "reason": "scripted for the test"}
    report = replay._format_report(summary)
    assert "precision: asked fp32, ran bf16 (scripted for the test)" in report
    # a calibrator that reports none: nothing is claimed
    summary, _, _ = run(work, "prec_none", frames, Scripted([frames[0].T_gt]))
    assert summary["precision"]["chosen"] is None and summary["precision"]["asked"] == "auto"


def test_precision_auto_names_the_precision_the_network_ran(work, frames):
    from projfusion_core.hardware import resolve_precision
    ckpt = make_tiny_checkpoint(work / "tiny.pt")
    summary, _, r = run(work, "prec_auto", frames[:1], None, checkpoint=str(ckpt),
                        precision="auto", device="cpu")
    inner = getattr(r.calibrator, "calibrator", r.calibrator)
    want = resolve_precision("auto", "cpu")[0]   # its reason holds a timing: not compared
    assert summary["precision"] == {"asked": "auto", "chosen": inner.precision,
                                    "reason": inner.precision_reason}
    assert summary["precision"]["chosen"] == want in ("fp32", "bf16")
    assert summary["precision"]["reason"].startswith("auto")


# ------------------------------------------------------------------------------ rectification
@pytest.mark.parametrize("D, model, ran", [
    ([-0.08, 0.01, 0.0, 0.0, 0.0], "plumb_bob", True),
    ([0.02, -0.01, 0.0, 0.0], "equidistant", True),
    ([0.0] * 5, "plumb_bob", False)])
def test_rectification_is_reported_for_a_distorted_camera_info(work, D, model, ran):
    frames = small_frames(2, seed=50, D=D, model=model)
    name = f"rect_{model}_{int(ran)}"
    summary, rows, _ = run(work, name, frames, Scripted([frames[0].T_gt]))
    rect = summary["rectification"]
    assert rect["ran"] is ran
    assert rect["frames_rectified"] == (2 if ran else 0) and rect["frames"] == 2
    assert rect["camera_models"] == {model: 2}
    assert rect["by_model"] == ({model: 2} if ran else {})
    assert [(row["camera_model"], row["rectified"]) for row in rows] == [
        (model, "1" if ran else "0")] * 2
    line = [ln for ln in replay._format_report(summary).splitlines()
            if ln.startswith("rectification:")]
    assert len(line) == 1
    assert (f"ran on 2/2 frames ({model} model)" in line[0]) if ran else (
        "did not run" in line[0])


def test_diagnostics_say_whether_the_latest_frame_was_rectified():
    from ros2_projfusion.conversions import CameraIntrinsics
    from ros2_projfusion.node_diagnostics import ChannelSnapshot, diagnostic_values
    from ros2_projfusion.params import PipelineParams
    from ros2_projfusion.pipeline import CalibrationPipeline, PipelineFrame
    f = small_frames(1, seed=60)[0]
    pipe = CalibrationPipeline(Scripted([f.T_gt]), f.T_gt, steps=1, min_confidence=0.0)
    h, w = f.image.shape[:2]

    def values(D, model):
        intr = CameraIntrinsics(f.K, np.asarray(D, np.float64), model, w, h, "cam")
        stamp = 10**18 + pipe.stats.frames_processed * 10**8
        est = pipe.process(PipelineFrame(image=f.image, points=f.points, intrinsics=intr,
                                         image_stamp_ns=stamp))
        snap = ChannelSnapshot(
            node_name="n", camera="", params=PipelineParams(), stats=pipe.stats, sync={},
            last=est, fusion_update=None, received={}, ages={}, seen=set(), published={},
            T_current=pipe.T_current, accepted_any=True, precision=None, frame_ids={},
            topics={"image_topic": "i", "camera_info_topic": "c", "points_topic": "p"},
            rates=(None, None))
        return dict(diagnostic_values(snap))

    got = values([0.05, 0.0, 0.0, 0.0], "equidistant")
    assert (got["rectification.camera_model"], got["rectification.ran"],
            got["rectification.frames"]) == ("equidistant", True, 1)
    got = values([0.0] * 5, "plumb_bob")
    assert (got["rectification.camera_model"], got["rectification.ran"],
            got["rectification.frames"]) == ("plumb_bob", False, 1)


# ------------------------------------------------------------------------------ sync counters
def _streams(rng, n):
    """Return ``(kind, stamp, item)`` events of n frames with drops, jitter and one bag loop."""
    events = []
    for k in range(n):
        t = (k if k < n // 2 else k - n // 2) * 100 * MS + 10**18  # the second half loops
        if rng.random() > 0.15:
            events.append(("image", t, k))
        if rng.random() > 0.15:
            events.append(("points", t + int(rng.integers(-30, 30)) * MS, k))
    rng.shuffle(events[5:15])  # some arrive out of order
    return events


@pytest.mark.parametrize("hold", [True, False])
def test_every_message_and_every_pair_is_counted_once(hold):
    rng = np.random.default_rng(7)
    events = _streams(rng, 80)
    sync = FrameSynchronizer(slop_s=0.05, queue_size=4, hold_pairs=hold)
    returned = taken = 0
    for i, (kind, stamp, item) in enumerate(events):
        returned += len((sync.add_image if kind == "image" else sync.add_points)(stamp, item))
        if hold and i % 7 == 6:
            taken += sync.pop_newest() is not None
    if not hold:
        returned += len(sync.flush())
    st = sync.stats()
    n_img = sum(e[0] == "image" for e in events)
    assert (st["images_in"], st["points_in"]) == (n_img, len(events) - n_img)
    assert st["out_of_order"] >= 1          # the loop happened
    assert st["images_in"] + st["points_in"] == (
        2 * st["matched"] + st["unmatched_dropped"] + st["queue_overflow"] + st["late"]
        + st["pending_images"] + st["pending_points"])
    assert st["matched"] == st["delivered"] + st["superseded"] + st["ready"]
    if hold:
        assert st["delivered"] == taken and st["superseded"] > 0
    else:  # every pair went to the caller: none superseded, none left waiting
        assert st["delivered"] == returned == st["matched"] > 0
        assert st["superseded"] == st["ready"] == 0


def test_a_reset_counts_what_it_clears():
    sync = FrameSynchronizer(slop_s=0.05)
    sync.add_image(10**18, "i0")
    sync.add_points(10**18 + 2 * MS, "p0")    # a pair, held for pop_newest
    sync.add_image(10**18 + 100 * MS, "i1")   # waiting for its cloud
    sync.reset()
    st = sync.stats()
    assert (st["superseded"], st["unmatched_dropped"], st["ready"], st["pending_images"]) == (
        1, 1, 0, 0)
    assert st["matched"] == st["delivered"] + st["superseded"] + st["ready"]


def test_replay_sync_counters_match_the_frames_processed(work, frames):
    summary, rows, _ = run(work, "sync", frames, Scripted([frames[0].T_gt]))
    s = summary["sync"]
    assert len(rows) == summary["frames"] == N
    assert (s["images_in"], s["points_in"], s["matched"], s["delivered"]) == (N, N, N, N)
    assert (s["superseded"], s["ready"], s["unmatched_dropped"]) == (0, 0, 0)
    assert f"sync: {N} images and {N} clouds in, {N} pairs formed, {N} processed; none dropped" \
        in replay._format_report(summary)


# ------------------------------------------------------------------------------ overlays
def _gray_scene(w=320, h=96):
    """Return a gray image, a wall of points 10 m off with a box at 4 m, K and LiDAR → optical T."""
    K = np.array([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    el, az = np.radians(np.linspace(-12, 12, 24)), np.radians(np.linspace(-35, 35, 400))
    E, A = np.meshgrid(el, az, indexing="ij")
    rng_m = np.where((A > np.radians(10)) & (A < np.radians(25)) & (E > 0), 4.0, 10.0)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
    return np.full((h, w, 3), 100, np.uint8), (d * rng_m[..., None]).reshape(-1, 3), K, T


def _row_runs(mask_rows: np.ndarray) -> list[tuple[int, int]]:
    """Return the (first, last) row of each run of True."""
    idx = np.flatnonzero(mask_rows)
    if not idx.size:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.r_[idx[0], idx[breaks + 1]]
    ends = np.r_[idx[breaks], idx[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


def test_captions_are_tall_and_carry_each_rows_error():
    image, pts, K, T = _gray_scene()
    off = offset(T, 3.0, (0.10, 0.0, 0.0))
    rows = [("start", off), ("ground truth", T)]
    assert row_caption("start", off, T)[1] == "rot 3.00 deg, trans 10.00 cm"
    assert row_caption("ground truth", T, T)[1] == ""
    labelled = overlay_panel(image, pts, K, rows, ground_truth=T)
    unlabelled = overlay_panel(image, pts, K, [("", off), ("", T)], reference=T)
    no_errors = overlay_panel(image, pts, K, rows, reference=T)
    assert labelled.shape == unlabelled.shape == no_errors.shape
    # the text: two caption runs (one a row), each at least 24 px tall, nothing else differs
    runs = _row_runs(np.any(labelled != unlabelled, axis=(1, 2)))
    assert len(runs) == 2, runs
    assert all(b - a + 1 >= MIN_CAPTION_PX for a, b in runs), runs
    assert caption_px(96) >= MIN_CAPTION_PX and caption_px(1208) > caption_px(96)
    # the error text: only in the first row's caption (the ground truth has none), as tall
    err = _row_runs(np.any(labelled != no_errors, axis=(1, 2)))
    assert len(err) == 1 and runs[0][0] <= err[0][0] <= err[0][1] <= runs[0][1]
    assert err[0][1] - err[0][0] + 1 >= MIN_CAPTION_PX
    # a larger error draws different figures
    other = overlay_panel(image, pts, K, [("start", offset(T, 7.0)), ("ground truth", T)],
                          ground_truth=T)
    assert np.any(other[runs[0][0]:runs[0][1] + 1] != labelled[runs[0][0]:runs[0][1] + 1])


def test_the_panel_ends_with_a_depth_colour_bar():
    image, pts, K, T = _gray_scene()
    panel = overlay_panel(image, pts, K, [("a", T)], max_depth=40.0)
    h, w = image.shape[:2]
    bottom = panel[-(panel.shape[0] - (caption_px(h) * 2) - h):]   # below the row
    near, far = depth_colors(np.array([0.0, 40.0]), 40.0)
    has = [np.all(bottom == c, axis=2) for c in (near, far)]
    assert has[0].any() and has[1].any()
    # near on the left, far on the right, within the image's width
    assert np.flatnonzero(has[0].any(axis=0)).max() < w / 4
    assert w / 2 < np.flatnonzero(has[1].any(axis=0)).min() < w


def test_points_grow_with_the_image_and_the_sparser_cloud():
    assert point_radius(320, 96, 3000) < point_radius(1920, 1208, 3000)
    assert point_radius(1920, 1208, 200_000) < point_radius(1920, 1208, 3000)
    assert point_radius(640, 480, 10**9) >= 1            # never invisible
    assert point_radius(1920, 1208, 1) <= 1920 / 300     # nor a blob over the image
    # drawn: one point on a 1920×1208 image is a square of 2·radius + 1 pixels
    K = np.array([[1000.0, 0, 960], [0, 1000.0, 604], [0, 0, 1]])
    img = draw_overlay(np.zeros((1208, 1920, 3), np.uint8), np.array([[0.0, 0.0, 10.0]]), K,
                       np.eye(4), radius=None)
    cols = np.flatnonzero(np.any(img != 0, axis=(0, 2)))
    r = point_radius(1920, 1208, 1)
    assert r >= 3 and cols.size == 2 * r + 1


def test_overlay_last_shows_the_bags_start_the_final_accepted_and_the_truth(work, frames):
    """``overlay_last``: the bag's start, not the running estimate before the last frame.

    Scripted: frame 0's estimate is 4° / 8 cm off (accepted: outside L2), frames 1 and 2 the
    truth; every one accepted. The last frame starts from the accepted truth, the bag from a
    draw ~9° away.
    """
    from ros2_projfusion.replay.overlays import overlay_rows
    T_gt = frames[0].T_gt
    script = [offset(T_gt, 4.0, (0.08, 0.0, 0.0)), T_gt, T_gt]
    summary, rows, r = run(work, "last", frames, Scripted(script), perturb=(10.0, 0.3),
                           overlays=True)
    rec = r.records["last"]
    bag_start = np.array([float(rows[0][f"init_{k}"]) for k in ("x", "y", "z")])
    last_start = np.array([float(rows[-1][f"init_{k}"]) for k in ("x", "y", "z")])
    assert not np.allclose(bag_start, last_start, atol=1e-3)   # the running estimate moved
    labels = overlay_rows("last", rec)
    assert [lbl for lbl, _ in labels] == ["bag's start extrinsic",
                                          f"final accepted (after frame {N - 1})",
                                          "ground truth"]
    np.testing.assert_allclose(labels[0][1][:3, 3], bag_start, atol=1e-6)
    np.testing.assert_allclose(labels[1][1], T_gt, atol=1e-9)
    start = summary["accepted_extrinsic"]["start_error"]
    assert row_caption(*labels[0], T_gt)[1] == (f"rot {start['rot_rmse_deg']:.2f} deg, trans "
                                                f"{start['trans_rmse_cm']:.2f} cm")
    assert Path(summary["overlays"]["last"]).is_file()
    assert summary["overlays"]["last"] != summary["overlays"]["first"]
    # the frame counts: 0-based frame numbers and counts, not mixed
    ext = summary["accepted_extrinsic"]
    assert (ext["first_within_L2_frame"], ext["frames_until_L2"],
            ext["stays_within_L2_from"]) == (1, 2, 1)
    report = replay._format_report(summary)
    assert "first after frame #1 (0-based: 2 frames processed)" in report
    assert (f"start (the bag's start extrinsic): rot {start['rot_rmse_deg']:.3f}°, trans "
            f"{start['trans_rmse_cm']:.2f} cm") in report
    assert "within the bound 10°/0.3 m" in report
    assert "network step 1 |" in report and summary["per_step_kind"] == "network_steps"
