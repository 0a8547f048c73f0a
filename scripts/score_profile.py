#!/usr/bin/env python3
"""Where the alignment score peaks along sweeps about each frame's reference extrinsic.

For every frame under FOLDER (any layout ``load_real_frames`` reads: ``../shared/data/real``,
``../shared/data/rigs/dgp_ddad_scene_01``, ``../shared/data``, ...) the score of the
miscalibration detector (:class:`projfusion_core.signal.scorer.AlignmentScorer` with the
detector's clutter-weighted LiDAR edges, ``DETECTOR_LIDAR_KW``) is evaluated along ±6° about
each camera axis and ±20 cm along each (left perturbations of the reference, camera frame:
rx pitch, ry yaw, rz roll; tx right, ty down, tz forward). Prints, per frame, where each sweep
peaks, then per rig folder and sweep the fraction of frames whose peak lies within
``--tol-deg`` / ``--tol-m`` of the reference.

    python scripts/score_profile.py ../shared/data/rigs/dgp_ddad_scene_01
    python scripts/score_profile.py ../shared/data --json profile.json

``--edge-set KEY=VALUE`` / ``--lidar-set KEY=VALUE`` pass options to ``image_edge_map`` /
``lidar_edges`` (values parsed as JSON, e.g. ``--edge-set local_mean_deg=2``; ``--lidar-set
clutter_k=0``: the unweighted edges).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from projfusion_core.data.real import frame_rig, load_real_frames  # noqa: E402
from projfusion_core.signal.detector import DETECTOR_LIDAR_KW  # noqa: E402
from projfusion_core.signal.scorer import AlignmentScorer  # noqa: E402
from projfusion_core.signal.sweeps import score_profile, SWEEP_AXES  # noqa: E402


def _pairs(items: list[str], option: str) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"score_profile: {option} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="a data-set folder or a folder of them")
    ap.add_argument("--max-deg", type=float, default=6.0)
    ap.add_argument("--step-deg", type=float, default=0.25)
    ap.add_argument("--max-m", type=float, default=0.20)
    ap.add_argument("--step-m", type=float, default=0.01)
    ap.add_argument("--tol-deg", type=float, default=0.5, help="a rotation peak this near is on")
    ap.add_argument("--tol-m", type=float, default=0.03, help="a translation peak this near is on")
    ap.add_argument("--edge-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--lidar-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default="", help="write the profiles here")
    a = ap.parse_args(argv)
    edge_kw = _pairs(a.edge_set, "--edge-set")
    lidar_kw = {**DETECTOR_LIDAR_KW, **_pairs(a.lidar_set, "--lidar-set")}
    try:
        frames = [f for f in load_real_frames(a.folder) if f.T_gt is not None]
    except (OSError, ValueError) as e:
        raise SystemExit(f"score_profile: {a.folder}: {e}")
    if not frames:
        raise SystemExit(f"score_profile: {a.folder}: no frames with a reference extrinsic")
    t0 = time.time()
    rows = []
    print(f"{'frame':44s} " + " ".join(f"{ax:>6s}" for ax in SWEEP_AXES)
          + "   (peak: deg for r*, cm for t*; * = outside the tolerance)")
    for f in frames:
        sc = AlignmentScorer(f.image, f.points, f.K, f.D, f.distortion_model, T_ref=f.T_gt,
                             crop_margin_deg=15.0 + a.max_deg, edge_kw=edge_kw or None,
                             lidar_kw=lidar_kw)
        sweeps = score_profile(sc, f.T_gt, a.max_deg, a.step_deg, a.max_m, a.step_m)
        cells, on = [], {}
        for s in sweeps:
            ok = abs(s.peak) <= (a.tol_deg if s.is_rotation else a.tol_m) + 1e-9
            on[s.axis] = ok
            value = s.peak if s.is_rotation else 100.0 * s.peak
            cells.append(f"{value:+5.2f}{' ' if ok else '*'}")
        print(f"{str(f.frame_id):44s} " + " ".join(cells))
        rows.append({"frame": str(f.frame_id), "rig": frame_rig(f),
                     "peaks": {s.axis: s.peak for s in sweeps}, "on": on,
                     "sweeps": {s.axis: {"offsets": s.offsets.tolist(),
                                         "scores": s.scores.tolist()} for s in sweeps}})
    rigs: dict[str, dict] = {}
    for r in rows:
        rigs.setdefault(r["rig"], {"frames": 0, **dict.fromkeys(SWEEP_AXES, 0)})
        rigs[r["rig"]]["frames"] += 1
        for ax in SWEEP_AXES:
            rigs[r["rig"]][ax] += int(r["on"][ax])
    print(f"\nfraction of frames whose sweep peaks within {a.tol_deg}° / {100 * a.tol_m:g} cm:")
    print(f"{'rig':36s} frames " + " ".join(f"{ax:>5s}" for ax in SWEEP_AXES) + "  all ≥ 2/3")
    summary = {}
    for rig, c in rigs.items():
        fr = {ax: c[ax] / c["frames"] for ax in SWEEP_AXES}
        good = all(v >= 2.0 / 3.0 - 1e-9 for v in fr.values())
        summary[rig] = {"frames": c["frames"], "fraction_on": fr, "all_two_thirds": good}
        print(f"{rig:36s} {c['frames']:6d} " + " ".join(f"{fr[ax]:5.2f}" for ax in SWEEP_AXES)
              + f"  {'yes' if good else 'no'}")
    print(f"({time.time() - t0:.1f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps({"rigs": summary, "frames": rows,
                                            "tolerance": [a.tol_deg, a.tol_m],
                                            "edge_kw": edge_kw, "lidar_kw": lidar_kw}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
