"""Parameter sweeps (``projfusion-replay --sweep``), and the report and overlay images.

The grid, the ranking rule, the figures of a combination, resuming, the best params file's round
trip, and a small sweep end to end whose best row replay reproduces. Report and overlay images:
what they draw, where.
"""
from __future__ import annotations

import csv
import json

from conftest import REPO_ROOT
import numpy as np
import pytest
from test_replay import expected_errors, row_T
import yaml

from node_helpers import make_tiny_checkpoint
from projfusion_core.plots import nice_ticks, Panel, render_report, Series
from ros2_projfusion import make_bag, replay
from ros2_projfusion.params import load_params_file, PipelineParams
from ros2_projfusion.sweep import (aggregate, combination_name, expand_grid, parse_sweep, plan_runs,
                                   rank, RANKING, Run, run_one, SWEEP_COLUMNS, write_best_params)

SHIPPED = REPO_ROOT / "config" / "calibration_node.yaml"


# ------------------------------------------------------------------------------ the grid
def test_parse_and_expand_the_grid_first_axis_slowest():
    axes = parse_sweep(["refine.min_views=2,3", "min_confidence=0.4, 0.5,0.6"])
    assert axes == [("refine.min_views", [2, 3]), ("min_confidence", [0.4, 0.5, 0.6])]
    grid = expand_grid(axes)
    assert len(grid) == 6
    assert grid[0] == {"refine.min_views": 2, "min_confidence": 0.4}
    assert grid[2] == {"refine.min_views": 2, "min_confidence": 0.6}
    assert grid[3] == {"refine.min_views": 3, "min_confidence": 0.4}
    assert parse_sweep(["refine.network=auto,never"]) == [("refine.network", ["auto", "never"])]
    assert expand_grid([]) == [{}]


@pytest.mark.parametrize("spec, match", [
    ("no_such_key=1,2", "no_such_key"),
    ("min_confidence", "KEY=V1,V2"),
    ("min_confidence=", "KEY=V1,V2"),
    ("min_confidence=high", "min_confidence"),
    ("min_confidence=1.5", "min_confidence"),
])
def test_bad_sweeps_name_the_problem(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_sweep([spec])
    with pytest.raises(ValueError, match="swept twice"):
        parse_sweep(["steps=1,2", "steps=3"])


def test_combination_folders_are_distinct_and_safe(tmp_path):
    a = combination_name({"refine.network": "auto", "min_confidence": 0.5})
    b = combination_name({"refine.network": "auto/../x", "min_confidence": 0.5})
    c = combination_name({"refine.network": "auto", "min_confidence": "0.5"})
    assert len({a, b, c}) == 3 and "/" not in b
    runs = plan_runs(["/x/a", "/y/a"], 2, [{"steps": 1}, {"steps": 2}], tmp_path)
    assert len(runs) == 8 and len({r.out_dir for r in runs}) == 8   # two bags named "a"
    assert [r.seed for r in runs[:4]] == [0, 1, 0, 1]


# ------------------------------------------------------------------------------ the figures
def _summary(frames, rot, trans, l2, until, accepted, false_accepts, latency):
    return {"frames": frames, "acceptance": {"accepted": accepted, "false_accepts": false_accepts},
            "latency_ms": {"median_per_frame": latency},
            "accepted_extrinsic": {"final_error": {"rot_rmse_deg": rot, "trans_rmse_cm": trans,
                                                   "L2": l2},
                                   "frames_until_L2": until}}


def test_aggregate_by_hand():
    runs = [_summary(10, 1.0, 2.0, True, 4, 6, 1, 100.0),
            _summary(10, 3.0, 8.0, False, None, 2, 0, 300.0)]
    a = aggregate(runs)
    assert a["runs"] == 2 and a["false_accepts"] == 1
    assert a["final_rot_deg"] == pytest.approx(2.0) and a["final_trans_cm"] == pytest.approx(5.0)
    # (1/2 + 2/5 + 3/2 + 8/5) / 2
    assert a["final_error"] == pytest.approx((0.5 + 0.4 + 1.5 + 1.6) / 2)
    assert a["frames_to_L2"] == pytest.approx((4 + 11) / 2)     # never: its frames + 1
    assert a["within_L2_at_end"] == 0.5 and a["acceptance_rate"] == pytest.approx(8 / 20)
    assert a["latency_ms"] == 300.0                           # the upper median of two
    assert aggregate([])["final_error"] is None


def test_ranking_fewest_false_accepts_then_error_then_time():
    assert RANKING == ("false_accepts", "final_error", "frames_to_L2")
    rows = [{"id": "a", "false_accepts": 1, "final_error": 0.1, "frames_to_L2": 1},
            {"id": "b", "false_accepts": 0, "final_error": 0.9, "frames_to_L2": 9},
            {"id": "c", "false_accepts": 0, "final_error": 0.5, "frames_to_L2": 9},
            {"id": "d", "false_accepts": 0, "final_error": 0.5, "frames_to_L2": 3},
            {"id": "e", "false_accepts": None, "final_error": None, "frames_to_L2": None}]
    assert [r["id"] for r in rank(rows)] == ["d", "c", "b", "a", "e"]
    # the same errors summed in another order tie, and keep the grid's order
    tie = [{"id": k, "false_accepts": 0, "final_error": v, "frames_to_L2": 4.0}
           for k, v in (("x", 0.48661282337954), ("y", 0.48661282337953987))]
    assert [r["id"] for r in rank(tie)] == ["x", "y"]


# ------------------------------------------------------------------------------ best params
def test_best_params_round_trip_shipped_flat_and_none(tmp_path):
    combo = {"refine.min_views": 5, "min_confidence": 0.65, "refine.network": "never"}
    best = write_best_params(SHIPPED, combo, tmp_path / "best.yaml")
    got = load_params_file(best)
    assert (got.refine_min_views, got.min_confidence, got.refine_network) == (5, 0.65, "never")
    rest = {k: v for k, v in load_params_file(SHIPPED).to_ros_dict().items() if k not in combo}
    assert {k: got.to_ros_dict()[k] for k in rest} == rest      # nothing else changed
    flat = tmp_path / "flat.yaml"
    flat.write_text(yaml.safe_dump(
        {"/**": {"ros__parameters": {"refine.min_views": 2, "steps": 2}}}))
    best = write_best_params(flat, {"refine.min_views": 4}, tmp_path / "best_flat.yaml")
    section = yaml.safe_load(best.read_text())["/**"]["ros__parameters"]
    assert section == {"refine.min_views": 4, "steps": 2}        # kept flat, not duplicated
    best = write_best_params(None, {"steps": 1}, tmp_path / "best_none.yaml")
    assert load_params_file(best).steps == 1


# ------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def sweep_setup(tmp_path_factory):
    work = tmp_path_factory.mktemp("sweep")
    bags = []
    for k, extra in enumerate(([], ["--rig-offset", "0.3", "5"])):
        bag = work / f"bag{k}"
        assert make_bag.main([str(bag), "--synthetic", "3", "--seed", str(40 + k), "--width",
                              "320", "--height", "96", "--azimuth-step", "2.0", "--quiet",
                              *extra]) == 0
        bags.append(str(bag))
    params = work / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "checkpoint": str(make_tiny_checkpoint(work / "tiny.pt")), "refine": {
            "network": "never", "window_size": 3, "min_views": 1}}}}))
    return work, bags, params


def test_a_sweep_ranks_resumes_and_its_best_file_reproduces_the_row(sweep_setup, capsys):
    """Two gates: every estimate accepted (min_confidence 0) or almost none (0.9).

    The accepted estimates outside L2 (false accepts) are recounted here from each run's
    results.csv; the sweep ranks the combination with fewer of them first.
    """
    work, bags, params = sweep_setup
    out = work / "out"
    argv = [*bags, "--params-file", str(params), "--sweep", "min_confidence=0.0,0.9",
            "--perturb", "2", "0.1", "--seeds", "1", "--jobs", "1", "--out", str(out),
            "--no-progress"]
    assert replay.main(argv) == 0
    text = capsys.readouterr().out
    assert "4 runs" in text and "ranked by false_accepts" in text
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [int(r["rank"]) for r in rows] == [1, 2]
    assert {float(r["min_confidence"]) for r in rows} == {0.0, 0.9}
    # every ranking figure is there (an empty column would sort anywhere), and the rows are in
    # the order of the ranking rule
    assert all(r[k] not in ("", None) for r in rows for k in (*RANKING, *SWEEP_COLUMNS)), rows
    keyed = sorted(rows, key=lambda r: [float(r[k]) for k in RANKING])
    assert keyed == rows
    summaries = sorted(out.glob("runs/*/*/summary.json"))
    assert len(summaries) == 4
    # false_accepts: a row's is the sum over its runs of the accepted frames whose estimate is
    # outside L2, recounted here from each run's results.csv with test_replay's error formula
    counts = {}
    for row in rows:
        runs = sorted((out / "runs" / combination_name(
            {"min_confidence": float(row["min_confidence"])})).glob("*/results.csv"))
        assert len(runs) == 2
        counted = 0
        for path in runs:
            with open(path, newline="") as f:
                frames = list(csv.DictReader(f))
            assert frames and all(fr["est_x"] != "" for fr in frames)
            mine = sum(fr["accepted"] == "1"
                       and not expected_errors(row_T(fr, "est"), row_T(fr, "gt"))["L2"]
                       for fr in frames)
            summary = json.loads((path.parent / "summary.json").read_text())
            assert summary["acceptance"]["false_accepts"] == mine, path
            counted += mine
        assert int(row["false_accepts"]) == counted, row
        counts[float(row["min_confidence"])] = counted
    # the check has something to count: with every estimate accepted some are outside L2 (a
    # 2 deg / 10 cm start on 320x96 images), and the stricter gate ranks first
    assert counts[0.0] > counts[0.9], counts
    assert float(rows[0]["min_confidence"]) == 0.9
    stamps = [p.stat().st_mtime_ns for p in summaries]
    # resumed: nothing is replayed again
    assert replay.main(argv) == 0
    assert "4 already done" in capsys.readouterr().out
    assert [p.stat().st_mtime_ns for p in summaries] == stamps
    # best.yaml holds the first row's value and replay with it reproduces the row
    best = load_params_file(out / "best.yaml")
    assert best.min_confidence == float(rows[0]["min_confidence"])
    # the row is the mean of its runs, and replay with best.yaml gives a run's figures again
    best_runs = sorted((out / "runs" / combination_name(
        {"min_confidence": best.min_confidence})).glob("*/summary.json"))
    finals = [json.loads(p.read_text())["accepted_extrinsic"]["final_error"] for p in best_runs]
    assert len(finals) == 2
    assert float(rows[0]["final_rot_deg"]) == pytest.approx(
        np.mean([f["rot_rmse_deg"] for f in finals]), rel=1e-9)
    assert float(rows[0]["final_trans_cm"]) == pytest.approx(
        np.mean([f["trans_rmse_cm"] for f in finals]), rel=1e-9)
    o = work / "check"
    assert replay.main([bags[1], "--params-file", str(out / "best.yaml"), "--perturb", "2", "0.1",
                        "--seed", "0", "--out", str(o), "--no-overlays", "--no-progress"]) == 0
    capsys.readouterr()
    again = json.loads((o / "summary.json").read_text())["accepted_extrinsic"]["final_error"]
    run = json.loads((best_runs[1].parent / "summary.json").read_text())
    assert best_runs[1].parent.name == "bag1-seed0"
    assert again == run["accepted_extrinsic"]["final_error"]


def test_run_one_reads_a_complete_run_back_without_replaying(tmp_path):
    run = Run("/no/such/bag", 0, (("steps", 2),), str(tmp_path / "r"))
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "summary.json").write_text(json.dumps({"complete": True, "frames": 7}))
    got = run_one(run, PipelineParams(), (2.0, 0.1))
    assert got["resumed"] and got["frames"] == 7
    (tmp_path / "r" / "summary.json").write_text(json.dumps({"complete": False}))
    with pytest.raises(Exception, match="no/such/bag"):   # incomplete: it is replayed
        run_one(run, PipelineParams(), (2.0, 0.1))


# ------------------------------------------------------------------------------ report, overlays
def test_nice_ticks_are_round_and_cover_the_range():
    assert nice_ticks(0.0, 2.1) == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert nice_ticks(0.3, 0.9) == [0.4, 0.6, 0.8]
    assert nice_ticks(0.0, 100.0) == [0.0, 20.0, 40.0, 60.0, 80.0, 100.0]
    assert nice_ticks(1.0, 1.0) == [1.0]


def test_the_report_draws_each_series_where_its_values_are():
    """The report draws each series where its values are.

    A constant series at 1.0 on a 0..2 axis is a horizontal line of its colour halfway up the plot
    box; a series broken by a missing value leaves a gap; markers are dots.
    """
    x = list(range(21))
    line = Series("one", x, [1.0] * 21, color=(255, 0, 0))
    gap = Series("gap", x, [0.5 if i != 10 else None for i in x], color=(0, 0, 255))
    dots = Series("dots", [5, 15], [1.5, 1.5], color=(0, 200, 0), markers=True)
    img = render_report("t", [Panel("p", "frame", "deg", [line, gap, dots], 0.0, 2.0)],
                        width=800, panel_height=300)
    assert img.shape == (334, 800, 3) and img.dtype == np.uint8

    def rows_of(color):
        m = np.all(img == np.array(color, np.uint8), axis=2)
        m[:, 800 - 190:] = False          # not the legend
        return m
    red = rows_of((255, 0, 0))
    # plot box: y from 34 + 28 to 34 + 300 - 40; 1.0 of 0..2 is its middle row
    y_mid = (34 + 28 + 34 + 300 - 40) / 2
    ys = np.flatnonzero(red.any(axis=1))
    assert ys.size and abs(ys.mean() - y_mid) <= 1.5
    assert red.any(axis=0)[70:610].mean() > 0.95        # across the whole x range
    blue = rows_of((0, 0, 255))
    cols = np.flatnonzero(blue.any(axis=0))
    x10 = 70 + (10 / 20) * (800 - 190 - 70)              # frame 10: the missing value
    assert not np.any(np.abs(cols - x10) < 10)           # the line breaks there
    green = rows_of((0, 200, 0))
    assert np.flatnonzero(green.any(axis=0)).size < 20   # two dots, not a line


def test_edge_crops_find_the_edge_and_the_panel_shows_the_error():
    """Edge crops find the edge, and the panel shows the error.

    A wall 20 m away with a box 8 m in front of it in one corner of the view: the crop with the
    most LiDAR edge points is around the box; the rows of a panel differ where the points of an
    extrinsic 10 cm off fall, and only there.
    """
    from projfusion_core.overlay import comparison_panel, edge_crops, edge_points
    w, h = 320, 160
    K = np.array([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])  # LiDAR → optical
    el = np.radians(np.linspace(-15, 15, 40))
    az = np.radians(np.linspace(-35, 35, 700))
    E, A = np.meshgrid(el, az, indexing="ij")
    rng_m = np.where((A > np.radians(20)) & (A < np.radians(30)) & (E > 0), 8.0, 20.0)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
    pts = (d * rng_m[..., None]).reshape(-1, 3)
    crops = edge_crops(edge_points(pts), K, T, w, h, n=2)
    assert crops, "no edge found"
    u0, v0, size = crops[0]
    # the box is left of centre (LiDAR y > 0 is image left) and above the middle (z > 0)
    assert u0 + size / 2 < w / 2 and v0 + size / 2 < h / 2
    image = np.full((h, w, 3), 100, np.uint8)
    off = T.copy()
    off[0, 3] += 0.10
    panel = comparison_panel(image, pts, K, [("a", T), ("b", off), ("c", T)], reference=T)
    rows = [panel[k * (h + 3):k * (h + 3) + h] for k in range(3)]
    n3 = len(edge_crops(edge_points(pts), K, T, w, h, n=3))              # the panel's three crops
    assert panel.shape[0] == 3 * h + 6 and panel.shape[1] == w + n3 * (h + 3)
    diff_ac = np.any(rows[0][20:] != rows[2][20:], axis=2)  # below the label
    diff_ab = np.any(rows[0][20:] != rows[1][20:], axis=2)
    assert not diff_ac.any() and diff_ab.mean() > 0.01
