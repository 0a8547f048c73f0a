"""The printed tables of ``projfusion-bench``: :func:`format_table` of a run's result."""
from __future__ import annotations

from .machine import matmul_2048_ms


def _fmt(v, nd=1):
    return "—" if v is None else f"{v:.{nd}f}"


STAGE_ORDER = ("resize", "crop", "sample", "prepare", "fps", "knn", "chain_order",
               "image_encoder", "point_encoder", "encode", "step_1", "step_2", "step_3",
               "confidence", "confidence_extra")


def _beside(r: dict) -> float | None:
    """Return the mean fp32 peak measured beside a run (GFLOP/s), if recorded."""
    b = r.get("matmul_gflops_fp32_beside")
    return None if not b else sum(b) / len(b)


def _auto_ratios(runs: list[dict]) -> list[str]:
    """One line per config and batch timed in both ``auto`` and ``fp32``: the time ratio."""
    by = {(r["config"], r["batch"], r["precision"]): r for r in runs}
    out = []
    for (cfg, batch, prec), r in by.items():
        fp32 = by.get((cfg, batch, "fp32"))
        if prec == "auto" and fp32 is not None:
            same = " (the same path here: the ratio is run-to-run noise)" if r.get(
                "precision_run") == "fp32" else ""
            out.append(f"auto/fp32 {cfg} B{batch}: "
                       f"{r['frame_ms_3step'] / fp32['frame_ms_3step']:.2f}{same}")
    return out


def format_table(result: dict) -> str:
    lines = []
    mm = result["matmul_gflops"]
    lines.append(f"CPU {result['cpu']}  AMX {result['amx']}  threads {result['threads']}  "
                 f"torch {result['torch']}")
    la = result["load_avg"]
    lines.append(f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}; CPU steal during the run "
                 f"{100 * result['steal_fraction']:.0f}%")
    if result.get("gpu"):
        lines.append(f"device {result['device']}: {result['gpu']}")
    lines.append(f"matmul peak ({result.get('device', 'cpu')}): fp32 {mm['fp32']:.0f} GFLOP/s, "
                 f"bf16 {mm['bf16']:.0f} GFLOP/s")
    conv = result["conversions_ms"]
    lines.append(f"PointCloud2 120k → xyzi {result['conversion_ms_120k']:.2f} ms; Image bgr8 "
                 f"1242×375 → RGB {conv['image_to_rgb']:.2f} ms; rectify {conv['rectify']:.2f} ms; "
                 f"FPS+kNN 8192 pts {result['fps_knn_ms_8192']:.2f} ms")
    if result["runs"]:   # none with --refine / --pipeline alone
        lines.append("")
        hdr = (f"{'config':<12} {'prec':<8} {'B':>2} {'1 step':>8} {'3 steps':>8} {'3/1':>5} "
               f"{'cpu 3st':>8} {'GFLOP':>6} {'GFLOP/s':>8} {'eff':>5} {'peak':>5} {'RSS MB':>7} "
               f"{'conf/3st':>8}")
        lines.append("per frame (ms)")
        lines.append(hdr)
        for r in result["runs"]:
            prec = r["precision"] if r["precision"] != "auto" else f"auto={r['precision_run']}"
            lines.append(f"{r['config']:<12} {prec:<8} {r['batch']:>2} "
                         f"{r['frame_ms_1step']:>8.1f} {r['frame_ms_3step']:>8.1f} "
                         f"{r['ratio_3step_1step']:>5.2f} {r['frame_cpu_ms_3step']:>8.1f} "
                         f"{r['gflop']:>6.1f} {r['gflops_achieved']:>8.0f} {r['efficiency']:>5.2f} "
                         f"{_fmt(_beside(r), 0):>5} "
                         f"{r['peak_rss_mb']:>7.0f} {_fmt(r.get('confidence_ratio_3step'), 2):>8}")
        lines.append("(eff: the arithmetic floor at the fp32 matmul peak measured just before and "
                     "after the block ('peak', GFLOP/s) over the 3-step time)")
        lines += _auto_ratios(result["runs"])
        lines.append("")
        lines.append("stages (ms for the whole batch; preprocessing per frame)")
        names = [s for s in STAGE_ORDER if any(s in r["stages_ms"] for r in result["runs"])]
        label = {"confidence": "conf", "confidence_extra": "conf_xtra"}
        lines.append(f"{'config/prec/B':<23} "
                     + " ".join(f"{label.get(s, s)[:9]:>9}" for s in names))
        for r in result["runs"]:
            tag = f"{r['config'][:10]}/{r['precision']}/{r['batch']}"
            lines.append(f"{tag:<23} "
                         + " ".join(f"{_fmt(r['stages_ms'].get(s)):>9}" for s in names))
    if result.get("fast_paths"):
        lines.append("")
        lines.append("fast paths (timed on / off at start, ms per frame; used where faster)")
        for name, e in result["fast_paths"].items():
            times = ("forced" if e.get("on_ms") is None
                     else f"{e['on_ms']:.1f} on / {e['off_ms']:.1f} off")
            lines.append(f"  {name:<48} {'used' if e['used'] else 'not used':<9} {times}")
    ref = result.get("refinement")
    if ref:
        f32 = mm["fp32"]
        lines.append("")
        lines.append(f"windowed refinement: synthetic drive of {ref['frames']} frames at 1242×375, "
                     f"{ref['points_per_frame'] / 1e3:.0f} k points, {ref['edges_per_frame']:.0f} "
                     f"edge points a frame, {ref['window_views']} views "
                     f"({ref['window_mb']:.0f} MB)")
        lines.append(f"  add a frame {ref['add_frame_ms']:.0f} ms "
                     f"(p95 {ref['add_frame_p95_ms']:.0f}); "
                     f"window update: global stage {ref['window_update_global_ms']:.0f} ms, polish "
                     f"{ref['window_update_polish_ms']:.0f} ms; per frame as the pipeline runs it: "
                     f"median {ref['pipeline_update_median_ms']:.0f} ms, p95 "
                     f"{ref['pipeline_update_p95_ms']:.0f} ms")
        mm_ms = matmul_2048_ms(f32)
        lines.append(f"  (numpy; ratio to one 2048³ fp32 matmul of this run, {mm_ms:.0f} ms: add a "
                     f"frame {ref['add_frame_ms'] / mm_ms:.1f}×, global update "
                     f"{ref['window_update_global_ms'] / mm_ms:.1f}×)")
    mot = result.get("motion")
    if mot:
        acc = [k for k in mot if k.startswith("compensate_accumulate_") and k.endswith("_ms")
               and not k.endswith("cpu_ms")]
        lines.append(f"motion compensation at {mot['speed_mps']:g} m/s, "
                     f"{mot['points_per_scan']:.0f} points a scan: registration + deskew "
                     f"{mot['compensate_ms']:.1f} ms a frame (CPU {mot['compensate_cpu_ms']:.1f}"
                     f" ms; {mot['ratio_to_fp32_matmul_2048']:.2f}x one fp32 2048^3 matmul)"
                     + "".join(f", {k[len('compensate_accumulate_'):-3]} scans a view "
                               f"{mot[k]:.1f} ms" for k in acc)
                     + (f"; registered {mot['registered_speed_mps']:.2f} m/s"
                        if mot["registered_speed_mps"] is not None else ""))
    pipe = result.get("pipeline")
    if pipe:
        from .pipeline import format_pipeline
        lines += ["", format_pipeline(pipe),
                  f"  (median = {pipe['ratio_to_fp32_matmul_2048']:.1f}× one 2048³ fp32 matmul "
                  "of this run)"]
    return "\n".join(lines)
